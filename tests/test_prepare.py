"""Payloads ahead of time (`datagraph prepare`) and beside a query (worker processes): every node's
payload in the store's cache, and the queries that follow send exactly those bytes (real build of
the sample log, real HTTP server)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fake_lmm import FakeLMM

from datagraph_cli import load_store
from datagraph_cli.ask.cache import open_cache
from datagraph_cli.ask.prepare import prepare_store
from datagraph_cli.ask.queries import Asking, query_near
from datagraph_cli.backends.openai import PROMPT_VERSION, OpenAIBackend
from datagraph_cli.backends.payload import Prepared, make_payload, payload_key
from datagraph_cli.errors import InputError

pytestmark = pytest.mark.slow  # the sample store's build, and whole processes

CLI = [sys.executable, "-m", "datagraph_cli"]
SIZE = 128  # small views: the same code path, less CPU


def _run(*args, env=None):
    r = subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=300, env=env)
    assert "Traceback" not in r.stderr, r.stderr
    return r


@pytest.fixture
def store_copy(sample_store_copy):
    return sample_store_copy


def _cached_payload(store, node: int) -> Prepared | None:
    snap = store.snapshot(node)
    with open_cache(store) as cache:
        blob = cache.get_payload(payload_key(snap.content_hash, SIZE, PROMPT_VERSION))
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
    key = payload_key(snap.content_hash, SIZE, PROMPT_VERSION)
    cache = open_cache(store)
    p = Prepared.from_bytes(cache.get_payload(key))
    marked = Prepared(p.summary, [(name, w, h, png + b"prepared-marker") for name, w, h, png in p.views])
    cache.put_payload(key, marked.to_bytes())
    cache.close()
    with FakeLMM() as srv:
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
        sent = {q.node: q.images for q in srv.requests}
    assert sent[1] == [png for *_, png in marked.views]
    # the CLI closed the cache on its way out (WAL checkpointed into the file)
    assert not (store_copy / "cache.sqlite-wal").exists()
    assert sent[0] == [png for *_, png in _cached_payload(store, 0).views]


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
        ((store_copy, "--lmm-image-size", 8), "error: --lmm-image-size must be 16..4096 px, got 8"),
        ((tmp_path / "nope",), "no store"),
    ]:
        r = _run("prepare", *args)
        assert r.returncode != 0 and r.stdout == ""
        assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, r.stderr
    assert not (store_copy / "cache.sqlite").exists()  # refused before anything was written


def test_query_near_plans_the_whole_near_order_before_it_asks(sample_store):
    from datagraph_cli.backends.builtin import BuiltinBackend
    from datagraph_cli.graph.traverse import plan_near

    store = load_store(sample_store)
    run, plan = query_near(store, "is there a table?", Asking(backend=BuiltinBackend(), concurrency=2), node=3)
    assert plan.visits == plan_near(store.graph, 3).visits  # complete before the first answer
    assert run.stats.total == len(plan.visits) == plan.reachable
    results = list(run)
    assert [r.node for r in results] == [v.node for v in plan.visits] and results[0].node == 3
    assert results[0].position == tuple(float(c) for c in store.nodes[3].position)


def test_payload_workers_send_the_bytes_the_threads_make(store_copy):
    """On a cold store, worker processes make payloads beside the query's threads: the same bytes
    (cached under the same key, sent to the model) as the thread would make."""
    store = load_store(store_copy)
    with FakeLMM() as srv, OpenAIBackend(url=srv.url, model="m", image_size=SIZE) as backend:
        asking = Asking(backend=backend, cache=open_cache(store), concurrency=4, payload_workers=1)
        try:
            workers = asking.start_payload_workers(store, wait=120)  # up before the query's first miss
            run, plan = query_near(store, "is there a table?", asking, node=0)
            results = list(run)
            sent = {q.node: q.images for q in srv.requests}
        finally:
            asking.close()
            asking.cache.close()
    assert [r.node for r in results] == [v.node for v in plan.visits] and all(r.error is None for r in results)
    assert workers is not None and workers.made >= 1  # the first miss went to the free worker
    for node in store.nodes:
        want = make_payload(store.snapshot(node), SIZE)
        assert _cached_payload(store, node).to_bytes() == want.to_bytes()
        assert sent[node] == [png for *_, png in want.views]


def test_no_payload_workers_without_a_cache_or_for_the_builtin_backend(sample_store, tmp_path):
    from datagraph_cli.ask.cache import AnswerCache
    from datagraph_cli.backends.builtin import BuiltinBackend

    store = load_store(sample_store)
    with (
        OpenAIBackend(url="http://127.0.0.1:9/v1", model="m", image_size=SIZE) as backend,
        AnswerCache(tmp_path / "c.sqlite") as cache,
    ):
        assert Asking(backend=backend, cache=None, payload_workers=2).start_payload_workers(store) is None
        assert Asking(backend=backend, cache=cache, payload_workers=0).start_payload_workers(store) is None
        assert Asking(backend=backend, cache=cache, concurrency=1).start_payload_workers(store) is None
        assert Asking(backend=BuiltinBackend(), cache=cache, payload_workers=2).start_payload_workers(store) is None


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")  # a zombie has exited


def _all_end(pids: list[int], within: float = 20.0) -> bool:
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
        "from datagraph_cli.ask.prepare import prepare_store\n"
        "def progress(done, total):\n"
        "    print(' '.join(str(p.pid) for p in multiprocessing.active_children()), flush=True)\n"
        "    os._exit(0)\n"
        "prepare_store(load_store(sys.argv[1]), image_size=16, workers=2, on_progress=progress)\n"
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
        "import multiprocessing, os, sys\n"
        "from datagraph_cli import load_store\n"
        "from datagraph_cli.ask.queries import Asking, open_cache\n"
        "from datagraph_cli.backends.openai import OpenAIBackend\n"
        "store = load_store(sys.argv[1])\n"
        "b = OpenAIBackend(url='http://127.0.0.1:9/v1', model='m', image_size=16)\n"
        "a = Asking(backend=b, cache=open_cache(store), payload_workers=2)\n"
        "a.start_payload_workers(store, wait=120)\n"
        "print(' '.join(str(p.pid) for p in multiprocessing.active_children()), flush=True)\n"
        "os._exit(0)\n"
    )
    r = subprocess.run([sys.executable, "-c", script, str(store_copy)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    pids = [int(p) for p in r.stdout.split()]
    assert pids
    assert _all_end(pids)


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _prepare_with_workers(store_copy, settle: float = 0.5):
    """`datagraph prepare` with 2 workers in its own process group, ``settle`` s after they are
    started (0.5 s: busy making payloads; 0: still starting Python): (the process, its children's pids)."""
    proc = subprocess.Popen(
        # The largest views, so that the store's payloads keep both workers busy for seconds.
        [*CLI, "prepare", str(store_copy), "--workers", "2", "--lmm-image-size", "4096", "-q"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    while len(_children(proc.pid)) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(settle)  # no timing is asserted: either way the Ctrl-C below must end it cleanly
    return proc, _children(proc.pid)


def _stderr_once_ended(proc, after: str) -> str:
    """The stderr of ``proc`` once it has exited; not within 60 s: it is killed and the test fails."""
    import os
    import signal

    try:
        return proc.communicate(timeout=60)[1]
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"datagraph prepare did not exit after {after}")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
def test_prepare_ends_on_ctrl_c_with_its_workers(store_copy):
    import os
    import signal

    proc, kids = _prepare_with_workers(store_copy)
    assert len(kids) >= 2
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    err = _stderr_once_ended(proc, "Ctrl-C")
    assert proc.returncode == 130, err
    assert err.splitlines()[-1] == "interrupted: the payloads prepared so far stay in the cache"
    assert _all_end(kids)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
def test_a_ctrl_c_while_the_workers_start_prints_no_traceback(store_copy):
    """A Ctrl-C reaches the whole process group, the workers too: one still starting Python (before
    its initializer ignores SIGINT) died of it with a traceback on the terminal, in about one run in
    six of these, whose Ctrl-C falls at moments spread over the workers' start."""
    import os
    import signal

    for settle in (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5):
        proc, _kids = _prepare_with_workers(store_copy, settle=settle)
        os.killpg(proc.pid, signal.SIGINT)
        err = _stderr_once_ended(proc, "Ctrl-C")
        assert proc.returncode == 130, err
        assert err.splitlines() == ["interrupted: the payloads prepared so far stay in the cache"], err


def test_a_stopped_pool_leaves_no_thread_to_race_the_exit_handler(store_copy):
    """On a Ctrl-C the pool is stopped; its manager thread, left running, closed its wake-up pipe while
    the interpreter's exit handler wrote to it: "OSError: [Errno 9] Bad file descriptor" after the last
    line, now and then (the test above, once in a full run)."""
    from datagraph_cli.ask import prepare

    root = str(store_copy)
    for settle in (0.0, 0.2, 0.4):
        pool = prepare._spawn_pool(root, 2)
        for n in range(4):
            pool.submit(prepare._payload_job, root, n, SIZE, PROMPT_VERSION)
        manager, wakeup = pool._executor_manager_thread, pool._executor_manager_thread_wakeup
        time.sleep(settle)
        prepare._stop_pool(pool)
        assert manager is not None and not manager.is_alive(), settle
        assert wakeup is not None and wakeup._closed, settle


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
def test_prepare_ends_when_a_worker_dies(store_copy):
    import os
    import signal

    proc, kids = _prepare_with_workers(store_copy)
    workers = [k for k in kids if "resource_tracker" not in Path(f"/proc/{k}/cmdline").read_text()]
    assert workers
    os.kill(workers[0], signal.SIGKILL)  # a worker killed (out of memory, say)
    err = _stderr_once_ended(proc, "a worker died")
    assert proc.returncode == 1, err
    assert "Traceback" not in err and "internal error" not in err, err
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "a payload worker process died" in errors[0] and "--workers" in errors[0]
    assert _all_end(kids)


def test_prepare_takes_the_backend_and_keys_its_payloads_by_it(store_copy):
    # The payloads made for a given backend are cached under that backend's own key (its image size
    # and prompt version): what its queries then look up.
    store = load_store(store_copy)
    backend = OpenAIBackend("http://127.0.0.1:9/v1", "m", image_size=SIZE)
    try:
        res = prepare_store(store, backend, workers=1)
        assert res.prepared == len(store.nodes)
        with open_cache(store) as cache:
            assert cache.get_payload(backend.payload_key(store.snapshot(0))) is not None
        # A backend whose payloads are not cached by content has nothing to prepare: said, not done.
        custom = OpenAIBackend("http://127.0.0.1:9/v1", "m", image_size=SIZE, describe=lambda snap: "x")
        with pytest.raises(InputError, match="nothing to prepare"):
            prepare_store(store, custom, workers=1)
        custom.close()
        with pytest.raises(InputError, match="`image_size` 64 is not the backend's"):
            prepare_store(store, backend, image_size=64)
    finally:
        backend.close()


def test_a_builtin_query_imports_no_http_client(sample_store):
    # The ask half is backend-neutral: a query with the builtin analyst never loads httpx.
    probe = (
        "import sys\n"
        "from datagraph_cli import load_store\n"
        "from datagraph_cli.ask.queries import Asking, query_all, query_near, query_path\n"
        "from datagraph_cli.backends.registry import make_backend\n"
        "store = load_store(sys.argv[1])\n"
        "asking = Asking(backend=make_backend('builtin'), concurrency=2)\n"
        "run, _ = query_near(store, 'is there a table?', asking, node=0)\n"
        "assert list(run)\n"
        "run, _ = query_path(store, 'is there a table?', asking, path=[0, 1])\n"
        "assert list(run)\n"
        "print('httpx' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", probe, sample_store], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "False\n"
    # the CLI's query commands too
    cli = (
        "import sys\nfrom datagraph_cli.cli.app import app\ntry:\n    app(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
    )
    cli += "print('httpx' in sys.modules, file=sys.stderr)\n"
    for args in (
        ["query-near", sample_store, "is there a table?", "--node", "0", "--no-cache", "--json"],
        ["query-all", sample_store, "how many tables?", "--no-cache", "--json"],
    ):
        r = subprocess.run([sys.executable, "-c", cli, *map(str, args)], capture_output=True, text=True, timeout=300)
        assert r.stderr.strip().splitlines()[-1] == "False", r.stderr
