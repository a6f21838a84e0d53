"""`datagraph prepare`: every node's payload rendered ahead of time into the store's cache, and the
queries that follow send exactly those bytes (real build of the sample log, real HTTP server)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from datagraph_cli import build_datagraph, load_store
from datagraph_cli.ask.queries import open_cache, prepare_store
from datagraph_cli.backends.openai import Prepared, make_payload, payload_key

sys.path.insert(0, str(Path(__file__).resolve().parent / "robustness"))
from lmm_server import Server  # noqa: E402

CLI = [sys.executable, "-m", "datagraph_cli"]
SAMPLE_LOG = Path(__file__).resolve().parent.parent / "sample_logs" / "building.mcap"
SIZE = 128  # small views: the same code path, less CPU


def _run(*args, env=None):
    r = subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=300, env=env)
    assert "Traceback" not in r.stderr, r.stderr
    return r


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("prep") / "building.datagraph"
    build_datagraph(SAMPLE_LOG, out)
    return out


@pytest.fixture
def store_copy(built, tmp_path):
    dst = tmp_path / "s.datagraph"
    shutil.copytree(built, dst, ignore=shutil.ignore_patterns("cache.sqlite*"))
    return dst


def _cached_payload(store, node: int) -> Prepared | None:
    snap = store.snapshot(node)
    blob = open_cache(store).get_payload(payload_key(snap.content_hash, SIZE))
    return None if blob is None else Prepared.from_bytes(blob)


def test_prepare_fills_the_cache_and_skips_what_is_there(store_copy):
    r = _run("prepare", store_copy, "--lmm-image-size", SIZE, "--workers", 2, "--json")
    assert r.returncode == 0, r.stderr
    first = json.loads(r.stdout)
    store = load_store(store_copy)
    n = len(store.nodes)
    assert first["nodes"] == first["prepared"] == n and first["cached"] == first["failed"] == 0
    assert first["payload_bytes"] > 0
    for node in store.nodes:
        got = _cached_payload(store, node)
        assert got is not None and [v[:3] for v in got.views] == [("top", SIZE, SIZE), ("oblique", SIZE, SIZE)]
        # what a query would compute itself, byte for byte (the worker processes render the same)
        assert got == make_payload(store.snapshot(node), SIZE)
    again = json.loads(_run("prepare", store_copy, "--lmm-image-size", SIZE, "--json").stdout)
    assert again["cached"] == n and again["prepared"] == 0
    other = json.loads(_run("prepare", store_copy, "--lmm-image-size", SIZE * 2, "--json", "--workers", 1).stdout)
    assert other["prepared"] == n  # another image size is another payload


def test_the_query_sends_the_prepared_bytes(store_copy):
    store = load_store(store_copy)
    res = prepare_store(store, image_size=SIZE, workers=1)
    assert res.prepared == len(store.nodes)
    # Spoil the prepared PNG of node 1 (still a valid PNG header): if the query re-rendered, the
    # server would get the real bytes; it must get these.
    snap = store.snapshot(1)
    key = payload_key(snap.content_hash, SIZE)
    cache = open_cache(store)
    p = Prepared.from_bytes(cache.get_payload(key))
    marked = Prepared(p.summary, [(name, w, h, png + b"prepared-marker") for name, w, h, png in p.views])
    cache.put_payload(key, marked.to_bytes())
    cache.close()
    with Server() as srv:
        r = _run(
            "query-path",
            store_copy,
            "is there a table?",
            "--path",
            "0,1",
            "--lmm",
            "openai",
            "--lmm-url",
            srv.url,
            "--model",
            "m",
            "--lmm-image-size",
            SIZE,
            "--json",
        )
        assert r.returncode == 0, r.stderr
        sent = {q["node"]: q["images"] for q in srv.requests}
    assert sent["1"] == [png for *_, png in marked.views]
    # the CLI leaves through os._exit: it still closed the cache (WAL checkpointed into the file)
    assert not (store_copy / "cache.sqlite-wal").exists()
    assert sent["0"] == [png for *_, png in _cached_payload(store, 0).views]


def test_an_unreadable_node_fails_alone(store_copy):
    store = load_store(store_copy)
    (store_copy / store.nodes[2].ply).unlink()
    r = _run("prepare", store_copy, "--lmm-image-size", SIZE, "--json", "--workers", 2)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "1 node(s) could not be prepared" in lines[0] and "node 2" in lines[0], r.stderr
    out = json.loads(r.stdout)
    assert out["failed"] == 1 and out["prepared"] == len(store.nodes) - 1 and "2" in out["failures"]
    assert _cached_payload(store, 0) is not None


def test_bad_arguments_are_one_line_errors(store_copy, tmp_path):
    for args, needle in [
        ((store_copy, "--workers", 0), "--workers"),
        ((store_copy, "--lmm-image-size", 8), "image size"),
        ((tmp_path / "nope",), "no store"),
    ]:
        r = _run("prepare", *args)
        assert r.returncode != 0 and r.stdout == ""
        assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, r.stderr
    assert not (store_copy / "cache.sqlite").exists()  # refused before anything was written


def test_query_near_asks_the_start_before_the_graph_search(built, monkeypatch):
    """The start node is visit 0 whatever the plan: its call is under way before plan_near runs."""
    import threading

    from datagraph_cli.ask import queries as ask
    from datagraph_cli.ask.queries import Asking
    from datagraph_cli.types import Answer

    started = threading.Event()

    class Backend:
        name, model, prompt_version = "probe", "p", "1"

        def answer(self, snapshot, question):
            if snapshot.node_id == 3:
                started.set()
            return Answer("no", False, self.name, self.model)

    real_plan = ask.plan_near
    seen = []

    def plan_near(*a, **k):
        seen.append(started.wait(10.0))  # blocks the search until the start node is being asked
        return real_plan(*a, **k)

    monkeypatch.setattr(ask, "plan_near", plan_near)
    store = load_store(built)
    run, plan = ask.query_near(store, "anything?", Asking(backend=Backend(), concurrency=2), node=3)
    results = list(run)
    assert seen == [True]
    assert [r.node for r in results] == [v.node for v in plan.visits] and results[0].node == 3
    assert plan.start == 3 and run.stats.total == len(plan.visits) == plan.reachable
    assert results[0].position == tuple(float(c) for c in store.nodes[3].position)


def test_payload_workers_send_the_bytes_the_threads_make(store_copy):
    """On a cold store, worker processes make payloads beside the query's threads: the same bytes
    (cached under the same key, sent to the model) as the thread would make."""
    from datagraph_cli.ask import queries as ask
    from datagraph_cli.ask.queries import Asking, query_near
    from datagraph_cli.backends.openai import OpenAIBackend

    store = load_store(store_copy)
    with Server() as srv:
        backend = OpenAIBackend(url=srv.url, model="m", image_size=SIZE)
        asking = Asking(backend=backend, cache=open_cache(store), concurrency=4, payload_workers=1)
        ask._backend(asking, store)  # the query below uses the same workers (one set per store)
        workers = asking._workers[str(store.root)]
        workers.start(wait=120)
        try:
            run, plan = query_near(store, "is there a table?", asking, node=0)
            results = list(run)
            sent = {int(q["node"]): q["images"] for q in srv.requests}
        finally:
            asking.close()
            backend.close()
    assert [r.node for r in results] == [v.node for v in plan.visits] and all(r.error is None for r in results)
    assert workers.made >= 1  # the first miss after start went to the free worker
    for node in store.nodes:
        want = make_payload(store.snapshot(node), SIZE)
        assert _cached_payload(store, node).to_bytes() == want.to_bytes()
        assert sent[node] == [png for *_, png in want.views]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")  # a zombie has exited


def _all_end(pids: list[int], within: float = 20.0) -> bool:
    import time

    deadline = time.monotonic() + within
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return not any(_alive(p) for p in pids)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads process states from /proc")
def test_prepare_workers_end_with_their_parent(store_copy):
    # `datagraph prepare` killed outright, mid-store: its worker processes go with it.
    script = (
        "import multiprocessing, os, sys\n"
        "from datagraph_cli import load_store\n"
        "from datagraph_cli.ask import queries as ask\n"
        "def progress(done, total):\n"
        "    print(' '.join(str(p.pid) for p in multiprocessing.active_children()), flush=True)\n"
        "    os._exit(0)\n"
        "ask.prepare_store(load_store(sys.argv[1]), image_size=16, workers=2, on_progress=progress)\n"
    )
    r = subprocess.run([sys.executable, "-c", script, str(store_copy)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    pids = [int(p) for p in r.stdout.split()]
    assert len(pids) == 2
    assert _all_end(pids)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads process states from /proc")
def test_payload_workers_end_with_their_parent(store_copy):
    # A query killed outright (no atexit, no close) must not leave its workers behind.
    script = (
        "import os, sys\n"
        "from datagraph_cli import load_store\n"
        "from datagraph_cli.ask import queries as ask\n"
        "from datagraph_cli.backends.openai import OpenAIBackend\n"
        "store = load_store(sys.argv[1])\n"
        "b = OpenAIBackend(url='http://127.0.0.1:9/v1', model='m', image_size=16)\n"
        "a = ask.Asking(backend=b, cache=ask.open_cache(store), payload_workers=2)\n"
        "ask._backend(a, store)\n"
        "w = a._workers[str(store.root)]\n"
        "w.start(wait=120)\n"
        "print(' '.join(str(p) for p in w._pool._processes), flush=True)\n"
        "os._exit(0)\n"
    )
    r = subprocess.run([sys.executable, "-c", script, str(store_copy)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    pids = [int(p) for p in r.stdout.split()]
    assert pids
    assert _all_end(pids)
