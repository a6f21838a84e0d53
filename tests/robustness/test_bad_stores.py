"""Stores that are not stores, broken stores, hostile stores, and bad node ids: clear errors, no escape.

A query skips a node it cannot read (a JSON line with ``found: null`` and ``error``) and goes on.
"""

from __future__ import annotations

import json
import os
import re

from robust_helpers import assert_error, run_cli

from datagraph_cli.graph.store import MAX_GRAPH_BYTES
from datagraph_cli.io.ply import write_ply

Q = "is there a table?"
MISSING_2 = "node 2: its cloud nodes/2.ply is missing; rebuild the store"


def _graph(store):
    return json.loads((store / "graph.json").read_text())


def _put_graph(store, g):
    (store / "graph.json").write_text(json.dumps(g))


def _near(store, *extra):
    return run_cli("query-near", store, Q, "--node", "0", "--json", "--concurrency", "1", *extra)


def _lines(proc):
    return [json.loads(ln) for ln in proc.stdout.splitlines() if ln.strip()]


# ------------------------------------------------------------------------------ not a store


def test_info_on_missing_folder(tmp_path):
    assert_error(run_cli("info", tmp_path / "nope.datagraph"), 2, "no store at", "nope.datagraph", "datagraph build")


def test_info_on_a_file(tmp_path):
    f = tmp_path / "file.datagraph"
    f.write_text("x")
    assert_error(run_cli("info", f), 2, "is a file, not a store folder")


def test_query_on_folder_without_graph_json(tmp_path):
    d = tmp_path / "empty.datagraph"
    d.mkdir()
    proc = _near(d)
    assert_error(proc, 2, "not a datagraph store", "graph.json is missing")
    assert proc.stdout == "" and sorted(os.listdir(d)) == []  # no cache file created either


def test_corrupt_graph_json(store_copy):
    (store_copy / "graph.json").write_bytes(b'{"directed": false, "nodes": [')
    assert_error(run_cli("info", store_copy), 2, "not valid JSON", "rebuild")


def test_graph_json_failing_the_schema(store_copy):
    g = _graph(store_copy)
    g["nodes"][1]["position"] = "north"
    _put_graph(store_copy, g)
    assert_error(run_cli("info", store_copy), 2, "fails the store schema", "nodes.1.position")


def test_graph_json_top_level_not_an_object(store_copy):
    (store_copy / "graph.json").write_text("[1, 2, 3]")
    assert_error(run_cli("info", store_copy), 2, "top level is not an object")


def test_store_from_a_newer_format_version(store_copy):
    g = _graph(store_copy)
    g["graph"]["format_version"] = 99
    _put_graph(store_copy, g)
    assert_error(run_cli("info", store_copy), 2, "store format 99", "upgrade datagraph")


def test_edge_to_a_node_that_does_not_exist(store_copy):
    g = _graph(store_copy)
    g["edges"].append({"source": 0, "target": 777, "distance_m": 1.0, "kind": "proximity"})
    _put_graph(store_copy, g)
    assert_error(run_cli("info", store_copy), 2, "edge 0-777")


def test_duplicate_node_id(store_copy):
    g = _graph(store_copy)
    g["nodes"].append(dict(g["nodes"][0]))
    _put_graph(store_copy, g)
    assert_error(run_cli("info", store_copy), 2, "node id twice")


# -------------------------------------------------------------------- unreadable node clouds


def _check_skipped(proc, store, bad, error: str | re.Pattern):
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    rows = _lines(proc)
    n = len(_graph(store)["nodes"])
    assert len(rows) == n, "every node is reported, the bad one included"
    bad_rows = [r for r in rows if r["node"] == bad]
    assert len(bad_rows) == 1 and bad_rows[0]["found"] is None and bad_rows[0]["error"]
    if isinstance(error, re.Pattern):
        assert error.fullmatch(bad_rows[0]["error"]), bad_rows[0]["error"]
    else:
        assert bad_rows[0]["error"] == error
    good = [r for r in rows if r["node"] != bad]
    assert all("error" not in r and r["answer"] for r in good)
    assert "1 node errors" in proc.stderr


def test_query_skips_node_whose_ply_is_missing(store_copy):
    (store_copy / "nodes" / "2.ply").unlink()
    _check_skipped(_near(store_copy), store_copy, 2, MISSING_2)


def test_query_skips_node_whose_ply_is_garbage(store_copy):
    (store_copy / "nodes" / "3.ply").write_bytes(b"\x00garbage" * 100)
    _check_skipped(
        _near(store_copy),
        store_copy,
        3,
        "not a PLY file: node 3 (nodes/3.ply) (no 'ply' magic or end_header); rebuild the store",
    )


def test_query_skips_node_whose_ply_is_truncated(store_copy):
    p = store_copy / "nodes" / "1.ply"
    p.write_bytes(p.read_bytes()[:500])
    _check_skipped(
        _near(store_copy),
        store_copy,
        1,
        re.compile(r"PLY file node 1 \(nodes/1\.ply\) is truncated \(\d+ of \d+ bytes\); rebuild the store"),
    )


def test_query_skips_node_whose_ply_cannot_be_read(store_copy):
    p = store_copy / "nodes" / "4.ply"
    p.unlink()
    p.mkdir()  # a folder where the file should be: refused, not read
    _check_skipped(_near(store_copy), store_copy, 4, "node 4: nodes/4.ply is not a regular file; refused")


def test_query_path_skips_unreadable_node_and_keeps_going(store_copy):
    (store_copy / "nodes" / "2.ply").unlink()
    proc = run_cli("query-path", store_copy, Q, "--path", "0,1,2,3", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = [r for r in _lines(proc) if "node" in r]
    assert [r["node"] for r in rows] == [0, 1, 2, 3]
    assert rows[2]["found"] is None and rows[2]["error"] == MISSING_2
    assert all("error" not in r for r in rows if r["node"] != 2)


# ------------------------------------------------------------------------------ hostile


def test_absolute_ply_path_is_refused(store_copy, tmp_path):
    g = _graph(store_copy)
    g["nodes"][1]["ply"] = "/etc/passwd"
    _put_graph(store_copy, g)
    assert_error(run_cli("info", store_copy), 2, "nodes.1.ply", "stay inside")
    assert_error(_near(store_copy), 2, "nodes.1.ply", "stay inside")


def test_dotdot_ply_path_is_refused(store_copy, tmp_path):
    outside = tmp_path / "outside.ply"
    write_ply(outside, [[1.0, 2.0, 3.0]] * 200)
    g = _graph(store_copy)
    g["nodes"][1]["ply"] = "nodes/../../outside.ply"
    _put_graph(store_copy, g)
    assert_error(_near(store_copy), 2, "nodes.1.ply", "stay inside")


def test_ply_symlink_outside_the_store_is_refused(store_copy, tmp_path):
    secret = tmp_path / "secret.ply"
    write_ply(secret, [[9.0, 9.0, 9.0]] * 500)
    link = store_copy / "nodes" / "2.ply"
    link.unlink()
    link.symlink_to(secret)
    proc = _near(store_copy)
    _check_skipped(
        proc, store_copy, 2, f"node 2: ply path 'nodes/2.ply' resolves outside the store ({secret}); refused"
    )


def test_nodes_folder_symlinked_outside_is_refused(store_copy, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    (store_copy / "nodes").rename(elsewhere)
    (store_copy / "nodes").symlink_to(elsewhere, target_is_directory=True)
    proc = _near(store_copy)
    assert proc.returncode == 0, proc.stderr
    rows = _lines(proc)
    assert rows and all(r["found"] is None for r in rows)
    ids = [r["node"] for r in rows]
    assert [r["error"] for r in rows] == [
        f"node {i}: ply path 'nodes/{i}.ply' resolves outside the store ({elsewhere}/{i}.ply); refused" for i in ids
    ]


def test_huge_graph_json_is_refused_unread(store_copy):
    with open(store_copy / "graph.json", "r+b") as f:
        f.truncate(MAX_GRAPH_BYTES + 1)  # sparse: large on paper, instant to make
    line = assert_error(run_cli("info", store_copy), 2)
    size = f"{MAX_GRAPH_BYTES + 1} bytes, over the {MAX_GRAPH_BYTES} byte limit"
    assert line == f"error: {store_copy / 'graph.json'} is {size}; refused"


def test_deeply_nested_graph_json_is_refused(store_copy):
    depth = 200_000
    (store_copy / "graph.json").write_text("[" * depth + "]" * depth)
    line = assert_error(run_cli("info", store_copy), 2)
    assert line == f"error: {store_copy / 'graph.json'} is nested too deeply to be a datagraph; refused"


def test_deeply_nested_attribute_inside_a_valid_graph_is_refused(store_copy):
    text = (store_copy / "graph.json").read_text()
    depth = 100_000
    text = text.replace('"directed": false', '"directed": false, "junk": ' + "[" * depth + "]" * depth, 1)
    (store_copy / "graph.json").write_text(text)
    assert_error(run_cli("info", store_copy), 2, "nested too deeply")


def test_ply_path_with_nul_byte_is_refused(store_copy):
    g = _graph(store_copy)
    g["nodes"][0]["ply"] = "nodes/0.ply\u0000.txt"
    _put_graph(store_copy, g)
    assert_error(_near(store_copy), 2, "nodes.0.ply", "control character")


# ------------------------------------------------------------------------------ bad ids


def _ids_that_exist(store) -> str:
    """What an unknown-id error says of the store's ids (the hall drive's odometry sets how many)."""
    n = len(_graph(store)["nodes"])
    assert n >= 4
    return f"the graph has {n} nodes with ids 0-{n - 1} (nearest ids: {n - 1}, {n - 2}, {n - 3})"


def test_unknown_node_id_names_the_ids_that_exist(hall_store):
    proc = run_cli("query-near", hall_store, Q, "--node", "99", "--json")
    line = assert_error(proc, 2)
    assert line == f"error: --node: node 99 does not exist; {_ids_that_exist(hall_store)}"
    assert proc.stdout == ""


def test_path_with_a_non_edge_names_the_pair(hall_store):
    proc = run_cli("query-path", hall_store, Q, "--path", "0,1,3", "--json")
    line = assert_error(proc, 2)
    assert line == (
        "error: --path: nodes 1 and 3 (steps 1-2) are not neighbours; neighbours of 1: 0, 2; "
        "fix the path or give only its ends to route between them"
    )
    assert proc.stdout == ""


def test_path_with_unknown_node_names_the_ids(hall_store):
    proc = run_cli("query-path", hall_store, Q, "--path", "0,1,42", "--json")
    line = assert_error(proc, 2)
    assert line == f"error: --path: node 42 does not exist; {_ids_that_exist(hall_store)}"


def test_from_to_in_different_components(store_copy):
    g = _graph(store_copy)
    g["edges"] = [e for e in g["edges"] if {e["source"], e["target"]} != {2, 3}]
    _put_graph(store_copy, g)
    last = len(g["nodes"]) - 1
    assert last >= 4
    proc = run_cli("query-path", store_copy, Q, "--from", "0", "--to", str(last), "--json")
    line = assert_error(proc, 2)
    assert line == (
        f"error: no route joins nodes 0 and {last}: they are in different parts of the graph "
        f"(0 is in a part of 3 nodes (0-2); {last} is in a part of {last - 2} nodes (3-{last})); "
        "pick ends in the same part"
    )
    assert proc.stdout == ""


def test_corrupt_answer_cache_is_set_aside_not_lost(store_copy):
    (store_copy / "cache.sqlite").write_bytes(b"this is not sqlite" * 100)
    proc = _near(store_copy)
    assert proc.returncode == 0, proc.stderr
    aside = list(store_copy.glob("cache.sqlite.corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == b"this is not sqlite" * 100
    assert len(_lines(proc)) == len(_graph(store_copy)["nodes"])
