"""Hostile and unlucky stores: nothing outside a store is ever replaced, followed or read.

Each case failed on the flat-package main: ``--force`` deleted any folder holding a file named
graph.json, a FIFO node cloud hung the query, NaN positions and wrong-typed provenance ended in a
traceback, a rebuilt store was mixed with the graph loaded before it.
"""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest
from robust_helpers import BUILD_OPTS, assert_error, run_cli

from datagraph_cli.graph.store import StoreChangedError, load_store
from datagraph_cli.graph.writer import StoreWriter
from datagraph_cli.io.ply import write_ply


def _graph(store):
    return json.loads((store / "graph.json").read_text())


def _put_graph(store, g):
    (store / "graph.json").write_text(json.dumps(g))


# ------------------------------------------------------------------ what --force may replace


def test_force_refuses_a_folder_that_only_has_a_file_named_graph_json(tmp_path, hall_log):
    p = tmp_path / "p"
    (p / "src").mkdir(parents=True)
    (p / "src" / "a.py").write_text("x")
    (p / "graph.json").write_text("{}")
    proc = run_cli("build", hall_log, "-o", p, "--force", *BUILD_OPTS)
    assert_error(proc, 2, "does not load as a datagraph store", "refusing to replace it")
    assert (p / "src" / "a.py").read_text() == "x" and (p / "graph.json").read_text() == "{}"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["p"]  # no temporary folder left


def test_force_refuses_a_folder_of_other_files(tmp_path, hall_log):
    p = tmp_path / "work"
    p.mkdir()
    (p / "notes.txt").write_text("mine")
    assert_error(
        run_cli("build", hall_log, "-o", p, "--force", *BUILD_OPTS), 2, "is not a datagraph store", "notes.txt"
    )
    assert (p / "notes.txt").read_text() == "mine"


def test_an_empty_folder_is_built_into_without_force(tmp_path, hall_log):
    p = tmp_path / "empty.datagraph"
    p.mkdir()
    proc = run_cli("build", hall_log, "-o", p, *BUILD_OPTS)
    assert proc.returncode == 0, proc.stderr
    assert load_store(p).nodes


def test_force_onto_a_symlinked_store_keeps_the_link_and_leaves_nothing_beside(tmp_path, hall_store):
    real = tmp_path / "real.datagraph"
    subprocess.run(["cp", "-r", str(hall_store), str(real)], check=True)
    link = tmp_path / "link.datagraph"
    link.symlink_to(real)
    old_id = load_store(real).meta.get("store_id")
    with StoreWriter(link, force=True) as w:
        write_ply(w.nodes_dir / "0.ply", np.eye(3))
        w.commit(_tiny_graph())
    assert link.is_symlink() and load_store(link).nodes[0].points == 3
    assert load_store(link).meta["store_id"] != old_id
    assert sorted(x.name for x in tmp_path.iterdir()) == ["link.datagraph", "real.datagraph"]


def test_leftovers_of_dead_builds_are_swept(tmp_path, hall_log):
    out = tmp_path / "m.datagraph"
    dead = 2**22 + 12345  # above the default pid_max of 2**22: no such process
    tmp_left = tmp_path / f".m.datagraph.tmp-{dead}"
    (tmp_left / "nodes").mkdir(parents=True)
    old_left = tmp_path / f".m.datagraph.old-{dead}"
    old_left.symlink_to(tmp_path / "gone")
    other = tmp_path / f".other.datagraph.tmp-{dead}"  # another target's: not ours to sweep
    other.mkdir()
    proc = run_cli("build", hall_log, "-o", out, *BUILD_OPTS)
    assert proc.returncode == 0, proc.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == [other.name, "m.datagraph"]


def _tiny_graph(points: int = 3) -> dict:
    return {
        "directed": False,
        "multigraph": False,
        "graph": {"format_version": 1},
        "nodes": [
            {
                "id": 0,
                "position": [0, 0, 0],
                "orientation": [0, 0, 0, 1],
                "time_range": [0, 1],
                "scans": 1,
                "points": points,
                "ply": "nodes/0.ply",
            }
        ],
        "edges": [],
    }


# ------------------------------------------------------------------ files that are not files


def test_a_fifo_node_cloud_is_refused_not_read(store_copy):
    p = store_copy / "nodes" / "1.ply"
    p.unlink()
    os.mkfifo(p)
    proc = run_cli("query-near", store_copy, "is there a table?", "--node", "0", "--json", timeout=60)
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(ln) for ln in proc.stdout.splitlines()]
    bad = [r for r in rows if r.get("node") == 1]
    assert bad and bad[0]["found"] is None
    assert bad[0]["error"] == "node 1: nodes/1.ply is not a regular file; refused"


def test_graph_json_linked_out_of_the_store_is_refused(store_copy, tmp_path):
    outside = tmp_path / "elsewhere.json"
    outside.write_text((store_copy / "graph.json").read_text())
    (store_copy / "graph.json").unlink()
    (store_copy / "graph.json").symlink_to(outside)
    assert_error(run_cli("info", store_copy), 2, "graph.json resolves outside the store", "refused")


# ------------------------------------------------------------------ values that are not numbers


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_node_position_is_refused_at_load(store_copy, bad):
    text = (store_copy / "graph.json").read_text()
    g = json.loads(text)
    g["nodes"][0]["position"][1] = 0.123456789
    raw = json.dumps(g).replace("0.123456789", bad)
    (store_copy / "graph.json").write_text(raw)
    for cmd in (["info", store_copy, "--json"], ["render", store_copy, "-o", store_copy.parent / "m.png"]):
        assert_error(run_cli(*cmd), 2, "fails the store schema at nodes.0.position.1", "finite number")


def test_string_format_version_is_refused(store_copy):
    g = _graph(store_copy)
    g["graph"]["format_version"] = "99"
    _put_graph(store_copy, g)
    assert_error(run_cli("info", store_copy), 2, "format_version is '99', not an integer")


@pytest.mark.parametrize(
    ("field", "value", "where"),
    [
        ("path_length_m", "far", "graph.path_length_m"),
        ("time_span", "yesterday", "graph.time_span"),
        ("log", ["not", "an", "object"], "graph.log"),
        ("truncated", {"x": 1}, "graph.truncated"),
        ("topic", 5, "graph.topic"),
    ],
)
def test_wrong_typed_provenance_is_one_line_not_a_traceback(store_copy, field, value, where):
    g = _graph(store_copy)
    g["graph"][field] = value
    _put_graph(store_copy, g)
    assert_error(run_cli("info", store_copy), 2, f"fails the store schema at {where}")


# ------------------------------------------------------------------ a store replaced under a reader


def test_a_store_rebuilt_after_loading_is_noticed(tmp_path):
    target = tmp_path / "s.datagraph"
    with StoreWriter(target) as w:
        write_ply(w.nodes_dir / "0.ply", np.eye(3))
        w.commit(_tiny_graph())
    store = load_store(target)
    assert store.snapshot(0).points.shape == (3, 3)
    with StoreWriter(target, force=True) as w:
        write_ply(w.nodes_dir / "0.ply", np.ones((5, 3)))
        w.commit(_tiny_graph(points=5))
    with pytest.raises(StoreChangedError, match="was replaced while it was being read"):
        store.snapshot(0)
    assert load_store(target).snapshot(0).points.shape == (5, 3)


# ------------------------------------------------------------------ the answer cache stays in the store


@pytest.mark.parametrize("name", ["cache.sqlite", "cache.sqlite-wal", "cache.sqlite.lock"])
def test_a_cache_file_linked_out_of_the_store_is_refused_and_not_touched(store_copy, tmp_path, name):
    import sqlite3

    theirs = tmp_path / "theirs.sqlite"
    con = sqlite3.connect(theirs)
    con.execute("CREATE TABLE notes (x)")
    con.commit()
    con.close()
    before = theirs.read_bytes()
    (store_copy / name).symlink_to(theirs)
    proc = run_cli("query-near", store_copy, "is there a table?", "--node", "0", "--json")
    assert_error(proc, 2, f"{name} is not a regular file of the store", "refused", "--no-cache")
    assert theirs.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.datagraph", "theirs.sqlite"]


def test_a_dangling_cache_link_creates_nothing_anywhere(store_copy, tmp_path):
    target = tmp_path / "elsewhere" / "x.sqlite"
    target.parent.mkdir()
    (store_copy / "cache.sqlite").symlink_to(target)
    proc = run_cli("query-near", store_copy, "is there a table?", "--node", "0", "--json")
    assert_error(proc, 2, "cache.sqlite is not a regular file of the store")
    assert not target.exists() and list(target.parent.iterdir()) == []


def test_no_cache_still_answers_beside_a_hostile_cache_link(store_copy, tmp_path):
    (store_copy / "cache.sqlite").symlink_to(tmp_path / "nowhere.sqlite")
    proc = run_cli("query-near", store_copy, "is there a table?", "--node", "0", "--json", "--no-cache")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip()
