"""Corrupted logs found by the fuzz (``bench/fuzz_inputs.py``), each as a small fixed case.

The fuzz flips bytes, corrupts record lengths and cuts real logs, and builds each through the CLI; the
rule it checks is the one every case here asserts: exit 0 with a whole store, or exit 2 with exactly
one ``error:`` line on stderr; never a traceback, never another line of a library's own, never a file
left behind. Uncompressed MCAPs without CRCs (the spec lets a writer leave them out) carry the
corruption to the records themselves, where no decompressor or checksum stops it first.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from logwriters import write_ros1_bag, write_ros2_mcap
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
    proc = run_cli("build", log, "-o", out_dir / "s.datagraph", "--json", *BUILD_OPTS)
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


@pytest.fixture(scope="module")
def bag(tmp_path_factory, scans) -> bytes:
    """A ROS 1 bag (uncompressed, a few chunks, an index) of ``N`` hall scans."""
    path = tmp_path_factory.mktemp("bag") / "hall.bag"
    return write_ros1_bag(path, TOPIC, scans, chunk_threshold=600_000).read_bytes()


@pytest.mark.parametrize(
    ("needle", "at", "new"),
    [
        # fuzz bag-flip:16 (hall.bag offset 836986, 0x73 -> 0xc5): the last chunk's header field
        # "compression" misspelt in bytes that are not UTF-8. rosbags stops there; the record-by-record
        # reader that goes on after it raised UnicodeDecodeError (exit 1).
        (b"compression=none", 6, 0xC5),
        # fuzz bag-flip:70 (hall.bag offset 929957, 0x6d -> 0x6e): the index's copy of the connection
        # record defines Header.frane_id. It was registered before the chunk's intact copy, so every
        # message decoded without a frame_id: AttributeError (exit 1). The chunks' definition wins now.
        (b"string frame_id", 10, ord("n")),
    ],
    ids=["chunk-field-name", "index-definition"],
)
def test_a_damaged_bag_header_or_index_still_builds_every_scan(tmp_path, bag, needle, at, new):
    pos = bag.rindex(needle) + at
    proc, out_dir = _build(tmp_path, bag[:pos] + bytes([new]) + bag[pos + 1 :], ".bag")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["scans_read"] == N
    assert [p.name for p in out_dir.iterdir()] == ["s.datagraph"] and leftovers(tmp_path) == []


# --- the fuzz's kinds, a few cases each, through the CLI ---------------------------------------

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import fuzz_inputs as fz  # noqa: E402 - bench/fuzz_inputs.py: the fuzz's inputs, cases and verdict

SEED = 7  # the fuzz's default: these are cases of its full run
GUARD = [("mcap-flip", 0), ("mcap-length", 0), ("mcap-cut", 0), ("bag-flip", 0)]


@pytest.fixture(scope="module")
def fuzz_logs(tmp_path_factory):
    paths = fz.make_inputs(tmp_path_factory.mktemp("fuzz"), SEED)
    logs = {name: p.read_bytes() for name, p in paths.items()}
    layouts = {n: fz.bag_layout(d) if n.endswith(".bag") else fz.mcap_layout(d) for n, d in logs.items()}
    return logs, layouts


@pytest.mark.parametrize(("kind", "index"), GUARD, ids=[f"{k}:{i}" for k, i in GUARD])
def test_fuzz_case_builds_or_fails_in_one_line(tmp_path, fuzz_logs, kind, index):
    case = fz.make_case(kind, index, SEED, *fuzz_logs)
    result = fz.run_case(case, tmp_path / "work", timeout=300)
    assert result.problems == [], fz.describe(result)
