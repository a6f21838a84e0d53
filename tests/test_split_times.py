"""Per-point times split across a seconds and a nanoseconds field are read (and deskew as a single
field does); a field that looks like a time but that no rule reads is said once, and recorded."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from logwriters import expected, make_cloud, random_scans, write_ros1_bag, write_ros2_mcap

from datagraph_cli.build.odometry import OdometryConfig
from datagraph_cli.build.pipeline import BuildConfig, build_datagraph
from datagraph_cli.io.logs import open_log
from datagraph_cli.io.pointcloud2 import decode_pointcloud2, unread_time_fields

SAMPLE_LOG = Path(__file__).resolve().parent.parent / "sample_logs" / "building.mcap"
TOPIC = "/velodyne_points"
PAIRS = [("time_sec", "time_nsec"), ("t_sec", "t_nsec"), ("sec", "nsec")]


class _Msg:
    """A decoded-message stand-in over a logwriters Cloud (what the mcap/rosbags decoders give)."""

    def __init__(self, c):
        from types import SimpleNamespace as NS

        self.header = NS(stamp=NS(sec=c.stamp_ns // 10**9, nanosec=c.stamp_ns % 10**9), frame_id=c.frame_id)
        self.height, self.width, self.point_step, self.row_step = c.height, c.width, c.point_step, c.row_step
        self.fields = [NS(name=n, offset=o, datatype=d, count=k) for n, o, d, k in c.fields]
        self.is_bigendian, self.data = c.is_bigendian, c.data


@pytest.mark.parametrize("pair", PAIRS)
@pytest.mark.parametrize("big_endian", [False, True])
def test_split_seconds_and_nanoseconds_are_read_as_one_time(pair, big_endian):
    scan = random_scans(1, 500, seed=4)[0]
    split = make_cloud(scan, "split", time_names=pair, big_endian=big_endian)
    assert [f[0] for f in split.fields if f[0] in pair] == list(pair)
    points, times = decode_pointcloud2(_Msg(split))
    ref_points, ref_times = expected(scan, "split")
    np.testing.assert_array_equal(points, ref_points)
    np.testing.assert_array_equal(times, ref_times)  # exact: integer nanoseconds made relative
    _, single = decode_pointcloud2(_Msg(make_cloud(scan, "ouster", big_endian=big_endian)))
    np.testing.assert_array_equal(times, single)


def test_which_fields_look_like_unread_times():
    assert unread_time_fields(["x", "y", "z", "t"]) == []
    assert unread_time_fields(["x", "y", "z", "time_sec", "time_nsec"]) == []
    assert unread_time_fields(["x", "y", "z", "foo_time", "Stamp2", "ts", "offset", "ring"]) == [
        "foo_time",
        "Stamp2",
        "ts",
        "offset",
    ]
    assert unread_time_fields(["x", "y", "z", "time_sec"]) == ["time_sec"]  # half a pair reads nothing
    assert unread_time_fields(["x", "y", "z", "intensity", "ring"]) == []


@pytest.fixture(scope="module")
def sample_scans():
    """The first 25 scans of the sample drive (a moving robot: deskew changes the poses)."""
    with open_log(SAMPLE_LOG) as reader:
        scans = []
        for scan in reader.scans():
            scans.append((scan.stamp_ns, scan.points, scan.times))
            if len(scans) == 25:
                return scans
    raise AssertionError("the sample log has fewer than 25 scans")


def _build(tmp_path: Path, log: Path, name: str):
    warnings: list[str] = []
    config = BuildConfig(odometry=OdometryConfig(voxel_size=0.5, max_range=30.0), topic=TOPIC)
    result = build_datagraph(log, tmp_path / name, config, on_warning=warnings.append)
    assert result.warnings == warnings
    graph = json.loads((result.store / "graph.json").read_text())["graph"]
    return (result.store / "trajectory.tum").read_text(), graph, warnings


@pytest.mark.slow  # KISS-ICP builds
@pytest.mark.parametrize("pair", PAIRS[:2])
def test_split_time_deskews_as_a_single_time_field(tmp_path, sample_scans, pair):
    single = write_ros2_mcap(tmp_path / "single.mcap", TOPIC, sample_scans, layout="ouster")
    split = write_ros1_bag(tmp_path / "split.bag", TOPIC, sample_scans, layout="split", time_names=pair)
    none = write_ros2_mcap(tmp_path / "none.mcap", TOPIC, sample_scans, layout="plain")
    traj_single, g_single, w_single = _build(tmp_path, single, "single.datagraph")
    traj_split, g_split, w_split = _build(tmp_path, split, "split.datagraph")
    traj_none, g_none, _ = _build(tmp_path, none, "none.datagraph")
    assert g_split["scans"]["no_deskew_no_times"] == 0 and g_split["scans"]["registered"] == 25
    assert g_split["scans"]["unread_time_fields"] == []
    assert traj_split == traj_single  # identical poses and pose times
    assert traj_none != traj_single  # the times do change the poses: deskew happened
    assert g_none["scans"]["no_deskew_no_times"] == 25
    assert w_split == w_single == []


@pytest.mark.slow
def test_unread_time_field_is_said_once_and_recorded(tmp_path, sample_scans):
    log = write_ros2_mcap(tmp_path / "foo.mcap", TOPIC, sample_scans, layout="velodyne", time_names=("foo_time",))
    _, graph, warnings = _build(tmp_path, log, "foo.datagraph")
    assert warnings == [
        f"scans on {TOPIC} have field(s) that look like per-point times but are not read: foo_time; those scans "
        "are not deskewed (datagraph reads t/time/timestamp/timestamps/offset_time, or seconds + nanoseconds "
        "such as time_sec + time_nsec)"
    ]
    assert graph["scans"]["unread_time_fields"] == ["foo_time"]
    assert graph["scans"]["no_deskew_no_times"] == 25
