"""datagraph export: the store and its answers as an MCAP of Foxglove's schemas, read back with the mcap
reader and decoded with the schemas' own protobuf classes.

The answers are real: the builtin analyst's query-all, query-path and query-near on the sample store.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from datagraph_cli import export_mcap, load_store
from datagraph_cli.io.ply import write_ply
from datagraph_cli.io.trajectory import read_tum
from datagraph_cli.render.style import ANSWER_COLOURS, MARKER_FILL

CLI = [sys.executable, "-m", "datagraph_cli"]
CLASSES = {
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.PosesInFrame": PosesInFrame,
    "foxglove.PointCloud": PointCloud,
    "foxglove.FrameTransforms": FrameTransforms,
}


def run(*args: object, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=600, cwd=cwd)


def read_mcap(path: Path) -> list[tuple[str, int, object]]:
    """(topic, log time, decoded message) of every message, in file order; each schema is a Foxglove one."""
    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            out.append((channel.topic, message.log_time, CLASSES[schema.name].FromString(message.data)))
    return out


def entities(messages, topic: str) -> dict[str, tuple[int, object]]:
    """entity id -> (log time of its message, the entity) on a SceneUpdate topic."""
    return {e.id: (t, e) for top, t, m in messages if top == topic for e in m.entities}


def rgb(colour) -> tuple[int, int, int]:
    return round(colour.r * 255), round(colour.g * 255), round(colour.b * 255)


@pytest.fixture(scope="module")
def exported(sample_answers, tmp_path_factory):
    """The export of the sample store with its query-all answers, read back."""
    store, files = sample_answers
    target = tmp_path_factory.mktemp("review") / "review.mcap"
    r = run("export", store, "-o", target, "--answers", files["all"], "--json")
    assert r.returncode == 0, r.stderr
    return store, json.loads(r.stdout), read_mcap(target)


def test_one_entity_per_node_at_its_place_and_first_visit(exported):
    store_path, summary, messages = exported
    store = load_store(store_path)
    nodes = entities(messages, "/datagraph/nodes")
    assert sorted(nodes) == sorted(f"node/{n}" for n in store.nodes) and summary["nodes"] == len(store.nodes)
    for n, rec in store.nodes.items():
        t, e = nodes[f"node/{n}"]
        (sphere,) = e.spheres
        (text,) = e.texts
        p = sphere.pose.position
        assert (p.x, p.y, p.z) == pytest.approx(rec.position)
        assert text.text.startswith(f"node {n} · ") and e.frame_id == "datagraph_map"
        assert abs(t - rec.visits[0][0] * 1e9) < 1e3  # ns: graph.json keeps visits as float seconds
        assert e.timestamp.seconds * 10**9 + e.timestamp.nanos == t


def test_edges_are_line_lists_of_their_kind(exported):
    store_path, summary, messages = exported
    store = load_store(store_path)
    edges = entities(messages, "/datagraph/edges")
    assert len(edges) == len(store.data.edges) == summary["edges"]
    colours = {}
    for e in store.data.edges:
        t, ent = edges[f"edge/{e.kind}/{e.source}-{e.target}"]
        (line,) = ent.lines
        assert line.type == LinePrimitive.LINE_LIST
        ends = [(p.x, p.y, p.z) for p in line.points]
        assert ends == [pytest.approx(store.nodes[e.source].position), pytest.approx(store.nodes[e.target].position)]
        first = max(store.nodes[e.source].visits[0][0], store.nodes[e.target].visits[0][0])
        assert abs(t - first * 1e9) < 1e3  # when the later of its nodes appears
        colours.setdefault(e.kind, set()).add(rgb(line.color))
    assert all(len(c) == 1 for c in colours.values()) and len(set().union(*colours.values())) == len(colours)


def test_each_merged_detection_of_query_all_is_a_cube_with_its_label_and_count(sample_answers, exported):
    _, files = sample_answers
    _, summary, messages = exported
    *_, last = [json.loads(line) for line in files["all"].read_text().splitlines()]
    objects = last["aggregate"]["objects"]
    assert len(objects) == 3  # the sample's three gas cylinders
    cubes = entities(messages, "/datagraph/detections")
    assert sorted(cubes) == [f"answers0/object{i}" for i in (1, 2, 3)] and summary["objects"] == 3
    for i, o in enumerate(objects, 1):
        _, e = cubes[f"answers0/object{i}"]
        (cube,) = e.cubes
        (text,) = e.texts
        assert (cube.pose.position.x, cube.pose.position.y, cube.pose.position.z) == pytest.approx(o["position"])
        assert (cube.size.x, cube.size.y, cube.size.z) == pytest.approx(o["size"])
        assert text.text.startswith(f"{o['label']} ({i}/3)") and f"node {o['nodes'][0]}" in text.text


def test_nodes_are_coloured_by_answer(sample_answers, exported, tmp_path):
    store, files = sample_answers
    _, _, messages = exported
    rows = [json.loads(line) for line in files["all"].read_text().splitlines()]
    found = {r["node"]: r["found"] for r in rows if "node" in r}
    nodes = entities(messages, "/datagraph/nodes")
    expected = {n: ANSWER_COLOURS["found" if f else "not_found"] for n, f in found.items()}
    assert {n: rgb(nodes[f"node/{n}"][1].spheres[0].color) for n in found} == expected
    assert {True, False} <= set(found.values())  # both colours are tested
    # A stop at the first yes leaves nodes not asked; an undecided answer is unknown.
    near = [json.loads(line) for line in files["near"].read_text().splitlines()]
    asked_nodes = {r["node"] for r in near}
    assert asked_nodes == {4}  # the person is found at the start
    unsure = [dict(r, found=None) if r.get("node") == 3 else r for r in rows]
    undecided = tmp_path / "undecided.jsonl"
    undecided.write_text("".join(json.dumps(r) + "\n" for r in unsure))
    for answers, colour_of in (
        (files["near"], lambda n: ANSWER_COLOURS["found"] if n in asked_nodes else MARKER_FILL),
        (undecided, lambda n: ANSWER_COLOURS["unknown"] if n == 3 else expected[n]),
    ):
        export_mcap(store, tmp_path / "r.mcap", [answers], clouds=False)
        nodes = entities(read_mcap(tmp_path / "r.mcap"), "/datagraph/nodes")
        assert {n: rgb(nodes[f"node/{n}"][1].spheres[0].color) for n in found} == {n: colour_of(n) for n in found}


def test_a_degraded_node_is_marked(sample_answers, tmp_path):
    store, _ = sample_answers
    copy = tmp_path / "degraded.datagraph"
    shutil.copytree(store, copy, ignore=shutil.ignore_patterns("cache.sqlite*"))
    graph = json.loads((copy / "graph.json").read_text())
    graph["nodes"][3]["degraded"] = True
    (copy / "graph.json").write_text(json.dumps(graph))
    export_mcap(copy, tmp_path / "r.mcap", clouds=False)
    nodes = entities(read_mcap(tmp_path / "r.mcap"), "/datagraph/nodes")
    marked = {i for i, (_, e) in nodes.items() if e.lines}
    assert marked == {"node/3"} and "DEGRADED" in nodes["node/3"][1].texts[0].text
    assert "DEGRADED" not in nodes["node/2"][1].texts[0].text
    assert rgb(nodes["node/3"][1].spheres[0].color) == MARKER_FILL  # not asked, and degraded


def test_every_route_of_a_path_query_is_a_line_strip(sample_answers, tmp_path):
    store, files = sample_answers
    rows = [json.loads(line) for line in files["path"].read_text().splitlines()]
    summaries = [r["route_summary"] for r in rows if "route_summary" in r]
    res = export_mcap(store, tmp_path / "r.mcap", [files["all"], files["path"]], clouds=False)
    messages = read_mcap(tmp_path / "r.mcap")
    routes = entities(messages, "/datagraph/routes")
    assert sorted(routes) == [f"answers1/route{s['route']}" for s in summaries] and res.routes == 2
    st = load_store(store)
    for s in summaries:
        _, e = routes[f"answers1/route{s['route']}"]
        (line,) = e.lines
        assert line.type == LinePrimitive.LINE_STRIP
        assert [(p.x, p.y) for p in line.points] == [pytest.approx(st.nodes[n].position[:2]) for n in s["nodes"]]
    # Two answers files: each node's label gives its status under each.
    label = entities(messages, "/datagraph/nodes")["node/5"][1].texts[0].text
    assert label == "node 5 · 1: not found · 2: not asked"


def test_every_message_is_stamped_inside_the_log_span(exported):
    store_path, summary, messages = exported
    stamps, poses = read_tum(store_path / "trajectory.tum")
    odo_stamps, odo_poses = read_tum(store_path / "trajectory_odometry.tum")
    times = [t for _, t, _ in messages]
    assert min(times) == stamps[0] and max(times) <= stamps[-1]
    assert times == sorted(times)  # written in log-time order
    by_topic: dict[str, list] = {}
    for topic, t, m in messages:
        by_topic.setdefault(topic, []).append((t, m))
    # Both trajectories whole, at the first scan; the sensor's transforms twice a second.
    (t, path), (t2, raw) = by_topic["/datagraph/trajectory"][0], by_topic["/datagraph/trajectory_odometry"][0]
    assert t == t2 == stamps[0] and len(path.poses) == len(poses) and len(raw.poses) == len(odo_poses)
    assert [p.position.x for p in raw.poses] == pytest.approx(odo_poses[:, 0, 3])
    assert [p.position.y for p in path.poses] == pytest.approx(poses[:, 1, 3])
    tfs = by_topic["/datagraph/tf"]
    kept = [t for t, _ in tfs]  # scans' stamps, twice a second, the first and the last
    assert set(kept) <= set(stamps.tolist()) and (kept[0], kept[-1]) == (stamps[0], stamps[-1])
    index = {t: i for i, t in enumerate(stamps.tolist())}
    for a, b in zip(kept, kept[1:-1]):  # each the first scan 0.5 s or more after the one before
        assert b - a >= 5e8 and stamps[index[b] - 1] - a < 5e8
    assert {tf.child_frame_id for _, m in tfs for tf in m.transforms} == {
        "datagraph_sensor",
        "datagraph_sensor_odometry",
    }
    assert all(tf.parent_frame_id == "datagraph_map" for _, m in tfs for tf in m.transforms)
    files = {"datagraph_sensor": (stamps, poses), "datagraph_sensor_odometry": (odo_stamps, odo_poses)}
    for t, m in tfs:  # each frame the pose of its own trajectory at that scan
        for tf in m.transforms:
            at, of = files[tf.child_frame_id]
            T = of[at.tolist().index(t)]
            assert (tf.translation.x, tf.translation.y, tf.translation.z) == pytest.approx(T[:3, 3])
    # A cloud per node, stamped at its visit, its points the node's PLY.
    store = load_store(store_path)
    clouds = by_topic["/datagraph/clouds"]
    assert len(clouds) == len(store.nodes) == summary["clouds"]
    for (t, cloud), n in zip(clouds, sorted(store.nodes, key=lambda n: store.nodes[n].visits[0][0])):
        assert cloud.timestamp.seconds * 10**9 + cloud.timestamp.nanos == t
        points = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 3)
        assert cloud.point_stride == 12 and [f.name for f in cloud.fields] == ["x", "y", "z"]
        np.testing.assert_array_equal(points, store.load_points(n)[0].astype("<f4"))


def test_no_clouds_leaves_the_clouds_out(sample_answers, tmp_path):
    store, _ = sample_answers
    r = run("export", store, "-o", tmp_path / "r.mcap", "--no-clouds")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"wrote {tmp_path / 'r.mcap'}: 8 nodes, 8 edges, 0 routes, 0 objects, 0 clouds")
    topics = {topic for topic, _, _ in read_mcap(tmp_path / "r.mcap")}
    assert "/datagraph/clouds" not in topics and "/datagraph/nodes" in topics


def _unwritable(tmp_path: Path) -> Path:
    if os.geteuid() == 0:  # root writes through a folder's mode bits; sysfs takes no new files
        return Path("/sys/datagraph-review.mcap")
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    return folder / "review.mcap"


def test_bad_input_is_one_line_exit_2_and_no_file(sample_answers, tmp_path):
    store, files = sample_answers
    not_answers = tmp_path / "notes.jsonl"
    not_answers.write_text('{"note": "not an answer"}\n')
    other = tmp_path / "other.jsonl"  # answers about another store
    rows = [json.loads(line) for line in files["all"].read_text().splitlines()]
    other.write_text("".join(json.dumps({**r, "store_id": "0" * 32}) + "\n" for r in rows))
    cases = [
        ((tmp_path / "none.datagraph", "-o", tmp_path / "a.mcap"), "no store at"),
        ((store, "-o", tmp_path / "missing" / "a.mcap"), "the folder"),
        ((store, "-o", _unwritable(tmp_path)), "cannot write"),
        ((store, "-o", tmp_path / "a.png"), "name it something.mcap"),
        ((store, "-o", tmp_path / "a.mcap", "--answers", not_answers), "is not a query answer"),
        ((store, "-o", tmp_path / "a.mcap", "--answers", store / "graph.json"), "is not JSON"),
        ((store, "-o", tmp_path / "a.mcap", "--answers", files["all"], "--answers", other), "not this store"),
    ]
    for args, said in cases:
        r = run("export", *args)
        assert (r.returncode, r.stdout) == (2, ""), r.stderr
        assert r.stderr.startswith("error: ") and said in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not (tmp_path / "a.mcap").exists() and not (tmp_path / "missing").exists()


def test_a_failure_while_writing_leaves_the_old_file_and_no_partial_one(sample_answers, tmp_path):
    store, _ = sample_answers
    copy = tmp_path / "broken.datagraph"
    shutil.copytree(store, copy, ignore=shutil.ignore_patterns("cache.sqlite*"))
    target = tmp_path / "review.mcap"
    target.write_bytes(b"an earlier review")
    ply = copy / "nodes" / "5.ply"
    ply.write_bytes(ply.read_bytes()[:-100])  # node 5's cloud is cut short: found only while writing
    r = run("export", copy, "-o", target)
    assert r.returncode == 2 and "node 5" in r.stderr and "truncated" in r.stderr, r.stderr
    assert target.read_bytes() == b"an earlier review"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.datagraph", "review.mcap"]
    # Without the clouds the broken cloud is not read: the export is written.
    assert run("export", copy, "-o", target, "--no-clouds").returncode == 0
    assert {t for t, _, _ in read_mcap(target)} >= {"/datagraph/nodes", "/datagraph/edges"}


def test_the_command_is_listed_and_its_help_shows_an_example():
    r = run("--help")
    assert " export " in r.stdout
    h = run("export", "--help")
    assert h.returncode == 0 and "datagraph export building.datagraph -o review.mcap" in " ".join(h.stdout.split())


# -- memory ------------------------------------------------------------------------------------------
MEMORY_PROBE = textwrap.dedent(
    """
    import resource, sys
    import datagraph_cli.review.foxglove as fx
    from datagraph_cli.graph.store import load_store
    store = load_store(sys.argv[1])
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    res = fx.export_mcap(store, sys.argv[2], clouds=sys.argv[3] == "clouds")
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(before, after, res.clouds)
    """
)


def write_synthetic_store(root: Path, n_nodes: int, points_per_node: int) -> int:
    """A store of ``n_nodes`` nodes in a row (graph.json, trajectories, PLYs by the package's writer);
    returns the bytes of point data it holds."""
    rng = np.random.default_rng(3)
    (root / "nodes").mkdir(parents=True)
    t0 = 1_700_000_000.0
    nodes, edges, stamps = [], [], []
    for i in range(n_nodes):
        x = 3.0 * i
        pts = rng.normal([x, 0.0, 0.5], [2.0, 2.0, 0.5], size=(points_per_node, 3))
        write_ply(root / "nodes" / f"{i}.ply", pts)
        t = t0 + 2.0 * i
        nodes.append(
            {
                "id": i,
                "position": [x, 0.0, 0.0],
                "orientation": [0.0, 0.0, 0.0, 1.0],
                "time_range": [t, t + 1.9],
                "visits": [[t, t + 1.9]],
                "scans": 10,
                "points": points_per_node,
                "ply": f"nodes/{i}.ply",
            }
        )
        if i:
            edges.append({"source": i - 1, "target": i, "distance_m": 3.0, "kind": "traversed"})
        stamps += [t + 0.2 * k for k in range(10)]
    graph = {"graph": {"format_version": 1, "time_span": [stamps[0], stamps[-1]]}, "nodes": nodes, "edges": edges}
    (root / "graph.json").write_text(json.dumps(graph))
    tum = "".join(f"{s:.9f} {0.3 * k:.3f} 0 0 0 0 0 1\n" for k, s in enumerate(stamps))
    (root / "trajectory.tum").write_text(tum)
    (root / "trajectory_odometry.tum").write_text(tum)
    return n_nodes * points_per_node * 12


@pytest.mark.slow  # two whole export processes of 2,000 clouds
def test_a_store_of_2000_nodes_exports_in_bounded_memory(tmp_path):
    cloud_bytes = write_synthetic_store(tmp_path / "big.datagraph", 2000, 2000)  # 48 MB of points
    grown_mb = {}
    for clouds in ("clouds", "no-clouds"):
        out = tmp_path / f"{clouds}.mcap"
        r = subprocess.run(
            [sys.executable, "-c", MEMORY_PROBE, str(tmp_path / "big.datagraph"), str(out), clouds],
            capture_output=True,
            text=True,
            timeout=900,
            check=True,
        )
        before_kb, after_kb, n = (int(v) for v in r.stdout.split())
        assert n == (2000 if clouds == "clouds" else 0)
        grown_mb[clouds] = (after_kb - before_kb) / 1024
    assert (tmp_path / "clouds.mcap").stat().st_size > cloud_bytes // 2  # the clouds are in it (zstd: random floats)
    # The graph and the 20,000 scans' poses take what they take (generously bounded); the clouds are
    # read, encoded and written one at a time: they add far less to the peak than the 48 MB (96 MB as
    # the float64 a reader returns) they would take if they were held.
    assert grown_mb["no-clouds"] < 200, grown_mb
    assert grown_mb["clouds"] - grown_mb["no-clouds"] < 0.25 * cloud_bytes / 2**20, grown_mb


@pytest.mark.slow  # a whole export process, stopped midway
@pytest.mark.parametrize("flag, name", [("-o", "review.mcap"), ("--rerun", "review.rrd")])
def test_sigterm_midway_leaves_no_file(tmp_path, flag, name):
    write_synthetic_store(tmp_path / "big.datagraph", 600, 2000)
    target = tmp_path / name
    proc = subprocess.Popen(
        [*CLI, "export", str(tmp_path / "big.datagraph"), flag, str(target)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    partial = tmp_path / f".{name}.tmp-{proc.pid}"
    deadline = time.monotonic() + 300
    while not (partial.exists() and partial.stat().st_size > 0) and proc.poll() is None:
        assert time.monotonic() < deadline, "the export never started writing"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 143, err
    assert err == f"interrupted: {target} was not written\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.datagraph"]
