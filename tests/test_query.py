"""The query engine: order under concurrency, early results, stop-on-found, cache, errors.

Coordination is by events and barriers, not by timing: every wait has a timeout so a bug fails
the test instead of hanging it.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from datagraph_cli.ask.engine import QueryResult, run_query
from datagraph_cli.backends.base import Prepared, PreparingBackend
from datagraph_cli.errors import InputError, LMMError, StoreError
from datagraph_cli.graph.traverse import Visit
from datagraph_cli.types import Answer, NodeSnapshot

WAIT = 10.0  # seconds; only reached when something is broken


class FakeBackend:
    """Answers "found" for chosen nodes; can block a node on a gate, sleep, or fail with LMMError."""

    name = "fake"
    model = "fake-1"
    prompt_version = "p1"

    def __init__(self, n=100, found=(), fail=(), gates=None, delays=None, barrier=None):
        self.lock = threading.Lock()
        self.calls: list[int] = []
        self.finished: list[int] = []
        self.threads: set[str] = set()
        self.active = 0
        self.max_active = 0
        self.found = set(found)
        self.fail = set(fail)
        self.gates = gates or {}
        self.delays = delays or {}
        self.barrier = barrier
        self.started = {i: threading.Event() for i in range(n)}

    def answer(self, snapshot: NodeSnapshot, question: str) -> Answer:
        n = snapshot.node_id
        with self.lock:
            self.calls.append(n)
            self.threads.add(threading.current_thread().name)
            self.active += 1
            self.max_active = max(self.max_active, self.active)
        self.started[n].set()
        try:
            if self.barrier is not None:
                self.barrier.wait(WAIT)  # all workers must be in here at once
            gate = self.gates.get(n)
            if gate is not None and not gate.wait(WAIT):
                raise AssertionError(f"gate for node {n} never opened")
            time.sleep(self.delays.get(n, 0.0))
            if n in self.fail:
                raise LMMError(f"server down at node {n}")
            return Answer(f"answer {n} to {question}", n in self.found, self.name, self.model, {"n": np.int64(n)})
        finally:
            with self.lock:
                self.active -= 1
                self.finished.append(n)


class Loader:
    """load_snapshot stand-in: records the thread it runs in; raises StoreError for chosen nodes."""

    def __init__(self, bad=(), hashed=True):
        self.bad = set(bad)
        self.hashed = hashed
        self.threads: list[threading.Thread] = []
        self.loaded: list[int] = []
        self.lock = threading.Lock()

    def __call__(self, node: int) -> NodeSnapshot:
        with self.lock:
            self.threads.append(threading.current_thread())
            self.loaded.append(node)
        if node in self.bad:
            raise StoreError(f"node {node}: PLY file is truncated; rebuild the store")
        return NodeSnapshot(
            node_id=node,
            position=np.array([float(node), 0.0, 0.0]),
            orientation=np.array([0.0, 0.0, 0.0, 1.0]),
            points=np.zeros((0, 3)),
            content_hash=f"sha-{node}" if self.hashed else "",
        )


class DictCache:
    """The duck type run_query codes against (cache.AnswerCache)."""

    def __init__(self):
        self.data: dict = {}
        self.keys: list[tuple] = []

    def key(self, content_hash, question, backend_name, model, prompt_version):
        k = (content_hash, question, backend_name, model, prompt_version)
        self.keys.append(k)
        return k

    def get(self, key):
        return self.data.get(key)

    def put(self, key, answer):
        self.data[key] = answer


def settled(run, backend) -> int:
    """Wait until every call the run counted has reached the backend; return the count."""
    deadline = time.monotonic() + WAIT
    while len(backend.calls) != run.stats.calls and time.monotonic() < deadline:
        time.sleep(0.005)
    assert len(backend.calls) == run.stats.calls
    return run.stats.calls


def visits(nodes) -> list[Visit]:
    return [Visit(n, i, 3.0 * i, (float(n), 0.0, 0.0)) for i, n in enumerate(nodes)]


def test_results_in_traversal_order_when_completion_is_out_of_order():
    # node 0 may only finish after nodes 1, 2 and 3 have: completion order != traversal order
    gate0 = threading.Event()
    backend = FakeBackend(gates={0: gate0})
    loader = Loader()

    def release_when_others_done():
        for n in (1, 2, 3):
            assert backend.started[n].wait(WAIT)
        deadline = time.monotonic() + WAIT
        while not {1, 2, 3} <= set(backend.finished) and time.monotonic() < deadline:
            time.sleep(0.005)
        gate0.set()

    helper = threading.Thread(target=release_when_others_done)
    helper.start()
    try:
        got = [r.node for r in run_query(visits(range(10)), loader, backend, "door?", concurrency=4)]
    finally:
        gate0.set()
        helper.join(WAIT)
    assert got == list(range(10))
    assert backend.finished.index(0) > backend.finished.index(3)
    assert all(t is not threading.main_thread() for t in loader.threads)  # loaded in the workers


def test_order_kept_with_reverse_delays():
    delays = {n: 0.002 * (12 - n) for n in range(12)}
    backend = FakeBackend(delays=delays)
    results = list(run_query(visits(range(12)), Loader(), backend, "q", concurrency=4))
    assert [r.node for r in results] == list(range(12))
    assert [r.hop for r in results] == list(range(12))
    assert results[3].answer == "answer 3 to q" and results[3].found is False
    assert backend.max_active <= 4


def test_runs_concurrently_up_to_the_limit():
    barrier = threading.Barrier(3)  # breaks (and fails the test) unless 3 calls overlap
    backend = FakeBackend(barrier=barrier)
    results = list(run_query(visits(range(3)), Loader(), backend, "q", concurrency=3))
    assert [r.node for r in results] == [0, 1, 2]
    assert backend.max_active == 3 and len(backend.threads) == 3
    backend = FakeBackend(delays={n: 0.001 for n in range(20)})
    list(run_query(visits(range(20)), Loader(), backend, "q", concurrency=2))
    assert backend.max_active <= 2


def test_first_result_is_yielded_before_later_slow_ones_finish():
    gate = threading.Event()
    backend = FakeBackend(gates={n: gate for n in range(1, 8)})
    run = run_query(visits(range(8)), Loader(), backend, "q", concurrency=4)
    try:
        first = next(run)
        assert first.node == 0
        assert not gate.is_set()
        assert backend.started[1].wait(WAIT)
        assert 1 not in backend.finished  # node 1 is still being asked
    finally:
        gate.set()
    assert [r.node for r in run] == list(range(1, 8))
    assert run.stats.nodes == 8 and run.stats.stopped is None


def test_stop_on_found_stops_and_cancels():
    backend = FakeBackend(found={2}, delays={n: 0.002 for n in range(60)})
    run = run_query(visits(range(60)), Loader(), backend, "q", concurrency=2, stop_on_found=True)
    results = list(run)
    assert [r.node for r in results] == [0, 1, 2]
    assert results[-1].found is True
    s = run.stats
    assert s.stopped == "found" and s.found == 1 and s.nodes == 3 and s.remaining == 57
    calls_at_end = s.calls
    time.sleep(0.05)
    assert len(backend.calls) == calls_at_end < 60  # nothing new started after the stop


def test_stop_on_found_caches_the_calls_in_flight():
    # Nodes 1 and 2 are being asked when node 0 is found: the calls are paid for, so the run waits for
    # them and caches their answers (a repeat of the query makes no call), but does not yield them.
    gate = threading.Event()
    cache = DictCache()
    backend = FakeBackend(found={0}, gates={1: gate, 2: gate})
    run = run_query(visits(range(10)), Loader(), backend, "q", cache=cache, concurrency=3, stop_on_found=True)
    first = next(run)
    assert first.found is True
    assert backend.started[1].wait(WAIT) and backend.started[2].wait(WAIT)
    threading.Timer(0.1, gate.set).start()  # the calls return after the stop
    with pytest.raises(StopIteration):
        next(run)
    assert run.stats.stopped == "found"
    assert run.stats.discarded >= 2  # not yielded
    assert {k[0] for k in cache.data} >= {"sha-0", "sha-1", "sha-2"}
    again = FakeBackend(found={0})
    rerun = run_query(visits(range(10)), Loader(), again, "q", cache=cache, concurrency=3, stop_on_found=True)
    assert [r.node for r in rerun] == [0]
    assert not set(again.calls) & {0, 1, 2}, again.calls  # they come from the cache
    assert settled(run, backend) < 10


def test_without_stop_on_found_every_node_is_asked():
    backend = FakeBackend(found={1, 3})
    run = run_query(visits(range(5)), Loader(), backend, "q")
    assert [r.found for r in run] == [False, True, False, True, False]
    assert run.stats.found == 2 and run.stats.calls == 5 and run.stats.stopped is None


def test_cache_hits_make_no_backend_call():
    cache = DictCache()
    warm = Answer("cached answer", True, "fake", "fake-1")
    cache.put(("sha-2", "q", "fake", "fake-1", "p1"), warm)
    backend = FakeBackend()
    run = run_query(visits(range(4)), Loader(), backend, "q", cache=cache)
    results = list(run)
    assert sorted(backend.calls) == [0, 1, 3]
    assert results[2].cached and results[2].answer == "cached answer" and results[2].found is True
    assert not results[0].cached
    assert run.stats.cache_hits == 1 and run.stats.calls == 3
    assert ("sha-0", "q", "fake", "fake-1", "p1") in cache.data  # new answers were stored
    # a second run is served entirely from the cache
    backend2 = FakeBackend()
    run2 = run_query(visits(range(4)), Loader(), backend2, "q", cache=cache)
    assert all(r.cached for r in run2)
    assert backend2.calls == [] and run2.stats.cache_hits == 4
    # a different question misses
    backend3 = FakeBackend()
    list(run_query(visits(range(4)), Loader(), backend3, "other question", cache=cache))
    assert sorted(backend3.calls) == [0, 1, 2, 3]


def test_snapshot_without_content_hash_is_not_cached():
    cache = DictCache()
    backend = FakeBackend()
    list(run_query(visits(range(3)), Loader(hashed=False), backend, "q", cache=cache))
    list(run_query(visits(range(3)), Loader(hashed=False), backend, "q", cache=cache))
    assert len(backend.calls) == 6 and cache.data == {}


def test_revisited_node_is_asked_once():
    backend = FakeBackend()
    vs = [Visit(n, i, float(i), None, step=i, route=0) for i, n in enumerate([0, 1, 2, 1, 0])]
    run = run_query(vs, Loader(), backend, "q")
    results = list(run)
    assert [r.node for r in results] == [0, 1, 2, 1, 0]
    assert sorted(backend.calls) == [0, 1, 2]
    assert [r.repeat for r in results] == [False, False, False, True, True]
    assert results[3].answer == results[1].answer
    assert run.stats.calls == 3 and run.stats.repeats == 2


def test_unreadable_node_gets_an_error_result_and_traversal_continues():
    backend = FakeBackend(found={4})
    run = run_query(visits(range(6)), Loader(bad={2}), backend, "q")
    results = list(run)
    assert [r.node for r in results] == list(range(6))
    bad = results[2]
    assert bad.found is None and "truncated" in bad.error and bad.answer == ""
    assert bad.backend == "fake" and bad.model == "fake-1"
    assert 2 not in backend.calls
    assert run.stats.errors == 1 and run.stats.found == 1
    assert bad.to_json()["error"] == bad.error
    assert "error" not in results[0].to_json()


def test_lmm_error_midway_yields_earlier_results_then_raises():
    # node 1 is slow and node 3 fails first: 0, 1, 2 must still come out, then the error
    gate = threading.Event()
    backend = FakeBackend(fail={3}, gates={1: gate}, n=200)

    def open_gate_after_failure():
        backend.started[3].wait(WAIT)
        deadline = time.monotonic() + WAIT
        while 3 not in backend.finished and time.monotonic() < deadline:
            time.sleep(0.005)
        gate.set()

    helper = threading.Thread(target=open_gate_after_failure)
    helper.start()
    got: list[int] = []
    run = run_query(visits(range(200)), Loader(), backend, "q", concurrency=4)
    try:
        with pytest.raises(LMMError, match="server down at node 3"):
            for r in run:
                got.append(r.node)
    finally:
        gate.set()
        helper.join(WAIT)
    assert got == [0, 1, 2]
    assert run.stats.stopped == "error" and run.stats.nodes == 3
    assert len(backend.calls) < 200  # nothing new was submitted after the failure


def test_on_result_called_in_order_and_stats_after_iteration():
    seen: list[int] = []
    run = run_query(visits([5, 3, 9]), Loader(), FakeBackend(), "q", on_result=lambda r: seen.append(r.node))
    assert [r.node for r in run] == [5, 3, 9]
    assert seen == [5, 3, 9]
    s = run.stats.to_json()
    assert s["nodes"] == 3 and s["calls"] == 3 and s["total"] == 3 and s["remaining"] == 0
    json.dumps(s)


def test_close_early_cancels_the_rest():
    gate = threading.Event()
    backend = FakeBackend(gates={n: gate for n in range(1, 50)})
    with run_query(visits(range(50)), Loader(), backend, "q", concurrency=2) as run:
        assert next(run).node == 0
    gate.set()
    assert run.stats.stopped == "closed" and run.stats.nodes == 1
    assert len(backend.calls) <= 3  # 0 plus at most the two that were running


def test_to_json_near_and_path():
    near = QueryResult(
        node=4,
        hop=2,
        distance_m=6.00004,
        position=(1.0, 2.0, 0.5),
        answer="yes",
        found=True,
        backend="fake",
        model="m",
        details={"width": np.float32(1.5), "arr": np.arange(2)},
    )
    j = near.to_json()
    assert {
        k: j[k] for k in ("node", "hop", "distance_m", "position", "answer", "found", "backend", "model", "cached")
    } == {
        "node": 4,
        "hop": 2,
        "distance_m": 6.0,
        "position": [1.0, 2.0, 0.5],
        "answer": "yes",
        "found": True,
        "backend": "fake",
        "model": "m",
        "cached": False,
    }
    assert "step" not in j and "error" not in j
    assert j["details"] == {"width": 1.5, "arr": [0, 1]}
    json.dumps(j)
    path = QueryResult(4, 2, 6.0, None, "no", False, "fake", "m", step=2, route=1)
    pj = path.to_json()
    assert pj["step"] == 2 and pj["route"] == 1 and "hop" not in pj and pj["position"] is None


def test_path_results_carry_step_and_route():
    vs = [Visit(n, i, float(i), None, step=i, route=1) for i, n in enumerate([3, 4])]
    results = list(run_query(vs, Loader(), FakeBackend(), "q"))
    assert [(r.step, r.route) for r in results] == [(0, 1), (1, 1)]


def test_bad_concurrency_and_lookahead_are_named():
    with pytest.raises(InputError, match="^`concurrency` must be at least 1, got 0$") as err:
        run_query(visits([0]), Loader(), FakeBackend(), "q", concurrency=0)
    assert err.value.param == "concurrency"
    with pytest.raises(InputError, match=r"^`lookahead` must be at least the concurrency \(4\), got 3$") as err:
        run_query(visits([0]), Loader(), FakeBackend(), "q", concurrency=4, lookahead=3)
    assert err.value.param == "lookahead"


def test_empty_visits():
    run = run_query([], Loader(), FakeBackend(), "q")
    assert list(run) == [] and run.stats.nodes == 0


def test_no_calls_for_nodes_after_a_failed_one():
    # concurrency 2: node 0 is held while node 1 fails; the free worker must not go on to 2, 3, ...
    gate = threading.Event()
    backend = FakeBackend(fail={1}, gates={0: gate})

    def open_gate_after_failure():
        backend.started[1].wait(WAIT)
        deadline = time.monotonic() + WAIT
        while 1 not in backend.finished and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(0.1)  # let the failing worker record the failure and move on
        gate.set()

    helper = threading.Thread(target=open_gate_after_failure)
    helper.start()
    loader = Loader()
    run = run_query(visits(range(20)), loader, backend, "q", concurrency=2)
    got = []
    try:
        with pytest.raises(LMMError):
            for r in run:
                got.append(r.node)
    finally:
        gate.set()
        helper.join(WAIT)
    assert got == [0]
    assert sorted(backend.calls) == [0, 1]
    assert sorted(loader.loaded) == [0, 1]  # later snapshots were not even read


class GatedLoader(Loader):
    def __init__(self, gates):
        super().__init__()
        self.gates = gates

    def __call__(self, node):
        gate = self.gates.get(node)
        if gate is not None and not gate.wait(WAIT):
            raise AssertionError(f"loader gate for node {node} never opened")
        return super().__call__(node)


def test_no_call_starts_after_stop_even_if_the_snapshot_was_loading():
    load_gate = threading.Event()
    backend = FakeBackend(found={0})
    loader = GatedLoader({1: load_gate})
    run = run_query(visits(range(5)), loader, backend, "q", concurrency=2, stop_on_found=True)
    try:
        assert [r.node for r in run] == [0]
    finally:
        load_gate.set()  # node 1's snapshot arrives after the run has stopped
    assert not backend.started[1].wait(0.2)
    assert 1 not in backend.calls  # (the other worker may have gone on to node 2 before the stop)
    settled(run, backend)


def test_real_answer_cache(tmp_path):
    from datagraph_cli.ask.cache import AnswerCache

    with AnswerCache(tmp_path / "answers.sqlite") as cache:
        first = FakeBackend()
        list(run_query(visits(range(6)), Loader(), first, "q", cache=cache, concurrency=3))
        second = FakeBackend()
        run = run_query(visits(range(6)), Loader(), second, "q", cache=cache, concurrency=3)
        results = list(run)
    assert sorted(first.calls) == list(range(6)) and second.calls == []
    assert all(r.cached for r in results) and run.stats.cache_hits == 6
    assert results[4].answer == "answer 4 to q"


def test_visits_drawn_lazily_count_in_stats_even_after_an_early_stop():
    drawn = []

    def lazy():
        for v in visits(range(6)):
            drawn.append(v.node)
            yield v

    backend = FakeBackend(found={2})
    run = run_query(lazy(), Loader(), backend, "q?", concurrency=2, stop_on_found=True, lookahead=2)
    got = [r.node for r in run]
    assert got == [0, 1, 2] and run.stats.stopped == "found"
    assert run.stats.total == 6 and run.stats.remaining == 3  # the undrawn visits still counted
    assert drawn == list(range(6))


class PreparingFake(FakeBackend):
    """A PreparingBackend: its payload names the node and the thread that made it."""

    image_size = 64

    def __init__(self, fail_prepare=(), **kw):
        super().__init__(**kw)
        self.fail_prepare = set(fail_prepare)
        self.prepared_in: dict[int, str] = {}
        self.got: dict[int, object] = {}

    def payload_key(self, snapshot):
        return f"payload-{snapshot.content_hash}"

    def prepare(self, snapshot):
        if snapshot.node_id in self.fail_prepare:
            raise LMMError(f"the renderer returned no views for node {snapshot.node_id}")
        with self.lock:
            self.prepared_in[snapshot.node_id] = threading.current_thread().name
        return Prepared(f"payload of {snapshot.node_id}", [("top", 1, 1, b"\x89PNG")])

    def answer(self, snapshot, question, prepared=None):
        with self.lock:
            self.got[snapshot.node_id] = prepared
        return super().answer(snapshot, question)


def test_a_preparing_backend_gets_each_payload_made_on_the_prepare_threads():
    backend = PreparingFake()
    assert isinstance(backend, PreparingBackend)
    run = run_query(visits(range(8)), Loader(), backend, "q", concurrency=3, prepare_workers=2)
    assert [r.node for r in run] == list(range(8))
    assert {n: p.summary for n, p in backend.got.items()} == {n: f"payload of {n}" for n in range(8)}
    assert set(backend.prepared_in.values()) <= {"datagraph-prepare_0", "datagraph-prepare_1"}
    assert all(t.startswith("datagraph-query") for t in backend.threads)  # the calls only wait on the model


def test_payloads_given_to_the_run_replace_the_backends_own():
    backend = PreparingFake()
    made = []

    def payloads(snapshot):
        made.append(snapshot.node_id)
        return Prepared(f"cached payload of {snapshot.node_id}", [("top", 1, 1, b"\x89PNG")])

    results = list(run_query(visits(range(4)), Loader(), backend, "q", payloads=payloads))
    assert [r.node for r in results] == list(range(4)) and sorted(made) == list(range(4))
    assert backend.prepared_in == {}  # the backend's prepare was never called
    assert backend.got[2].summary == "cached payload of 2"


def test_a_backend_that_does_not_prepare_is_asked_without_a_payload():
    backend = FakeBackend()  # answer(snapshot, question) only: a payload argument would be a TypeError
    assert not isinstance(backend, PreparingBackend)
    made = []
    results = list(run_query(visits(range(3)), Loader(), backend, "q", payloads=made.append))
    assert [r.found for r in results] == [False] * 3 and sorted(backend.calls) == [0, 1, 2]
    assert made == []  # payloads are for a preparing backend only


def test_a_failed_payload_stops_the_run_after_the_results_before_it():
    backend = PreparingFake(fail_prepare={3})
    run = run_query(visits(range(10)), Loader(), backend, "q", concurrency=1)
    got = []
    with pytest.raises(LMMError, match="no views for node 3"):
        for r in run:
            got.append(r.node)
    assert got == [0, 1, 2] and run.stats.stopped == "error"
    assert 3 not in backend.calls


@pytest.mark.slow  # the sample store's build
def test_query_arguments_are_refused_in_library_words(sample_store):
    from datagraph_cli import load_store
    from datagraph_cli.ask.queries import Asking, query_near, query_path

    store = load_store(sample_store)
    asking = Asking(backend=FakeBackend())
    cases = [
        (lambda: query_path(store, "q?", asking, path=[0, 1], source=0), "`path` lists the route itself", "path"),
        (lambda: query_path(store, "q?", asking, source=0), "give the route as `path`", None),
        (lambda: query_near(store, "q?", asking), "give exactly one of `node` (an id) or `near`", None),
        (lambda: query_near(store, "q?", asking, node=0, near=[0.0, 0.0]), "give exactly one of `node`", None),
        (lambda: query_near(store, "  ", asking, node=0), "the question is empty", None),
    ]
    for call, message, param in cases:
        with pytest.raises(InputError) as err:
            call()
        assert str(err.value).startswith(message) and err.value.param == param
        assert "--" not in str(err.value)


def test_a_store_replaced_under_the_run_stops_it_after_the_results_before():
    from datagraph_cli.graph.store import StoreChangedError

    class Replaced(Loader):
        def __call__(self, node):
            if node >= 3:
                raise StoreChangedError("STORE was replaced while it was being read")
            return super().__call__(node)

    backend = FakeBackend()
    run = run_query(visits(range(8)), Replaced(), backend, "q", concurrency=2)
    got = []
    with pytest.raises(StoreChangedError, match="replaced.*at node 3.*run the query again"):
        for r in run:
            got.append(r)
    assert [r.node for r in got] == [0, 1, 2] and all(r.error is None for r in got)
    assert run.stats.stopped == "error"


def test_a_cache_that_cannot_store_an_answer_stops_the_run_after_yielding_it():
    class FullCache(DictCache):
        def put(self, key, answer):
            if key[0] == "sha-2":
                raise StoreError("answer cache X: database or disk is full (an I/O error)")
            super().put(key, answer)

    backend = FakeBackend()
    run = run_query(visits(range(6)), Loader(), backend, "q", cache=FullCache(), concurrency=1)
    got = []
    with pytest.raises(StoreError, match="disk is full"):
        for r in run:
            got.append(r.node)
    assert got == [0, 1, 2]  # node 2's answer was received: it is yielded before the error
    assert 5 not in backend.calls
