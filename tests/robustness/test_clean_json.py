"""JSON out is JSON: no NaN or Infinity on stdout or in a file datagraph writes, and none read in.

Stores here are written by hand (robust_helpers.star_store: a real graph.json and real PLY files), then
made hostile: coordinates at +-1e308 (extents overflow to infinity), edges of 1e308 m (distances and
route lengths overflow), a NaN in the build's scan counts.
"""

from __future__ import annotations

import json

import pytest
from robust_helpers import assert_error, run_cli, star_store

from datagraph_cli import jsonio
from datagraph_cli.cli.output import emit_json


def _strict(line: str):
    return json.loads(line, parse_constant=lambda c: pytest.fail(f"{c} in the output: not JSON"))


@pytest.fixture
def store(tmp_path):
    return star_store(tmp_path / "s.datagraph", 6)


def _edit(store, fn):
    g = json.loads((store / "graph.json").read_text())
    fn(g)
    (store / "graph.json").write_text(json.dumps(g))  # Python writes NaN / Infinity as it is told


def test_positions_at_the_edge_of_floats_are_refused_at_load(store):
    def far(g):
        g["nodes"][1]["position"] = [1e308, 1e308, 0.0]
        g["nodes"][2]["position"] = [-1e308, -1e308, 0.0]

    _edit(store, far)
    for cmd in (["info", store, "--json"], ["render", store, "-o", store.parent / "m.png"]):
        assert_error(run_cli(*cmd), 2, "nodes.1.position", "rebuild the store")


def test_huge_edges_are_refused_at_load(store):
    def huge(g):
        for e in g["edges"]:
            e["distance_m"] = 1e308

    _edit(store, huge)
    proc = run_cli("query-near", store, "is there a table?", "--node", "1", "--order", "metric", "--json")
    assert_error(proc, 2, "edges.0.distance_m")
    proc = run_cli("query-path", store, "is there a table?", "--from", "1", "--to", "2", "--routes", "2", "--json")
    assert_error(proc, 2, "edges.0.distance_m")


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_a_non_finite_number_anywhere_in_graph_json_is_refused(store, bad):
    text = (
        (store / "graph.json")
        .read_text()
        .replace('"format_version": 1', f'"format_version": 1, "scans": {{"read": {bad}}}')
    )
    (store / "graph.json").write_text(text)
    # A declared field names itself (the schema); anywhere else the JSON is refused as not valid.
    line = assert_error(run_cli("info", store, "--json"), 2, "graph.scans.read", bad)
    assert "rebuild" in line


def test_the_longest_legal_distances_print_as_json(store):
    def far_apart(g):
        for k, n in enumerate(g["nodes"]):
            n["position"] = [(-1) ** k * 9.9e6, 9.9e6 * (k % 2), 0.0]
        for e in g["edges"]:
            e["distance_m"] = 1e7

    _edit(store, far_apart)
    outs = [
        run_cli("info", store, "--json"),
        run_cli("query-near", store, "is there a table?", "--node", "1", "--order", "metric", "--json"),
        run_cli("query-path", store, "is there a table?", "--from", "1", "--to", "2", "--routes", "2", "--json"),
    ]
    for proc in outs:
        assert proc.returncode == 0, proc.stderr
        rows = [_strict(ln) for ln in proc.stdout.splitlines() if ln.strip()]
        assert rows


def test_emit_json_never_writes_nan_or_infinity(capsys):
    import numpy as np

    emit_json({"d": float("inf"), "xs": [1.0, float("nan")], "a": np.array([np.inf, 2.0])})
    assert _strict(capsys.readouterr().out) == {"d": None, "xs": [1.0, None], "a": [None, 2.0]}


def test_jsonio_refuses_what_json_reads_leniently():
    for text in ("NaN", "[Infinity]", '{"x": -Infinity}', "1e999"):
        with pytest.raises(jsonio.NonFiniteNumber):
            jsonio.loads(text)
    assert jsonio.loads('{"x": 1e308}') == {"x": 1e308}


def test_a_non_finite_number_in_a_field_no_schema_declares_is_refused_too(store):
    text = (store / "graph.json").read_text().replace('"format_version": 1', '"format_version": 1, "zz_extra": NaN')
    (store / "graph.json").write_text(text)
    line = assert_error(run_cli("info", store, "--json"), 2, "not valid JSON", "NaN")
    assert "rebuild" in line
