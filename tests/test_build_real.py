"""`datagraph build` on real sensor data (KITTI HDL-64E frames written into real logs) and the CLI around it."""

from __future__ import annotations

import json
import subprocess
import sys

import networkx as nx
import numpy as np
import pytest
from logwriters import write_ros1_bag, write_ros2_mcap

from datagraph_cli import BuildConfig, OdometryConfig, build_datagraph, load_store
from datagraph_cli.errors import StoreError
from datagraph_cli.io.trajectory import read_tum

CLI = [sys.executable, "-m", "datagraph_cli"]


@pytest.fixture(scope="module")
def kitti_scans(shared_real):
    d = shared_real / "kitti00"
    times = [float(x) for x in (d / "times.txt").read_text().split()]
    scans = []
    for i, f in enumerate(sorted((d / "velodyne").glob("*.bin"))):
        pts = np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        scans.append((1_700_000_000_000_000_000 + int(round(times[i] * 1e9)), pts, None))
    return scans


def _kitti_config():
    # Outdoor car data: KISS-ICP's outdoor settings, not our indoor defaults.
    return BuildConfig(odometry=OdometryConfig(voxel_size=1.0, max_range=100.0, min_range=2.0))


@pytest.mark.parametrize("writer", ["mcap", "bag"])
def test_build_kitti_frames(tmp_path, kitti_scans, writer):
    log = tmp_path / ("k.mcap" if writer == "mcap" else "k.bag")
    if writer == "mcap":
        write_ros2_mcap(log, "/velodyne_points", kitti_scans, layout="plain")
    else:
        write_ros1_bag(log, "/velodyne_points", kitti_scans, layout="plain")
    res = build_datagraph(log, tmp_path / "k.datagraph", _kitti_config())
    assert res.scans_registered == 11
    # Raw KISS-ICP makes 7.57 m of these frames (ground truth 8.58 m): the build must not lose or add motion.
    assert 7.0 < res.path_length_m < 8.8
    store = load_store(res.store)
    assert store.graph.number_of_nodes() == res.nodes >= 2
    assert nx.is_connected(store.graph)
    # an ordinary drive: the car moving at the first frame is no registration jump (it was: every node
    # degraded, from -0.9 s into the log)
    assert not store.provenance.odometry_health.degraded and not any("degraded" in w for w in res.warnings)
    stamps, poses = read_tum(res.store / "trajectory.tum")
    assert len(stamps) == 11
    assert stamps[0] == kitti_scans[0][0]  # no per-point time: the pose is at the header stamp
    for nid, rec in store.nodes.items():
        pts, _ = store.load_points(nid)
        assert 0 < len(pts) == rec.points <= 40000
        horiz = np.hypot(*(pts[:, :2] - np.array(rec.position[:2])).T)
        # Points within the snapshot radius (5 m) of a member scan; members lie within the node
        # spacing (3 m) of the scan that opened the node, as does the node's own (medoid) position.
        assert horiz.max() <= 5.0 + 2 * 3.0 + 1e-3
    data = json.loads((res.store / "graph.json").read_text())
    g = nx.node_link_graph(data, edges="edges")
    assert set(g.nodes) == set(store.nodes)
    for _, _, e in g.edges(data=True):
        assert e["kind"] in ("traversed", "proximity") and e["distance_m"] > 0


def test_build_refuses_existing_store_and_force_replaces(tmp_path, kitti_scans):
    log = write_ros2_mcap(tmp_path / "k.mcap", "/velodyne_points", kitti_scans[:4], layout="plain")
    out = tmp_path / "k.datagraph"
    build_datagraph(log, out, _kitti_config())
    before = (out / "graph.json").read_bytes()
    r = subprocess.run([*CLI, "build", str(log), "-o", str(out), "-q"], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip() == (
        f"error: {out} already holds a datagraph store; pass --force to replace it or choose another -o"
    )
    assert (out / "graph.json").read_bytes() == before
    r = subprocess.run(
        [
            *CLI,
            "build",
            str(log),
            "-o",
            str(out),
            "-q",
            "--force",
            "--json",
            "--voxel-size",
            "1.0",
            "--max-range",
            "100",
            "--min-range",
            "2",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["scans_registered"] == 4 and summary["store"] == str(out)
    info = json.loads(subprocess.run([*CLI, "info", str(out), "--json"], capture_output=True, text=True).stdout)
    assert info["nodes"] == summary["nodes"] and info["topic"] == "/velodyne_points"
    assert info["scans"]["registered"] == 4


def test_missing_log_is_one_line_error_and_no_store(tmp_path):
    r = subprocess.run(
        [*CLI, "build", str(tmp_path / "nope.mcap"), "-o", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert r.returncode == 2
    assert r.stderr.strip() == (
        f"error: no such file or folder: {tmp_path / 'nope.mcap'} — "
        "expected a ROS 2/ROS 1 .mcap, a ROS 1 .bag or a ROS 2 bag folder"
    )
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(StoreError):
        load_store(tmp_path / "x")
