"""End to end on the bundled sample log: build with real KISS-ICP, check against ground truth, query.

The sample log is a simulated building (see sample_logs/README.md); its ground-truth trajectory and
scene description (object positions in the odometry frame) sit beside it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from datagraph_cli import build_datagraph, load_store
from datagraph_cli.io.trajectory import ate_rmse, interpolate_poses, read_tum

CLI = [sys.executable, "-m", "datagraph_cli"]
SAMPLE_LOG = Path(__file__).resolve().parent.parent / "sample_logs" / "building.mcap"
GT = SAMPLE_LOG.with_name("building_gt.tum")
SCENE = SAMPLE_LOG.with_name("building_scene.json")

# A direct KISS-ICP run on this log with the same settings (kiss-icp 1.3.0, voxel 0.3 m, range
# 0.4-30 m, deskew; see sample_logs/README.md) reaches an ATE of about 0.06 m after SE(3) alignment.
# The build feeds KISS-ICP the same scans, so its trajectory must be as good; the bound leaves room
# for TBB's nondeterministic reductions across machines, not for a worse pipeline.
ATE_BOUND_M = 0.15


@pytest.fixture(scope="module")
def built(sample_build, tmp_path_factory):
    """(BuildResult, Store) of the session's sample build, on a copy: the queries here write its cache."""
    result, path = sample_build
    copy = tmp_path_factory.mktemp("sample") / "building.datagraph"
    shutil.copytree(path, copy, ignore=shutil.ignore_patterns("cache.sqlite*"))
    return result, load_store(copy)


@pytest.fixture(scope="module")
def scene():
    return json.loads(SCENE.read_text())


def _run(*args):
    r = subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=300)
    assert "Traceback" not in r.stderr, r.stderr
    return r


def test_trajectory_matches_ground_truth(built):
    result, store = built
    stamps, poses = read_tum(store.root / "trajectory.tum")
    gt_stamps, gt_poses = read_tum(GT)
    assert len(stamps) == result.scans_registered == len(gt_stamps)
    # Our poses are at each scan's latest point; the ground truth at the header stamps.
    gt_at = interpolate_poses(gt_stamps, gt_poses, stamps)
    ate = ate_rmse(poses, gt_at)
    assert ate < ATE_BOUND_M, f"ATE {ate:.3f} m"
    gt_len = float(np.linalg.norm(np.diff(gt_poses[:, :3, 3], axis=0), axis=1).sum())
    assert abs(result.path_length_m - gt_len) / gt_len < 0.12
    kitti = (store.root / "trajectory.kitti").read_text().splitlines()
    assert len(kitti) == len(stamps) and len(kitti[0].split()) == 12


def test_every_node_is_a_real_local_snapshot(built):
    _, store = built
    budget = store.meta["segmentation"]["max_points_per_node"]
    for nid, rec in store.nodes.items():
        pts, digest = store.load_points(nid)
        assert 1000 < len(pts) == rec.points <= budget
        assert digest == rec.content_hash
        horiz = np.hypot(*(pts[:, :2] - np.array(rec.position[:2])).T)
        assert np.median(horiz) < 5.0 and horiz.max() < 5.0 + 2 * 3.0 + 1e-3
        assert rec.scans > 0 and rec.time_range[0] <= rec.time_range[1]


def test_a_node_knows_where_the_robot_stood_for_its_scans(built):
    # One position per scan of the node's visits, from the store's trajectory; the node's own pose is one
    # of them (a scan's), and they lie where its cloud was seen from.
    _, store = built
    for nid, rec in store.nodes.items():
        stood = store.stood_at(nid)
        assert stood.shape == (rec.scans, 2)
        assert np.hypot(*(stood - np.array(rec.position[:2])).T).min() < 1e-3
        assert np.array_equal(store.snapshot(nid).extra["stood_at"], stood)


def test_graph_connected_and_revisits_merged(built, scene):
    result, store = built
    g = store.graph
    assert nx.is_connected(g)
    assert {d["kind"] for _, _, d in g.edges(data=True)} <= {"traversed", "proximity"}
    # The robot drives the corridor out and back: cut into fresh 3 m places it would make about
    # path / 3 nodes; merged revisits make far fewer, and corridor places hold two visits or more.
    assert result.nodes < 0.7 * result.path_length_m / 3.0
    revisited = [n for n in store.nodes.values() if len(n.visits) >= 2]
    assert len(revisited) >= 3
    pos = np.array([n.position for n in store.nodes.values()])
    d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1) + np.eye(len(pos)) * 99
    assert d.min() > 1.0  # no place duplicated on the way back
    # Every room the robot entered got a node of its own inside it.
    for room in scene["rooms"]:
        if room["visited"]:
            lo, hi = np.array(room["min"][:2]), np.array(room["max"][:2])
            assert any(((p[:2] > lo) & (p[:2] < hi)).all() for p in pos), room["name"]


def test_store_reloads_through_networkx_and_info(built):
    _, store = built
    data = json.loads((store.root / "graph.json").read_text())
    g = nx.node_link_graph(data, edges="edges")
    assert sorted(g.nodes) == sorted(store.nodes)
    assert data["graph"]["topic"] == "/velodyne_points" and data["graph"]["truncated"] is False
    info = json.loads(_run("info", store.root, "--json").stdout)
    assert info["nodes"] == len(store.nodes) and info["components"] == 1


def _nearest_node(store, xy):
    return min(store.nodes, key=lambda n: np.hypot(*(np.array(store.nodes[n].position[:2]) - xy)))


def test_person_lying_in_corridor_found_at_its_node_from_far_away(built, scene):
    _, store = built
    person = next(o for o in scene["objects"] if o["label"] == "person_lying")
    target = _nearest_node(store, np.array(person["center"][:2]))
    start = 0
    hops = nx.shortest_path_length(store.graph, start, target)
    assert hops >= 3, "the start must be several hops from the person"
    r = _run(
        "query-near",
        store.root,
        "is there a person lying on the floor?",
        "--node",
        start,
        "--stop-on-found",
        "--json",
        "--no-cache",
    )
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    assert [row["hop"] for row in rows] == sorted(row["hop"] for row in rows)
    assert all(row["found"] is False for row in rows[:-1])
    # It stops at the first node that measures the body (one that sees it from further along the
    # corridor, or the body's own), and says where it lies.
    hop = {row["node"]: row["hop"] for row in rows}
    assert rows[-1]["found"] is True and rows[-1]["hop"] <= hops and hop.get(target, hops) >= rows[-1]["hop"]
    (det,) = rows[-1]["detections"]
    assert np.hypot(*(np.array(det["position"][:2]) - np.array(person["center"][:2]))) < 0.5
    assert rows[-1]["backend"] == "builtin" and len(rows) < len(store.nodes) + 1
    assert "stopped: found" in r.stderr


def _node_inside(store, room):
    lo, hi = np.array(room["min"][:2]), np.array(room["max"][:2])
    inside = [
        n
        for n, rec in store.nodes.items()
        if ((np.array(rec.position[:2]) > lo) & (np.array(rec.position[:2]) < hi)).all()
    ]
    assert inside, f"no node inside room {room['name']}"
    return inside[0]


def test_empty_room_reports_no_objects(built, scene):
    _, store = built
    room = next(r for r in scene["rooms"] if r["empty"] and r["visited"])
    node = _node_inside(store, room)
    r = _run("query-path", store.root, "how many objects are there?", "--path", node, "--json", "--no-cache")
    row = json.loads(r.stdout.splitlines()[0])
    assert row["node"] == node and row["found"] is False, row["answer"]


def test_gas_cylinder_room_shows_standing_cylinders(built, scene):
    _, store = built
    room = next(r for r in scene["rooms"] if r["gas_cylinders"])
    node = _node_inside(store, room)
    r = _run("query-path", store.root, "any vertical cylinder taller than 1 m?", "--path", node, "--json", "--no-cache")
    row = json.loads(r.stdout.splitlines()[0])
    assert row["found"] is True, row["answer"]
    cyl = [o for o in scene["objects"] if o["label"] == "gas_cylinder"]
    centre = np.mean([o["center"][:2] for o in cyl], axis=0)
    objs = row["details"]["measurements"]["objects"]
    near = [o for o in objs if o["in_node_area"] and np.hypot(*(np.array(o["centre"][:2]) - centre)) < 0.6]
    assert near and all(1.0 < o["height"] < 1.8 for o in near)


def test_render_map_colours_the_found_node_and_node_views(built, tmp_path):
    from PIL import Image

    from datagraph_cli.ask.answers import read_answers
    from datagraph_cli.render.map import render_store_map
    from datagraph_cli.render.style import ANSWER_COLOURS

    _, store = built
    answers = tmp_path / "a.jsonl"
    r = _run("query-near", store.root, "is there a person lying on the floor?", "--node", 0, "--json")
    answers.write_text(r.stdout)
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    found = [row["node"] for row in rows if row["found"] is True]
    not_found = [row["node"] for row in rows if row["found"] is False]
    assert found and not_found
    img, T = render_store_map(store, answers=read_answers(answers))
    for node, colour in [(found[0], "found"), (not_found[0], "not_found")]:
        px, py = T.world_to_pixel(store.nodes[node].position[:2])
        assert img.getpixel((int(round(px)), int(round(py))))[:3] == ANSWER_COLOURS[colour]
    assert _run("render", store.root, "-o", tmp_path / "map.png", "--answers", answers).returncode == 0
    assert Image.open(tmp_path / "map.png").size == img.size
    assert _run("render", store.root, "--node", 0, "-o", tmp_path / "n.png").returncode == 0
    assert Image.open(tmp_path / "n.png").size == (1024, 512)


def test_render_draws_the_most_telling_answer_of_each_node(built, tmp_path):
    # A node not found on one route and found on another is drawn found; a node whose answer failed is
    # drawn as an error; the rest keep the plain marker.
    from PIL import Image

    from datagraph_cli.ask.answers import read_answers
    from datagraph_cli.render.map import render_store_map
    from datagraph_cli.render.style import ANSWER_COLOURS, MARKER_FILL

    _, store = built
    rows = [
        {"node": 0, "route": 0, "step": 0, "hop": 0, "found": True, "error": None},
        {"node": 1, "route": 0, "step": 1, "hop": 1, "found": False, "error": None},
        {"node": 0, "route": 1, "step": 0, "hop": 0, "found": False, "error": None},
        {"node": 2, "route": 1, "step": 1, "hop": 1, "found": None, "error": "LMM server timed out"},
        {"route_summary": {"route": 0, "verdict": "not found"}},
    ]
    answers = tmp_path / "answers.jsonl"
    answers.write_text("".join(json.dumps(r) + "\n" for r in rows))
    r = _run("render", store.root, "-o", tmp_path / "map.png", "--answers", answers)
    assert r.returncode == 0, r.stderr
    drawn = Image.open(tmp_path / "map.png").convert("RGB")
    img, T = render_store_map(store, answers=read_answers(answers))
    assert drawn.tobytes() == img.tobytes()
    want = {0: ANSWER_COLOURS["found"], 1: ANSWER_COLOURS["not_found"], 2: ANSWER_COLOURS["error"], 3: MARKER_FILL}
    for node, colour in want.items():
        px, py = T.world_to_pixel(store.nodes[node].position[:2])
        assert drawn.getpixel((int(round(px)), int(round(py)))) == colour, node


def test_save_views_keeps_what_the_model_saw(built, tmp_path):
    from PIL import Image

    _, store = built
    views = tmp_path / "views"
    r = _run(
        "query-path",
        store.root,
        "how high is the ceiling?",
        "--path",
        "0,1",
        "--save-views",
        views,
        "--lmm-image-size",
        256,
        "--no-cache",
        "--json",
    )
    assert r.returncode == 0, r.stderr
    files = sorted(p.name for p in views.iterdir())
    assert files == ["node00000_oblique.png", "node00000_top.png", "node00001_oblique.png", "node00001_top.png"]
    img = Image.open(views / "node00001_top.png")
    assert img.size == (256, 256) and len(np.unique(np.asarray(img.convert("RGB")).reshape(-1, 3), axis=0)) > 10


def test_query_order_on_the_built_store_is_networkx_bfs(built):
    from datagraph_cli.graph.traverse import plan_near

    _, store = built
    g = store.graph
    for start in g.nodes:
        plan = plan_near(g, start)
        hops = nx.single_source_shortest_path_length(g, start)
        dist = nx.single_source_dijkstra_path_length(g, start, weight="distance_m")
        assert [v.node for v in plan.visits] == sorted(hops, key=lambda v: (hops[v], round(dist[v], 6), v))
        metric = plan_near(g, start, order="metric")
        assert [v.distance_m for v in metric.visits] == sorted(v.distance_m for v in metric.visits)


def test_topics_lists_the_sample_log(tmp_path):
    r = _run("topics", SAMPLE_LOG, "--json")
    assert r.returncode == 0
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    assert rows == [
        {
            "topic": "/velodyne_points",
            "type": "sensor_msgs/msg/PointCloud2",
            "count": 371,
            "encoding": "cdr",
            "role": "lidar",
        }
    ]


def test_nodes_keep_rooms_apart_by_ground_truth(built, scene):
    """Where the robot really was (ground truth) during each node's scans: no node spans two rooms,
    and every room the robot entered has a node of its own (most of its scans inside that room)."""
    _, store = built
    stamps = read_tum(store.root / "trajectory.tum")[0] / 1e9
    gt_xy = read_tum(GT)[1][:, :2, 3]
    assert len(stamps) == len(gt_xy)

    def room_of(xy, inset=0.3):  # 0.3 m inside the walls: a doorway is no room's
        for r in scene["rooms"]:
            lo, hi = np.array(r["min"][:2]) + inset, np.array(r["max"][:2]) - inset
            if (xy >= lo).all() and (xy <= hi).all():
                return r["name"]
        return None

    own = set()
    for nid, rec in store.nodes.items():
        where = [
            room_of(gt_xy[i])
            for t0, t1 in rec.visits
            for i in np.flatnonzero((stamps >= t0 - 1e-6) & (stamps <= t1 + 1e-6))
        ]
        assert len(where) == rec.scans
        rooms = {r for r in where if r is not None}
        assert len(rooms) <= 1, f"node {nid} has scans in rooms {sorted(rooms)}"
        if rooms and where.count(next(iter(rooms))) > len(where) / 2:
            own.add(next(iter(rooms)))
    assert own == {r["name"] for r in scene["rooms"] if r["visited"]}


def test_overlapped_build_writes_the_same_store(built, tmp_path):
    """``BuildConfig(overlap=True)`` (reader and segment threads) is a scheduling choice only: the same
    graph, trajectory and node clouds as the serial build. Not bit for bit: KISS-ICP's TBB reductions
    sum in whatever order the threads ran, so poses can differ in the last bits under other load (and a
    point then falls into the neighbouring voxel)."""
    from datagraph_cli import BuildConfig

    result, store = built
    out = tmp_path / "overlap.datagraph"
    res2 = build_datagraph(SAMPLE_LOG, out, BuildConfig(overlap=True))
    other = load_store(out)
    assert (res2.nodes, res2.edges, res2.scans_registered) == (result.nodes, result.edges, result.scans_registered)
    a, b = (json.loads((s.root / "graph.json").read_text()) for s in (store, other))
    assert [(e["source"], e["target"], e["kind"]) for e in a["edges"]] == [
        (e["source"], e["target"], e["kind"]) for e in b["edges"]
    ]
    for na, nb in zip(a["nodes"], b["nodes"]):
        assert na["scans"] == nb["scans"] and na["visits"] == nb["visits"]
        assert np.allclose(na["position"], nb["position"], atol=1e-3)
        assert abs(na["points"] - nb["points"]) <= 0.01 * na["points"], (na["id"], na["points"], nb["points"])
    ta, tb = read_tum(store.root / "trajectory.tum"), read_tum(out / "trajectory.tum")
    assert np.array_equal(ta[0], tb[0]) and np.abs(ta[1] - tb[1]).max() < 1e-6
    assert a["graph"]["log"]["sha256"] == b["graph"]["log"]["sha256"] and len(a["graph"]["log"]["sha256"]) == 64
