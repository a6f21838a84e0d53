"""Benchmark of `datagraph mcp` (issue 29): how long an agent waits for the tools, and what a tool
call adds to the query it runs.

Input: a store built from a simulated building (``--rooms`` rooms, mixed layout, seed 1; the log is
cached under ``bench/.cache/``, the store built beside it once), or ``--store`` for one already built.

1. **Start to first tool list.** ``datagraph mcp STORE`` started as a client starts it (the SDK's
   stdio client spawns the command), timed from the spawn to the ``tools/list`` answer; beside it, in
   the same rounds, ``datagraph info STORE --json`` from spawn to exit (the CLI's own floor: Python,
   imports, store load). Target: the median start under 1.5 s.
2. **What a call adds.** In one process, alternating, the same question as a library call
   (``query_near`` / ``query_all`` drained, each result's ``to_json``: what ``--json`` prints) and as
   an MCP ``tools/call`` through the SDK's client over its memory streams (JSON-RPC framing, the
   tool's thread, the page's JSON); builtin analyst, answers from the cache (the query's fastest case,
   where the overhead weighs most) and with the cache off. Target: median(MCP - library) under 50 ms
   of wall time; beside it the same of this process's CPU time (every thread), which a loaded machine
   inflates less than the waits of the thread hand-offs.

    .venv/bin/python bench/bench_mcp.py                 # 30 rooms, 7 rounds
    .venv/bin/python bench/bench_mcp.py --store building.datagraph --rounds 5

Exit status 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import anyio

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CACHE, DATAGRAPH, PY, cached_log, machine, table  # noqa: E402

START_TARGET_S = 1.5
CALL_TARGET_S = 0.050
QUESTION = "is there a person lying on the floor?"
COUNT = "how many gas cylinders?"


def built_store(rooms: int) -> Path:
    log = cached_log("mcp", rooms=rooms, layout="mixed", seed=1)
    store = CACHE / f"{log.stem}.datagraph"
    if not (store / "graph.json").exists():
        print(f"building {store.name} ...", file=sys.stderr, flush=True)
        subprocess.run([DATAGRAPH, "build", str(log), "-o", str(store), "-q", "--force"], check=True)
    return store


async def _first_list(store: Path) -> float:
    from mcp import Client, StdioServerParameters

    params = StdioServerParameters(command=DATAGRAPH, args=["mcp", str(store)])
    t = time.perf_counter()
    async with Client(params) as client:
        tools = (await client.list_tools()).tools
        dt = time.perf_counter() - t
    assert len(tools) == 10, [x.name for x in tools]
    return dt


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def start_times(store: Path, rounds: int) -> dict[str, list[float]]:
    """Per round: wall seconds to the first tool list, and the server process's CPU seconds (start to
    exit: the list, then stdin closed); the same of `datagraph info --json`."""
    out: dict[str, list[float]] = {"mcp": [], "mcp_cpu": [], "info": [], "info_cpu": []}
    for _ in range(rounds):
        cpu, t = _children_cpu(), time.perf_counter()
        subprocess.run([DATAGRAPH, "info", str(store), "--json"], check=True, stdout=subprocess.DEVNULL)
        out["info"].append(time.perf_counter() - t)
        out["info_cpu"].append(_children_cpu() - cpu)
        cpu = _children_cpu()
        out["mcp"].append(anyio.run(_first_list, store))
        out["mcp_cpu"].append(_children_cpu() - cpu)
    return out


def call_overheads(store_path: Path, rounds: int, cached: bool) -> dict[str, dict[str, list[float]]]:
    """Per tool, per round: wall and CPU seconds (this process, every thread) of the library call and
    of the MCP call."""
    from mcp import Client

    from datagraph_cli.ask.queries import query_all, query_near
    from datagraph_cli.cli.options import AskOptions
    from datagraph_cli.graph.store import load_store
    from datagraph_cli.serve.mcp import make_server
    from datagraph_cli.serve.tools import Served, Tools

    store = load_store(store_path)
    out: dict[str, dict[str, list[float]]] = {
        name: {"lib": [], "via": [], "lib_cpu": [], "via_cpu": []} for name in ("ask_near", "ask_all")
    }
    with AskOptions(no_cache=not cached).asking(store) as asking:
        tools = Tools([Served(store_path.name, store, lambda: asking)])

        def library(name: str) -> None:
            if name == "ask_near":
                run, _ = query_near(store, QUESTION, asking, node=0)
                with run:
                    [r.to_json() for r in run]
            else:
                res = query_all(store, COUNT, asking)
                [r.to_json() for r in res.answers]
                res.aggregate.to_dict()

        args = {"ask_near": {"question": QUESTION, "node": 0}, "ask_all": {"question": COUNT}}

        async def session() -> None:
            async with Client(make_server(tools), mode="legacy") as client:
                for name in out:  # warm: the answers cached, the modules imported, the measure cache filled
                    library(name)
                    assert not (await client.call_tool(name, args[name])).is_error
                for _ in range(rounds):
                    for name, f in out.items():
                        t, c = time.perf_counter(), time.process_time()
                        library(name)
                        f["lib"].append(time.perf_counter() - t)
                        f["lib_cpu"].append(time.process_time() - c)
                        t, c = time.perf_counter(), time.process_time()
                        result = await client.call_tool(name, args[name])
                        f["via"].append(time.perf_counter() - t)
                        f["via_cpu"].append(time.process_time() - c)
                        assert not result.is_error, result.content[0].text

        anyio.run(session)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rooms", type=int, default=30)
    ap.add_argument("--store", type=Path, help="a built store to serve (default: build the simulated one)")
    ap.add_argument("--rounds", type=int, default=7)
    a = ap.parse_args(argv)
    store = a.store or built_store(a.rooms)
    from datagraph_cli.graph.store import load_store

    nodes = len(load_store(store).nodes)
    print(f"bench_mcp: {store.name}, {nodes} nodes; {machine()}; {PY}", flush=True)
    st = {k: statistics.median(v) for k, v in start_times(store, a.rounds).items()}
    rows: list[tuple[str, str, str, bool | None]] = [
        ("start -> first tool list (median)", f"{st['mcp']:.2f} s", f"< {START_TARGET_S} s",
         st["mcp"] < START_TARGET_S),
        ("  server process CPU, start -> exit", f"{st['mcp_cpu']:.2f} s", "(info)", None),
        ("`datagraph info --json`, spawn -> exit (median)", f"{st['info']:.2f} s", "(floor)", None),
        ("  its CPU", f"{st['info_cpu']:.2f} s", "(info)", None),
        ("start / info: wall, CPU", f"{st['mcp'] / st['info']:.2f}, {st['mcp_cpu'] / st['info_cpu']:.2f}", "(info)",
         None),
    ]  # fmt: skip
    for cached in (True, False):
        for name, f in call_overheads(store, a.rounds, cached).items():
            extra = statistics.median([v - x for v, x in zip(f["via"], f["lib"])])
            extra_cpu = statistics.median([v - x for v, x in zip(f["via_cpu"], f["lib_cpu"])])
            what = f"{name}, {'answers cached' if cached else 'answer cache off'}"
            ms = {k: statistics.median(v) * 1000 for k, v in f.items()}
            rows.append((f"{what}: library, wall (CPU)", f"{ms['lib']:.0f} ms ({ms['lib_cpu']:.0f})", "", None))
            rows.append((f"{what}: via MCP, wall (CPU)", f"{ms['via']:.0f} ms ({ms['via_cpu']:.0f})", "", None))
            rows.append((f"{what}: MCP adds, wall", f"{extra * 1000:.1f} ms", "< 50 ms", extra < CALL_TARGET_S))
            rows.append((f"{what}: MCP adds, CPU", f"{extra_cpu * 1000:.1f} ms", "(info)", None))
    ok = table(rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
