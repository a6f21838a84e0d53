"""Logs cut short (the recorder died): build from every complete message, warn, record truncated."""

from __future__ import annotations

import json
import re

from logwriters import write_ros1_bag, write_ros2_mcap
from robust_helpers import BUILD_OPTS, TOPIC, assert_error, leftovers, run_cli

from datagraph_cli.io.logs import open_log

EXPECTED = "expected a ROS 2/ROS 1 .mcap, a ROS 1 .bag or a ROS 2 bag folder"


def _cut(src, dst, fraction):
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def _check_truncated_build(tmp_path, log, total, where):
    """Build the cut ``log`` through the CLI: every complete scan, one warning saying where the log
    ends (``where``: a regex) and how many scans the store was built from."""
    out = tmp_path / "cut.datagraph"
    proc = run_cli("build", log, "-o", out, "--json", *BUILD_OPTS)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["truncated"] is True
    read = summary["scans_read"]
    assert 0 < read < total
    with open_log(log) as reader:
        assert sum(1 for _ in reader.scans()) == read  # every complete scan before the cut
        truncation = reader.truncation
    assert re.fullmatch(where, truncation), truncation
    warnings = [ln for ln in proc.stderr.splitlines() if ln.startswith("warning:")]
    assert warnings == [f"warning: {truncation}: built from the {read} complete scans before the cut"], proc.stderr
    graph = json.loads((out / "graph.json").read_text())["graph"]
    assert graph["truncated"] is True
    assert graph["scans"]["read"] == read
    assert leftovers(tmp_path) == []
    return read


def test_mcap_cut_mid_chunk_without_summary(tmp_path, hall_scans):
    full = write_ros2_mcap(tmp_path / "full.mcap", TOPIC, hall_scans, chunk_size=600_000)
    log = _cut(full, tmp_path / "cut.mcap", 0.6)
    assert b"\x89MCAP0\r\n" not in log.read_bytes()[-8:]
    where = r"file ends inside a record \(opcode 0x06, \d+ bytes\) starting at byte \d+"  # a chunk
    read = _check_truncated_build(tmp_path, log, len(hall_scans), where)
    assert read >= len(hall_scans) * 0.4  # every complete message before the cut, the cut chunk's too


def test_topics_on_cut_mcap_counts_what_is_there(tmp_path, hall_scans):
    full = write_ros2_mcap(tmp_path / "full.mcap", TOPIC, hall_scans, chunk_size=600_000)
    log = _cut(full, tmp_path / "cut.mcap", 0.6)
    proc = run_cli("topics", log, "--json")
    assert proc.returncode == 0, proc.stderr
    with open_log(log) as reader:
        complete = sum(1 for _ in reader.scans())
    assert 0 < complete < len(hall_scans)
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert rows == [
        {"topic": TOPIC, "type": "sensor_msgs/msg/PointCloud2", "count": complete, "encoding": "cdr", "role": "lidar"}
    ]


def test_ros1_bag_cut_short(tmp_path, hall_scans):
    full = write_ros1_bag(tmp_path / "full.bag", TOPIC, hall_scans)
    log = _cut(full, tmp_path / "cut.bag", 0.55)
    read = _check_truncated_build(tmp_path, log, len(hall_scans), r"file ends inside a record starting at byte \d+")
    assert read >= len(hall_scans) * 0.4


def test_ros1_bag_cut_inside_its_header(tmp_path, hall_scans):
    full = write_ros1_bag(tmp_path / "full.bag", TOPIC, hall_scans[:2])
    log = tmp_path / "cut.bag"
    log.write_bytes(full.read_bytes()[:20])  # the magic and a few bytes of the bag header record
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    proc = run_cli("build", log, "-o", out_dir / "s.datagraph", "-q")
    line = assert_error(proc, 2)
    assert line == f"error: ROS 1 bag cut inside its header: {log} — {EXPECTED}"
    assert list(out_dir.iterdir()) == []
