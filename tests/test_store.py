"""The store layer on its own: PLY files, schema validation, hostile paths, atomic writes."""

from __future__ import annotations

import json
import os

import networkx as nx
import numpy as np
import pytest

from datagraph_cli.build.kiss import voxel_downsample
from datagraph_cli.build.places import FreeSpaceMap, fit_budget
from datagraph_cli.errors import StoreError
from datagraph_cli.graph.store import FORMAT_VERSION, StoreWriter, load_store
from datagraph_cli.io.ply import parse_ply, read_ply, write_ply


def _graph(ply="nodes/0.ply", **over):
    node = {
        "id": 0,
        "position": [0, 0, 0],
        "orientation": [0, 0, 0, 1],
        "time_range": [0, 1],
        "scans": 1,
        "points": 3,
        "ply": ply,
    }
    node.update(over)
    return {
        "directed": False,
        "multigraph": False,
        "graph": {"format_version": FORMAT_VERSION},
        "nodes": [node],
        "edges": [],
    }


def _make_store(tmp_path, graph=None, points=None):
    root = tmp_path / "s.datagraph"
    (root / "nodes").mkdir(parents=True)
    write_ply(root / "nodes" / "0.ply", points if points is not None else np.eye(3))
    (root / "graph.json").write_text(json.dumps(graph or _graph()))
    return root


def test_ply_roundtrip_and_open3d_reads_it(tmp_path):
    import open3d as o3d

    pts = np.random.default_rng(0).normal(size=(1000, 3)) * 10
    write_ply(tmp_path / "a.ply", pts)
    back = read_ply(tmp_path / "a.ply")
    assert np.allclose(back, pts, atol=1e-5)
    pcd = o3d.io.read_point_cloud(str(tmp_path / "a.ply"))
    assert np.allclose(np.asarray(pcd.points), pts, atol=1e-5)


def test_ply_refuses_garbage_and_truncation(tmp_path):
    with pytest.raises(StoreError, match="not a PLY"):
        parse_ply(b"hello", "x")
    write_ply(tmp_path / "a.ply", np.ones((100, 3)))
    data = (tmp_path / "a.ply").read_bytes()
    with pytest.raises(StoreError, match="truncated"):
        parse_ply(data[:-10], "a.ply")


def test_voxel_downsample_one_point_per_voxel_and_budget():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 1, size=(20000, 3))
    out = voxel_downsample(pts, 0.1)
    keys = {tuple(k) for k in np.floor(out / 0.1).astype(int)}
    assert len(keys) == len(out) == 1000
    fitted, voxel = fit_budget(pts, 0.05, 500)
    assert len(fitted) <= 500 and voxel > 0.05


def test_free_space_map_sees_a_wall():
    m = FreeSpaceMap(cell=0.1, robot_height=1.2)
    # a wall along x=2 from y=-3..3 at robot height, floor around, sensor 0.6 m up
    wall = np.array([[2.0, y, z] for y in np.arange(-3, 3, 0.05) for z in np.arange(0.0, 1.0, 0.1)])
    floor = np.array([[x, y, -0.6] for x in np.arange(-1, 4, 0.1) for y in np.arange(-3, 3, 0.1)])
    for _ in range(3):
        m.add_scan(np.vstack([wall, floor]), np.zeros(3))
    assert abs(m.sensor_height() - 0.6) < 0.05
    assert not m.segment_clear(np.array([0, 0]), np.array([3.5, 0]), 0.2)
    assert m.segment_clear(np.array([0, -2]), np.array([1.5, 2]), 0.2, need_floor=0.8)


def test_load_store_roundtrip(tmp_path):
    root = _make_store(tmp_path)
    store = load_store(root)
    assert isinstance(store.graph, nx.Graph) and list(store.graph.nodes) == [0]
    snap = store.snapshot(0)
    assert snap.points.shape == (3, 3) and len(snap.content_hash) == 64
    data = json.loads((root / "graph.json").read_text())
    g = nx.node_link_graph(data, edges="edges")
    assert g.nodes[0]["ply"] == "nodes/0.ply"


@pytest.mark.parametrize("ply", ["/etc/passwd", "../outside.ply", "nodes/../../x.ply", "C:\\x.ply"])
def test_hostile_ply_paths_are_refused(tmp_path, ply):
    root = _make_store(tmp_path, _graph(ply=ply))
    with pytest.raises(StoreError, match="ply"):
        load_store(root)


def test_symlink_outside_the_store_is_refused(tmp_path):
    root = _make_store(tmp_path)
    outside = tmp_path / "secret.ply"
    write_ply(outside, np.ones((3, 3)))
    os.remove(root / "nodes" / "0.ply")
    os.symlink(outside, root / "nodes" / "0.ply")
    store = load_store(root)
    with pytest.raises(StoreError, match="outside the store"):
        store.snapshot(0)


def test_corrupt_newer_deep_and_missing(tmp_path):
    with pytest.raises(StoreError, match="no store"):
        load_store(tmp_path / "nope")
    root = _make_store(tmp_path)
    (root / "graph.json").write_text("{not json")
    with pytest.raises(StoreError, match="not valid JSON"):
        load_store(root)
    (root / "graph.json").write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(StoreError):
        load_store(root)
    g = _graph()
    g["graph"]["format_version"] = FORMAT_VERSION + 1
    (root / "graph.json").write_text(json.dumps(g))
    with pytest.raises(StoreError, match="upgrade datagraph"):
        load_store(root)
    g = _graph()
    del g["nodes"][0]["position"]
    (root / "graph.json").write_text(json.dumps(g))
    with pytest.raises(StoreError, match="schema at nodes.0.position"):
        load_store(root)
    (root / "graph.json").unlink()
    with pytest.raises(StoreError, match="graph.json is missing"):
        load_store(root)


def test_missing_node_cloud_is_a_clear_error(tmp_path):
    root = _make_store(tmp_path)
    (root / "nodes" / "0.ply").unlink()
    with pytest.raises(StoreError, match="node 0: its cloud nodes/0.ply is missing"):
        load_store(root).snapshot(0)


def test_store_writer_is_atomic(tmp_path):
    target = tmp_path / "x.datagraph"
    with pytest.raises(RuntimeError):
        with StoreWriter(target) as w:
            write_ply(w.nodes_dir / "0.ply", np.eye(3))
            raise RuntimeError("crash mid-build")
    assert not target.exists() and not list(tmp_path.iterdir())
    with StoreWriter(target) as w:
        write_ply(w.nodes_dir / "0.ply", np.eye(3))
        w.commit(_graph())
    assert load_store(target).nodes[0].points == 3
    with pytest.raises(StoreError) as err:
        StoreWriter(target)
    assert str(err.value) == (
        f"{target} already holds a datagraph store; pass `force` to replace it or choose another `output`"
    )
    assert err.value.param == "force"
    with StoreWriter(target, force=True) as w:
        write_ply(w.nodes_dir / "0.ply", np.ones((5, 3)))
        w.commit(_graph(points=5))
    assert load_store(target).nodes[0].points == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.datagraph"]
