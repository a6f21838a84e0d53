"""datagraph export --rerun: the store and its answers as a Rerun recording, read back with the Rerun
SDK's own reader (rerun.chunk.RrdReader), entity by entity.

The answers are real: the builtin analyst's query-all and query-path on the sample store.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from datagraph_cli import load_store
from datagraph_cli.io.trajectory import read_tum
from datagraph_cli.render.style import ANSWER_COLOURS, EDGE_COLOUR

CLI = [sys.executable, "-m", "datagraph_cli"]


def run(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=600)


def read_rrd(path: Path) -> dict[str, list[dict]]:
    """entity path -> its rows (component name -> value, ``log_time`` in ns; none on a static row)."""
    from rerun.chunk import RrdReader

    out: dict[str, list[dict]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        columns = {}
        for name in batch.schema.names:
            col = batch.column(name)
            if pa.types.is_timestamp(col.type):
                col = col.cast(pa.int64())
            columns[name] = col.to_pylist()
        for i in range(batch.num_rows):
            row = {k: v[i] for k, v in columns.items() if k != "rerun.controls.RowId"}
            out.setdefault(chunk.entity_path, []).append(row)
    return out


def rgb(packed: int) -> tuple[int, int, int]:
    """A Rerun colour (0xRRGGBBAA) as RGB."""
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


@pytest.fixture(scope="module")
def exported(sample_answers, tmp_path_factory):
    """The Rerun export of the sample store with its query-all and query-path answers, read back."""
    store, files = sample_answers
    target = tmp_path_factory.mktemp("review") / "review.rrd"
    r = run("export", store, "--rerun", target, "--answers", files["all"], "--answers", files["path"], "--json")
    assert r.returncode == 0, r.stderr
    return store, json.loads(r.stdout), read_rrd(target), target


def test_one_entity_per_node_at_its_place_coloured_by_answer(sample_answers, exported):
    store_path, summary, entities, target = exported
    _, files = sample_answers
    store = load_store(store_path)
    nodes = {p: rows for p, rows in entities.items() if p.startswith("/world/nodes/") and p.count("/") == 3}
    assert sorted(nodes) == sorted(f"/world/nodes/{n}" for n in store.nodes) and summary["nodes"] == len(store.nodes)
    rows = [json.loads(line) for line in files["all"].read_text().splitlines()]
    found = {r["node"]: r["found"] for r in rows if "node" in r}
    assert {True, False} <= set(found.values())  # both colours are tested
    for n, rec in store.nodes.items():
        (row,) = nodes[f"/world/nodes/{n}"]
        assert row["Points3D:positions"] == [pytest.approx(rec.position)]
        (label,) = row["Points3D:labels"]
        assert label.startswith(f"node {n} · 1: ")
        assert abs(row["log_time"] - rec.visits[0][0] * 1e9) < 1e3  # ns: graph.json keeps visits as float seconds
        (colour,) = row["Points3D:colors"]
        assert rgb(colour) == ANSWER_COLOURS["found" if found[n] else "not_found"]
    # The summary names the file it wrote; no MCAP was asked for.
    assert summary["rerun"] == {"output": str(target), "bytes": target.stat().st_size, "entities": len(entities) - 1}
    assert summary["output"] is None and summary["bytes"] is None


def test_edges_and_routes_are_line_strips(sample_answers, exported):
    store_path, summary, entities, _ = exported
    _, files = sample_answers
    store = load_store(store_path)
    edges = {p for p in entities if p.startswith("/world/edges/")}
    assert len(edges) == len(store.data.edges) == summary["edges"]
    colours: dict[str, set] = {}
    for e in store.data.edges:
        (row,) = entities[f"/world/edges/{e.kind}/{e.source}-{e.target}"]
        (strip,) = row["LineStrips3D:strips"]
        assert strip == [pytest.approx(store.nodes[e.source].position), pytest.approx(store.nodes[e.target].position)]
        first = max(store.nodes[e.source].visits[0][0], store.nodes[e.target].visits[0][0])
        assert abs(row["log_time"] - first * 1e9) < 1e3  # when the later of its nodes appears
        colours.setdefault(e.kind, set()).add(rgb(row["LineStrips3D:colors"][0]))
    assert colours["traversed"] == {EDGE_COLOUR} and all(len(c) == 1 for c in colours.values())
    rows = [json.loads(line) for line in files["path"].read_text().splitlines()]
    summaries = [r["route_summary"] for r in rows if "route_summary" in r]
    routes = sorted(p for p in entities if p.startswith("/world/routes/"))
    assert routes == [f"/world/routes/answers1/route{s['route']}" for s in summaries] and summary["routes"] == 2
    for s in summaries:
        (row,) = entities[f"/world/routes/answers1/route{s['route']}"]
        (strip,) = row["LineStrips3D:strips"]
        assert [p[:2] for p in strip] == [pytest.approx(store.nodes[n].position[:2]) for n in s["nodes"]]
        assert row["LineStrips3D:labels"][0].startswith(f"route {s['route']}: ")


def test_each_merged_detection_is_a_box_with_its_label_and_count(sample_answers, exported):
    _, files = sample_answers
    _, summary, entities, _ = exported
    *_, last = [json.loads(line) for line in files["all"].read_text().splitlines()]
    objects = last["aggregate"]["objects"]
    assert len(objects) == 3  # the sample's three gas cylinders
    boxes = sorted(p for p in entities if p.startswith("/world/detections/answers0/"))
    assert boxes == [f"/world/detections/answers0/object{i}" for i in (1, 2, 3)]
    assert summary["objects"] == sum(p.startswith("/world/detections/") for p in entities)
    for i, o in enumerate(objects, 1):
        (row,) = entities[f"/world/detections/answers0/object{i}"]
        assert row["Boxes3D:centers"] == [pytest.approx(o["position"])]
        assert [2 * h for h in row["Boxes3D:half_sizes"][0]] == pytest.approx(o["size"])
        (label,) = row["Boxes3D:labels"]
        assert label.startswith(f"{o['label']} ({i}/3)") and f"node {o['nodes'][0]}" in label


def test_everything_is_stamped_inside_the_log_span_in_the_odometry_frame(exported):
    store_path, summary, entities, _ = exported
    stamps, poses = read_tum(store_path / "trajectory.tum")
    odo_stamps, odo_poses = read_tum(store_path / "trajectory_odometry.tum")
    times = [row["log_time"] for rows in entities.values() for row in rows if "log_time" in row]
    assert min(times) == stamps[0] and max(times) <= stamps[-1]
    (frame,) = entities["/world"]
    assert "log_time" not in frame and frame["ViewCoordinates:xyz"]  # static: the odometry frame, Z up
    # Both trajectories whole at the first scan; the sensor's pose at every scan.
    for name, at, of in (("trajectory", stamps, poses), ("trajectory_odometry", odo_stamps, odo_poses)):
        (row,) = entities[f"/world/{name}"]
        assert row["log_time"] == at[0]
        np.testing.assert_allclose(row["LineStrips3D:strips"][0], of[:, :3, 3], atol=1e-5)
    sensor = [r for r in entities["/world/sensor"] if "log_time" in r]
    assert [r["log_time"] for r in sensor] == stamps.tolist()
    np.testing.assert_allclose([r["Transform3D:translation"][0] for r in sensor], poses[:, :3, 3], atol=1e-5)
    odometry = [r for r in entities["/world/sensor_odometry"] if "log_time" in r]
    assert [r["log_time"] for r in odometry] == odo_stamps.tolist()
    # A cloud per node at its first visit, its points the node's PLY.
    store = load_store(store_path)
    assert sum(p.startswith("/world/clouds/") for p in entities) == len(store.nodes) == summary["clouds"]
    for n, rec in store.nodes.items():
        (row,) = entities[f"/world/clouds/{n}"]
        assert abs(row["log_time"] - rec.visits[0][0] * 1e9) < 1e3
        points = np.array(row["Points3D:positions"], dtype="<f4")
        np.testing.assert_array_equal(points, store.load_points(n)[0].astype("<f4"))


def test_both_files_at_once_and_no_clouds(sample_answers, tmp_path):
    store, files = sample_answers
    r = run("export", store, "-o", tmp_path / "r.mcap", "--rerun", tmp_path / "r.rrd", "--no-clouds")
    assert r.returncode == 0, r.stderr
    mcap_line, rrd_line = r.stdout.splitlines()
    assert mcap_line.startswith(f"wrote {tmp_path / 'r.mcap'}: 8 nodes, 8 edges, 0 routes, 0 objects, 0 clouds")
    assert rrd_line.startswith(f"wrote {tmp_path / 'r.rrd'}: 8 nodes, 8 edges, 0 routes, 0 objects, 0 clouds")
    entities = read_rrd(tmp_path / "r.rrd")
    assert not any(p.startswith("/world/clouds") for p in entities) and "/world/nodes/0" in entities


def test_bad_input_is_one_line_exit_2_and_no_file(sample_answers, tmp_path):
    store, files = sample_answers
    not_answers = tmp_path / "notes.jsonl"
    not_answers.write_text('{"note": "not an answer"}\n')
    read_only = tmp_path / "read-only"
    read_only.mkdir()
    read_only.chmod(0o555)
    unwritable = Path("/sys/datagraph-review.rrd") if os.geteuid() == 0 else read_only / "a.rrd"
    cases = [
        ((store,), "nothing to write: give -o"),
        ((tmp_path / "none.datagraph", "--rerun", tmp_path / "a.rrd"), "no store at"),
        ((store, "--rerun", tmp_path / "missing" / "a.rrd"), "the folder"),
        ((store, "--rerun", tmp_path / "a.mcap"), "--rerun"),
        ((store, "--rerun", unwritable), "cannot write"),
        ((store, "--rerun", tmp_path / "a.rrd", "-o", tmp_path / "a.png"), "name it something.mcap"),
        ((store, "--rerun", tmp_path / "a.rrd", "--answers", not_answers), "is not a query answer"),
    ]
    for args, said in cases:
        r = run("export", *args)
        assert (r.returncode, r.stdout) == (2, ""), r.stderr
        assert r.stderr.startswith("error: ") and said in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.jsonl", "read-only"]


def test_a_failure_while_writing_leaves_the_old_file_and_no_partial_one(sample_answers, tmp_path):
    store, _ = sample_answers
    copy = tmp_path / "broken.datagraph"
    shutil.copytree(store, copy, ignore=shutil.ignore_patterns("cache.sqlite*"))
    target = tmp_path / "review.rrd"
    target.write_bytes(b"an earlier review")
    ply = copy / "nodes" / "5.ply"
    ply.write_bytes(ply.read_bytes()[:-100])  # node 5's cloud is cut short: found only while writing
    r = run("export", copy, "--rerun", target)
    assert r.returncode == 2 and "node 5" in r.stderr and "truncated" in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1, r.stderr
    assert target.read_bytes() == b"an earlier review"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.datagraph", "review.rrd"]


MISSING_SDK = """
import importlib.abc, sys

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "rerun":
            raise ModuleNotFoundError("No module named 'rerun'")
        return None

sys.meta_path.insert(0, Block())
sys.argv = ["datagraph", *sys.argv[1:]]
from datagraph_cli.cli import main
main()
"""


def test_without_the_rerun_sdk_the_fix_is_named_and_nothing_is_written(tmp_path):
    """The extra is optional: without it --rerun is one line naming the install, exit 2, and no MCAP
    is written either; the MCAP export alone does not need it."""
    store = tmp_path / "none.datagraph"  # the SDK is looked for first: the store is not read
    args = [sys.executable, "-c", MISSING_SDK, "export", str(store), "-o", str(tmp_path / "r.mcap")]
    r = subprocess.run([*args, "--rerun", str(tmp_path / "r.rrd")], capture_output=True, text=True, timeout=300)
    assert (r.returncode, r.stdout) == (2, ""), r.stderr
    assert r.stderr == "error: --rerun needs the Rerun SDK, which is not installed: pip install 'datagraph[rerun]'\n"
    assert list(tmp_path.iterdir()) == []
    r = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stderr.startswith(f"error: no store at {store}"), r.stderr


PLAIN_SDK = """
import sys
import rerun
rec = rerun.RecordingStream("plain")
rec.save(sys.argv[1])
rec.log("a", rerun.Points3D([[0.0, 0.0, 0.0]]))
rec.flush(timeout_sec=30)
"""


@pytest.mark.slow  # three whole processes; the control's OTLP exporter waits on a listener that never answers
def test_nothing_leaves_the_machine_where_the_environment_names_a_telemetry_endpoint(tmp_path):
    """The SDK exports OpenTelemetry traces where TELEMETRY_ENABLED=true and an OTLP endpoint are set
    (for other tools, say): the export switches that off. A listener on 127.0.0.1 stands for the
    endpoint; the SDK used plainly in the same environment does connect to it (the control)."""
    from test_export import write_synthetic_store

    store = tmp_path / "small.datagraph"
    write_synthetic_store(store, 5, 200)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(16)
        url = f"http://127.0.0.1:{server.getsockname()[1]}"
        env = {**os.environ, "TELEMETRY_ENABLED": "true", "OTEL_EXPORTER_OTLP_ENDPOINT": url}
        env["RERUN_TELEMETRY_ENDPOINT"] = url
        r = subprocess.run(
            [*CLI, "export", str(store), "--rerun", str(tmp_path / "r.rrd")],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
        assert r.returncode == 0 and r.stderr == "", r.stderr
        server.setblocking(False)
        with pytest.raises(BlockingIOError):  # no connection waits in the backlog
            server.accept()
        subprocess.run(
            [sys.executable, "-c", PLAIN_SDK, str(tmp_path / "plain.rrd")], capture_output=True, timeout=300, env=env
        )
        server.settimeout(30)
        conn, _ = server.accept()  # the control: the plain SDK did send
        conn.close()
