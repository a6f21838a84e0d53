"""Corrupted logs found by the fuzz (``bench/fuzz_inputs.py``), each as a small fixed case.

The fuzz flips bytes, corrupts record lengths and cuts real logs, and builds each through the CLI; the
rule it checks is the one every case here asserts: exit 0 with a whole store, or exit 2 with exactly
one ``error:`` line on stderr; never a traceback, never another line of a library's own, never a file
left behind. Uncompressed MCAPs without CRCs (the spec lets a writer leave them out) carry the
corruption to the records themselves, where no decompressor or checksum stops it first.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from logwriters import write_ros2_mcap
from robust_helpers import BUILD_OPTS, TOPIC, drive, leftovers, run_cli

N = 6


@pytest.fixture(scope="module")
def scans():
    return drive(N)


@pytest.fixture(scope="module")
def raw_mcap(tmp_path_factory, scans) -> bytes:
    """An MCAP of ``N`` hall scans in uncompressed chunks without CRCs."""
    path = tmp_path_factory.mktemp("raw") / "raw.mcap"
    return write_ros2_mcap(path, TOPIC, scans, chunk_size=300_000, compression="none", crcs=False).read_bytes()


def _build(tmp_path: Path, data: bytes, suffix: str = ".mcap"):
    log = tmp_path / f"case{suffix}"
    log.write_bytes(data)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    proc = run_cli("build", log, "-o", out_dir / "s.datagraph", *BUILD_OPTS)
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc, out_dir


def _flip_in(data: bytes, needle: bytes, at: int, new: int) -> bytes:
    """``data`` with byte ``at`` of the first ``needle`` in it set to ``new``."""
    pos = data.index(needle) + at
    return data[:pos] + bytes([new]) + data[pos + 1 :]


@pytest.mark.parametrize(
    ("needle", "at", "new"),
    [
        # as fuzz mcap-flip:10 (raw.mcap offset 146, 0x23 -> 0x39): a field's type begins with '9'
        (b"uint32 height", 0, 0x39),
        # as fuzz mcap-flip:53 (raw.mcap offset 581, 0x3d -> 0x22): a separator between types broken
        (b"=" * 80 + b"\nMSG: std_msgs/Header", 40, 0x22),
    ],
    ids=["type", "separator"],
)
def test_a_damaged_schema_is_one_error_line_not_the_parsers_output(tmp_path, raw_mcap, needle, at, new):
    # The ROS 2 schema parser printed the line it rejected to stderr, once per message, before the
    # build's own error: 13 lines where one is the rule.
    proc, out_dir = _build(tmp_path, _flip_in(raw_mcap, needle, at, new))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"error: no scan of {TOPIC} in ")
    assert f"schema 'sensor_msgs/msg/PointCloud2' of {TOPIC} does not parse" in lines[0]
    assert list(out_dir.iterdir()) == [] and leftovers(tmp_path) == []


# --- the fuzz's kinds, a few cases each, through the CLI ---------------------------------------

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
