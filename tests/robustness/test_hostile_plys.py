"""Node clouds that parse but are not geometry: a duplicated property, a point at 3e38, NaN.

Each is the node's error (a JSON line with ``found: null`` and ``error``), and the query goes on
over the other nodes and exits 0; ``parse_ply`` refuses them with a one-line StoreError.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from robust_helpers import run_cli

from datagraph_cli.errors import StoreError
from datagraph_cli.io.ply import parse_ply, read_ply, write_ply

Q = "is there a table?"
HEADER = "ply\nformat binary_little_endian 1.0\nelement vertex {n}\n{props}end_header\n"


def _ply_bytes(columns: dict[str, np.ndarray], props: list[tuple[str, str]]) -> bytes:
    """A binary little-endian PLY with the vertex properties ``props`` (name, PLY type), in order,
    each column taken from ``columns`` by name (a repeated name repeats the column)."""
    codes = {"float": "<f4", "double": "<f8"}
    n = len(next(iter(columns.values())))
    body = np.empty((n, 0), dtype=np.uint8)
    for name, kind in props:
        col = np.asarray(columns[name], dtype=codes[kind]).reshape(n, 1).view(np.uint8)
        body = np.hstack([body, col])
    header = HEADER.format(n=n, props="".join(f"property {k} {nm}\n" for nm, k in props))
    return header.encode() + body.tobytes()


def _near(store):
    return run_cli("query-near", store, Q, "--node", "0", "--json", "--concurrency", "1")


def _check_node_error(store, bad: int, error: str) -> None:
    proc = _near(store)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr
    rows = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.strip()]
    n = len(json.loads((store / "graph.json").read_text())["nodes"])
    assert len(rows) == n, "every node is reported, the bad one included"
    bad_rows = [r for r in rows if r["node"] == bad]
    assert len(bad_rows) == 1 and bad_rows[0]["found"] is None
    assert bad_rows[0]["error"] == error
    assert all("error" not in r and r["answer"] for r in rows if r["node"] != bad)
    assert "1 node errors" in proc.stderr


def _node_points(store, node: int) -> np.ndarray:
    return read_ply(store / "nodes" / f"{node}.ply")


@pytest.mark.slow  # the hall store's build, and a whole query process
def test_query_skips_node_whose_ply_repeats_a_property(store_copy):
    pts = _node_points(store_copy, 3)
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    props = [("x", "float"), ("y", "float"), ("z", "float"), ("x", "double")]
    (store_copy / "nodes" / "3.ply").write_bytes(_ply_bytes(cols, props))
    _check_node_error(
        store_copy, 3, "PLY file node 3 (nodes/3.ply) declares vertex property 'x' twice; rebuild the store"
    )


@pytest.mark.slow
@pytest.mark.parametrize("value, shown", [(3e38, "3e+38"), (-2e6, "-2e+06"), (np.nan, "nan"), (np.inf, "inf")])
def test_query_skips_node_with_an_absurd_point(store_copy, value, shown):
    pts = _node_points(store_copy, 2)
    pts[7, 1] = value
    write_ply(store_copy / "nodes" / "2.ply", pts)
    _check_node_error(
        store_copy,
        2,
        f"PLY file node 2 (nodes/2.ply): vertex 7 has coordinate {shown}, not a finite position within "
        "1e+06 m of the origin; rebuild the store",
    )


def test_parse_ply_refuses_repeated_and_absurd_vertices_in_one_line():
    cols = {"x": np.zeros(4), "y": np.ones(4), "z": np.arange(4.0)}
    ok = _ply_bytes(cols, [("x", "float"), ("y", "float"), ("z", "double")])
    assert parse_ply(ok).tolist() == np.column_stack([cols["x"], cols["y"], cols["z"]]).tolist()
    with pytest.raises(StoreError) as err:
        parse_ply(_ply_bytes(cols, [("x", "float"), ("y", "float"), ("z", "float"), ("y", "float")]), "a.ply")
    assert str(err.value) == "PLY file a.ply declares vertex property 'y' twice; rebuild the store"
    cols["z"][3] = -1e300  # a float64 coordinate far beyond float32's range
    with pytest.raises(StoreError) as err:
        parse_ply(_ply_bytes(cols, [("x", "float"), ("y", "float"), ("z", "double")]), "b.ply")
    assert str(err.value) == (
        "PLY file b.ply: vertex 3 has coordinate -1e+300, not a finite position within 1e+06 m of the origin; "
        "rebuild the store"
    )
    assert "\n" not in str(err.value)


def test_a_negative_vertex_count_is_a_malformed_header_not_an_unsupported_format(tmp_path):
    path = tmp_path / "neg.ply"
    write_ply(path, np.zeros((3, 3)))
    path.write_bytes(path.read_bytes().replace(b"element vertex 3", b"element vertex -5"))
    with pytest.raises(StoreError) as err:  # was: "unsupported PLY format in ...: binary_little_endian"
        read_ply(path)
    assert str(err.value) == f"malformed PLY header in {path}: a vertex count of -5; rebuild the store"
