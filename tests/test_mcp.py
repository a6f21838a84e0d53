"""`datagraph mcp`: the datagraph's tools over MCP, driven by the SDK's own client.

The tools are called through an in-process client session over the SDK's memory streams (JSON-RPC
framing, the legacy handshake: what a desktop client speaks), on the sample store; answers are
compared with what `query-near --json` prints for the same question (builtin analyst, and the
openai backend against the fake chat-completions server on 127.0.0.1). The stdio and HTTP
transports are started as the user starts them, as processes.
"""

from __future__ import annotations

import ast
import contextlib
import io
import json
import os
import re
import shutil
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import anyio
from fake_lmm import FakeLMM
from mcp import Client, StdioServerParameters
from PIL import Image

from datagraph_cli.cli.options import AskOptions
from datagraph_cli.graph.store import load_store
from datagraph_cli.serve.mcp import make_server
from datagraph_cli.serve.tools import Served, Tools

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "datagraph_cli"]
SCENE = ROOT / "sample_logs" / "building_scene.json"
QUESTION = "is there a person lying on the floor?"
TOOLS = {
    "stores",
    "info",
    "nodes_near",
    "nodes_in_time",
    "node",
    "node_views",
    "route",
    "ask_near",
    "ask_path",
    "ask_all",
}


@contextlib.contextmanager
def serving(*stores: Path, **options: Any) -> Iterator[Tools]:
    """The tools over ``stores``, each asked as the CLI asks it with these AskOptions."""
    ask = AskOptions(**options)
    with contextlib.ExitStack() as stack:
        served = []
        for i, path in enumerate(stores):
            st = load_store(path)
            name = path.name if i == 0 else f"{path.name}-{i + 1}"
            served.append(Served(name, st, lambda st=st: stack.enter_context(ask.asking(st))))
        yield Tools(served)


def session(tools: Tools, calls: list[tuple[str, dict[str, Any]]]) -> list[Any]:
    """Call the tools in one client session; the results in order."""

    async def go() -> list[Any]:
        async with Client(make_server(tools), mode="legacy") as client:
            return [await client.call_tool(name, args) for name, args in calls]

    return anyio.run(go)


def data(result: Any) -> dict[str, Any]:
    assert not result.is_error, result.content[0].text
    text = json.loads(result.content[0].text)
    assert text == result.structured_content  # the same object, as text and as structured content
    return text


def all_pages(tools: Tools, name: str, args: dict[str, Any], key: str = "results") -> tuple[dict[str, Any], list]:
    """The first page and every item of a paged result, following its cursors."""
    first = data(session(tools, [(name, args)])[0])
    items, page = list(first[key]), first
    while page["truncated"]:
        page = data(session(tools, [(name, {"cursor": page["next_cursor"]})])[0])
        items += page[key]
    return first, items


def cli_json(*args: Any) -> list[dict[str, Any]]:
    proc = subprocess.run([*CLI, *map(str, args), "--json"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return [json.loads(line) for line in proc.stdout.splitlines()]


def same_answers(mcp_results: list[dict[str, Any]], cli_lines: list[dict[str, Any]]) -> None:
    keys = ("node", "hop", "distance_m", "position", "answer", "found", "detections")
    assert [{k: r.get(k) for k in keys} for r in mcp_results] == [{k: r.get(k) for k in keys} for r in cli_lines]


def scene_targets(label: str) -> list[tuple[str, float, float]]:
    objects = json.loads(SCENE.read_text())["objects"]
    return [(label.replace("_", " "), o["center"][0], o["center"][1]) for o in objects if o["label"] == label]


# --------------------------------------------------------------------------------------------------


def test_the_tools_are_listed_with_their_schemas_and_documented(sample_store):
    with serving(sample_store, no_cache=True) as tools:

        async def go() -> Any:
            async with Client(make_server(tools), mode="legacy") as client:
                return await client.list_tools()

        listed = anyio.run(go).tools
    assert {t.name for t in listed} == TOOLS
    doc = (ROOT / "docs" / "mcp.md").read_text()
    for t in listed:
        assert t.input_schema["type"] == "object" and t.description
        assert f"`{t.name}`" in doc, f"docs/mcp.md does not document {t.name}"
        for arg in t.input_schema.get("properties", {}):
            assert f"`{arg}`" in doc, f"docs/mcp.md does not name the argument {arg} of {t.name}"
    ro = {t.name: t.annotations.read_only_hint for t in listed}
    assert ro["node"] and ro["route"] and not ro["ask_near"]  # asking writes the answer cache


def test_every_tool_on_the_sample(sample_store_copy):
    st = load_store(sample_store_copy)
    g = st.graph
    with serving(sample_store_copy) as tools:
        r = session(
            tools,
            [
                ("stores", {}),
                ("info", {}),
                ("nodes_near", {"node": 3, "radius": 5.0, "k": 4}),
                ("nodes_in_time", {"start_s": 10, "end_s": 20}),
                ("node", {"node": 2}),
                ("node_views", {"node": 2, "size": 256}),
                ("route", {"from_node": 0, "to_position": list(st.nodes[7].position), "k": 2}),
                ("ask_path", {"question": "is the way blocked?", "from_node": 0, "to_node": 7, "k": 2}),
                ("ask_all", {"question": "how many gas cylinders?"}),
            ],
        )
    stores, info, near, in_time, node, views, route, path, every = r
    assert data(stores)["stores"][0]["nodes"] == len(st.nodes) and data(stores)["stores"][0]["backend"] == "builtin"
    assert data(info)["nodes"] == len(st.nodes) and data(info)["edges"] == len(st.data.edges)

    near_nodes = data(near)["nodes"]
    dists = [n["distance_m"] for n in near_nodes]
    assert near_nodes[0]["node"] == 3 and dists == sorted(dists) and max(dists) <= 5.0 and len(near_nodes) <= 4
    for n in near_nodes:
        assert n["neighbours"] == sorted(st.neighbours[n["node"]])

    t0 = st.meta["time_span"][0]
    hits = {n["node"] for n in data(in_time)["nodes"]}
    expected = {
        nid
        for nid, rec in st.nodes.items()
        if any(a - t0 <= 20 and b - t0 >= 10 for a, b in rec.visits or [rec.time_range])
    }
    assert hits == expected and hits

    one = data(node)
    assert one["node"] == 2 and {n["node"] for n in one["neighbours"]} == set(st.neighbours[2])
    assert one["points"] == st.nodes[2].points and one["objects"] and one["measured"]["floor_z"] is not None
    # node 2 is the room with the three gas cylinders: the analyst measured vertical cylinders there
    assert sum(o["own"] and "cylinder" in o["shape"] for o in one["objects"]) >= 3
    at = st.nodes[2].position
    gaps = [((o["centre"][0] - at[0]) ** 2 + (o["centre"][1] - at[1]) ** 2) ** 0.5 for o in one["objects"]]
    assert all(a <= b + 0.01 for a, b in zip(gaps, gaps[1:]))  # nearest the node first

    v = data(views)
    assert [x["name"] for x in v["views"]] == ["top", "oblique"] and not v["truncated"]
    pngs = [c for c in views.content if c.type == "image"]
    assert len(pngs) == 2 and all(c.mime_type == "image/png" for c in pngs)
    import base64

    img = Image.open(io.BytesIO(base64.b64decode(pngs[0].data)))
    assert max(img.size) == 256

    ro = data(route)
    assert ro["to"]["node"] == 7 and ro["to"]["distance_m"] == 0.0
    lengths = [x["length_m"] for x in ro["routes"]]
    assert lengths == sorted(lengths) and len(ro["routes"]) == 2
    for x in ro["routes"]:
        assert x["nodes"][0] == 0 and x["nodes"][-1] == 7
        assert all(g.has_edge(a, b) for a, b in zip(x["nodes"], x["nodes"][1:]))

    p = data(path)
    assert [x["nodes"] for x in p["routes"]] == [x["nodes"] for x in ro["routes"]]
    assert all(x["verdict"] in ("found", "not found", "unknown") for x in p["routes"])
    assert [(x["route"], x["step"]) for x in p["results"]] == [
        (i, s) for i, x in enumerate(ro["routes"]) for s in range(len(x["nodes"]))
    ]

    a = data(every)
    cli = cli_json("query-all", sample_store_copy, "how many gas cylinders?")
    agg = next(line["aggregate"] for line in cli if "aggregate" in line)
    assert a["aggregate"]["count"] == agg["count"] == 3
    assert a["aggregate"]["objects"] == agg["objects"]
    same_answers(a["results"], [line for line in cli if "node" in line])


def test_ask_near_is_query_near_json_builtin(sample_store_copy):
    cli = cli_json("query-near", sample_store_copy, QUESTION, "--node", 0, "--no-cache")
    with serving(sample_store_copy, no_cache=True) as tools:
        first, results = all_pages(tools, "ask_near", {"question": QUESTION, "node": 0, "limit": 3})
    assert first["truncated"] and first["returned"] == 3  # three pages of answers, one query
    same_answers(results, cli)
    assert any(r["found"] for r in results)  # the person lying in the sample is found


def test_ask_near_is_query_near_json_openai_fake_server(sample_store_copy):
    with FakeLMM() as srv:
        srv.targets = scene_targets("gas_cylinder")
        lmm = ["--lmm", "openai", "--lmm-url", srv.url, "--model", "m", "--no-cache"]
        q = "any gas cylinders?"
        cli = cli_json("query-near", sample_store_copy, q, "--near", "5,1", *lmm)
        asked_by_cli = len(srv.requests)
        told: list[tuple[float, float | None, str | None]] = []

        async def progress(done: float, total: float | None, message: str | None) -> None:
            told.append((done, total, message))

        async def ask(tools: Tools) -> Any:
            async with Client(make_server(tools), mode="legacy") as client:
                return await client.call_tool(
                    "ask_near", {"question": q, "position": [5, 1]}, progress_callback=progress
                )

        with serving(sample_store_copy, lmm="openai", lmm_url=srv.url, model="m", no_cache=True) as tools:
            res = anyio.run(ask, tools)
        out = data(res)
        n = len(out["results"])  # each answer was told as it came, in order
        assert [t[:2] for t in told] == [(i, n) for i in range(1, n + 1)] and told[-1][
            2
        ] == f"{n} of {n} nodes answered"
        assert len(srv.requests) == 2 * asked_by_cli  # the MCP call asked the model itself, node by node
    same_answers(out["results"], cli)
    assert out["start"] == cli[0]["start"]
    assert any(r["detections"] for r in out["results"])  # the fake model pointed at the cylinders


def test_bad_arguments_are_tool_errors_and_the_server_goes_on(sample_store):
    with serving(sample_store, no_cache=True) as tools:
        r = session(
            tools,
            [
                ("node", {"node": 99}),
                ("nodes_near", {"node": 1, "k": "many"}),
                ("nodes_near", {"node": 1, "position": [0, 0]}),
                ("ask_near", {"question": QUESTION, "node": 0, "colour": "red"}),
                ("ask_near", {"question": "   ", "node": 0}),
                ("route", {"from_node": 0}),
                ("info", {"store": "elsewhere"}),
                ("ask_all", {"cursor": "ask_all:0123456789ab:5"}),
                ("no_such_tool", {}),
                ("node", {"node": 1}),
            ],
        )
    *bad, good = r
    messages = [x.content[0].text for x in bad]
    assert all(x.is_error for x in bad), messages
    assert all("\n" not in m and "Traceback" not in m for m in messages)
    node99, k, both, extra, blank, route, store, cursor, unknown = messages
    assert "node 99" in node99 and "ids 0-7" in node99
    assert "`k`" in k and "`position`" in both and "`colour`" in extra
    assert "question is empty" in blank and "`to_node`" in route and "elsewhere" in store
    assert "no longer kept" in cursor and "no_such_tool" in unknown
    assert not good.is_error and data(good)["node"] == 1


def test_a_client_that_disconnects_mid_call_leaves_the_cache_consistent(sample_store_copy):
    with FakeLMM(delay=0.4) as srv:
        opts = {"lmm": "openai", "lmm_url": srv.url, "model": "m", "concurrency": 2, "payload_workers": 0}
        with serving(sample_store_copy, **opts) as tools:

            async def leave_mid_call() -> None:
                async with Client(make_server(tools), mode="legacy") as client:
                    async with anyio.create_task_group() as tg:
                        tg.start_soon(client.call_tool, "ask_all", {"question": "any gas cylinders?"})
                        with anyio.fail_after(120):
                            while len(srv.requests) < 3:
                                await anyio.sleep(0.02)
                        tg.cancel_scope.cancel()  # the client gives up, then goes away

            anyio.run(leave_mid_call)
            # A request already on its way when the client left may still land (a loaded machine
            # delays it); after that none may follow.
            time.sleep(0.5)
            asked = len(srv.requests)
            time.sleep(1.0)
            assert len(srv.requests) == asked < len(load_store(sample_store_copy).nodes)  # the query stopped
        with sqlite3.connect(sample_store_copy / "cache.sqlite") as db:
            assert db.execute("PRAGMA quick_check").fetchone() == ("ok",)
        # Asked again: every node answered, the cached ones from the cache (whole answers), the rest anew.
        with serving(sample_store_copy, **opts) as tools:
            (res,) = session(tools, [("ask_all", {"question": "any gas cylinders?"})])
        out = data(res)
        cached = [r for r in out["results"] if r["cached"]]
        assert 0 < len(cached) <= asked and len(out["results"]) == 8
        assert len(srv.requests) == asked + 8 - len(cached)
        for r in out["results"]:
            assert r["answer"] == f"nothing like that in node {r['node']}" and r["found"] is False


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_stdio_and_http_servers_as_the_user_starts_them(sample_store_copy, tmp_path):
    async def over(transport: Any) -> tuple[set[str], dict[str, Any]]:
        async with Client(transport) as client:
            names = {t.name for t in (await client.list_tools()).tools}
            return names, data(await client.call_tool("nodes_near", {"position": [5, 0], "k": 2}))

    params = StdioServerParameters(command=CLI[0], args=[*CLI[1:], "mcp", str(sample_store_copy)], cwd=ROOT)
    names, near = anyio.run(over, params)
    assert names == TOOLS and near["nodes"][0]["node"] == 1  # stdout carried the protocol and nothing else

    port = _free_port()
    proc = subprocess.Popen(
        [*CLI, "mcp", str(sample_store_copy), "--http", f"127.0.0.1:{port}"],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.1)
        names, near = anyio.run(over, f"http://127.0.0.1:{port}/mcp")
        assert names == TOOLS and near["nodes"][0]["node"] == 1
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=30)
    assert out == "" and "serving" in err and f"http://127.0.0.1:{port}/mcp" in err


def test_the_docs_python_client_runs(sample_store, tmp_path):
    doc = (ROOT / "docs" / "mcp.md").read_text()
    (code,) = re.findall(r"```python\n(.*?)```", doc, flags=re.S)
    shutil.copytree(sample_store, tmp_path / "building.datagraph", ignore=shutil.ignore_patterns("cache.sqlite*"))
    (tmp_path / "client.py").write_text(code)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    proc = subprocess.run(
        [sys.executable, "client.py"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr
    tools, *answers = proc.stdout.splitlines()
    assert set(ast.literal_eval(tools)) == TOOLS
    assert answers and answers[-1].split()[1] == "True"  # the person lying in the sample, found


def test_http_needs_a_port(tmp_path):
    proc = subprocess.run([*CLI, "mcp", str(tmp_path), "--http", "127.0.0.1:x"], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.startswith("error: --http") and "Traceback" not in proc.stderr
