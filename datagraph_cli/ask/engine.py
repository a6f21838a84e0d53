"""Put one question to a backend node by node, in traversal order, a few nodes at a time.

``run_query`` walks a list of visits (from ``traverse``). For each node a worker thread loads the
snapshot, looks the answer up in the cache, and otherwise asks the backend. Up to ``concurrency``
nodes are worked on at once, at most ``lookahead`` nodes ahead of the one being reported, and the
results come out strictly in traversal order, each as soon as it and every node before it are done.

* An unreadable node (``load_snapshot`` raises StoreError) gives a result with ``error`` set and
  ``found=None``; the traversal goes on.
* A store replaced under the run (``load_snapshot`` raises ``StoreChangedError``: the graph being
  walked no longer matches the clouds on disk) stops the run: the results before that node are
  yielded, then a StoreChangedError saying to run the query again is raised.
* A backend failure (LMMError), and any other failure of a worker (a cache that cannot be read),
  stops the run: the results before the failing node are yielded first, then the error is raised;
  nothing new is submitted and pending work is cancelled.
* A cache that cannot store an answer (disk full, I/O error: StoreError from ``put``) stops the run
  too, but after the answer in hand is yielded: an answer received is never dropped.
* ``stop_on_found``: the run ends after the first result (in traversal order) with ``found`` True.
  Nothing new is submitted, pending work is cancelled; calls already running for later nodes are
  waited for and their answers cached (a call is paid for: the next run of the query finds it), but
  not yielded (they are counted in ``stats.discarded``).
* The same node visited twice (a path that comes back) is asked once; the repeat reuses the answer.

A ``PreparingBackend`` (``backends.base``; the openai backend: geometry summary, renders, PNG
encoding) gets a two-stage pipeline that keeps this CPU work off the critical path: a small pool of
``prepare_workers`` threads (default: min(concurrency, CPU cores)) loads, looks up and makes each
node's payload in traversal order up to ``lookahead`` nodes ahead, while ``concurrency`` threads only
wait on the model (``answer(snapshot, question, prepared)``). The first node is prepared first, the
next node's payload is ready when a call slot frees up, and C threads never fight over the GIL and
the cores with CPU work. The payload comes from ``payloads(snapshot)`` when the caller gives one (the
ask half's cache and worker processes), else from ``backend.prepare``. During a run numpy's BLAS is
held to one thread (threadpoolctl): several threads each starting its own BLAS thread pool on a
small machine slow the preparation down.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Generator, Iterable, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from datagraph_cli.backends.base import Backend, Prepared, PreparingBackend
from datagraph_cli.blas import single_thread as _blas_single_thread
from datagraph_cli.errors import InputError, StoreError
from datagraph_cli.graph.store import StoreChangedError
from datagraph_cli.types import Answer, Detection, NodeSnapshot, Visit


class Cache(Protocol):
    """What run_query needs from a cache (``cache.AnswerCache``). Calls are serialised under a lock.

    ``key(content_hash, question, backend, model, prompt_version)`` makes the key that ``get`` and
    ``put`` take (``cache.cache_key`` for the AnswerCache).
    """

    def key(self, content_hash: str, question: str, backend: str, model: str, prompt_version: str) -> Any: ...
    def get(self, key: Any) -> Answer | None: ...
    def put(self, key: Any, answer: Answer) -> None: ...


@dataclass(slots=True)
class QueryResult:
    """The answer for one visited node (or the error that kept it from being asked)."""

    node: int
    hop: int | None
    distance_m: float
    position: tuple[float, float, float] | None
    answer: str
    found: bool | None
    backend: str
    model: str
    cached: bool = False
    error: str | None = None
    elapsed_s: float = 0.0
    details: dict[str, Any] = field(default_factory=dict)
    step: int | None = None
    route: int | None = None
    repeat: bool = False  # the node was already asked earlier in this run; same answer reused
    detections: list[Detection] = field(default_factory=list)  # what the answer found, with positions

    def to_json(self) -> dict[str, Any]:
        """The JSON-lines object: ``hop`` for near queries, ``step`` and ``route`` for paths, neither
        for a query over every node; ``detections`` always (a list, empty when nothing was found)."""
        out: dict[str, Any] = {"node": self.node}
        if self.step is not None:
            out["step"] = self.step
            out["route"] = self.route
        elif self.hop is not None:
            out["hop"] = self.hop
        out["distance_m"] = round(self.distance_m, 3)
        out["position"] = None if self.position is None else [round(float(c), 3) for c in self.position]
        out.update(
            answer=self.answer,
            found=self.found,
            backend=self.backend,
            model=self.model,
            cached=self.cached,
            elapsed_s=round(self.elapsed_s, 3),
            detections=[d.to_json() for d in self.detections],
        )
        if self.repeat:
            out["repeat"] = True
        if self.error is not None:
            out["error"] = self.error
        if self.details:
            out["details"] = _jsonable(self.details)
        return out


@dataclass(slots=True)
class QueryStats:
    """Counts for one run, complete once iteration has ended.

    nodes: results yielded; found: of those with found True; errors: of those with error set;
    calls: backend calls started (including discarded ones); cache_hits: answers taken from the cache;
    repeats: visits that reused an earlier visit's answer; discarded: calls or cache look-ups whose
    result was never yielded (stop_on_found or an error ended the run first);
    remaining: visits never reported; stopped: "found", "interrupted", "error", "closed" or None when all were asked.
    """

    total: int = 0
    nodes: int = 0
    found: int = 0
    errors: int = 0
    calls: int = 0
    cache_hits: int = 0
    repeats: int = 0
    discarded: int = 0
    remaining: int = 0
    stopped: str | None = None
    elapsed_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "total": self.total,
            "nodes": self.nodes,
            "found": self.found,
            "errors": self.errors,
            "calls": self.calls,
            "cache_hits": self.cache_hits,
            "repeats": self.repeats,
            "discarded": self.discarded,
            "remaining": self.remaining,
            "stopped": self.stopped,
            "elapsed_s": round(self.elapsed_s, 3),
        }


@dataclass(slots=True)
class _Outcome:
    """What a worker hands back for one node."""

    answer: Answer | None
    cached: bool
    error: str | None
    elapsed_s: float
    fatal: BaseException | None = None  # raised once this node's result is yielded (the cache failed)


_SKIPPED = _Outcome(None, False, "skipped: the run had already stopped", 0.0)


@dataclass(slots=True)
class _Ready:
    """What the prepare stage hands the call stage for one node."""

    t0: float
    snap: NodeSnapshot | None = None
    key: Any = None
    done: _Outcome | None = None  # decided without a call (cache hit, unreadable node, skipped)
    prepared: Prepared | None = None


class QueryRun:
    """An iterator of QueryResult in traversal order; ``.stats`` holds the counts.

    Use it in a for loop; if you stop early, call ``close()`` (or use ``with``) so pending work is
    cancelled at once.
    """

    def __init__(
        self,
        visits: Iterable[Visit],
        load_snapshot: Callable[[int], NodeSnapshot],
        backend: Backend,
        question: str,
        *,
        cache: Cache | None = None,
        concurrency: int = 4,
        stop_on_found: bool = False,
        on_result: Callable[[QueryResult], None] | None = None,
        lookahead: int | None = None,
        prepare_workers: int | None = None,
        payloads: Callable[[NodeSnapshot], Prepared] | None = None,
        node_details: Mapping[int, Mapping[str, Any]] | None = None,
    ) -> None:
        if concurrency < 1:
            raise InputError(f"`concurrency` must be at least 1, got {concurrency}", param="concurrency")
        lookahead = 2 * concurrency if lookahead is None else lookahead
        if lookahead < concurrency:
            raise InputError(
                f"`lookahead` must be at least the concurrency ({concurrency}), got {lookahead}", param="lookahead"
            )
        # A list is counted now; another iterable is drawn from as the run goes.
        self._visits = visits
        self.load_snapshot = load_snapshot
        self.backend = backend
        self.question = question
        self.cache = cache
        self.concurrency = concurrency
        self.lookahead = lookahead
        self.stop_on_found = stop_on_found
        self.on_result = on_result
        self.node_details = node_details or {}  # per node, added to its result's details (e.g. degraded)
        # A preparing backend's payloads come from ``payloads`` when given, else from its ``prepare``.
        self._preparing = backend if isinstance(backend, PreparingBackend) else None
        self._payloads = None if self._preparing is None else payloads or self._preparing.prepare
        cores = os.cpu_count() or 1
        self.prepare_workers = max(1, prepare_workers or min(concurrency, cores))
        self.stats = QueryStats(total=len(visits) if isinstance(visits, (list, tuple)) else 0)
        self._lock = threading.Lock()  # guards stats counters touched by workers
        self._cache_lock = threading.Lock()  # the cache need not be thread-safe
        self._ended = False  # set when iteration ends: workers start nothing new
        self._fail_pos = float("inf")  # traversal position of the first failed backend call
        self._started: set[int] = set()  # nodes a worker began working on
        self._gen = self._run()

    # -- iterator protocol ------------------------------------------------------------------

    def __iter__(self) -> Iterator[QueryResult]:
        return self

    def __next__(self) -> QueryResult:
        return next(self._gen)

    def close(self) -> None:
        """Stop early: cancel pending work (calls already running finish in the background)."""
        self._gen.close()

    def __enter__(self) -> QueryRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the work for one node (runs in a worker thread) ----------------------------------------

    def _may_start(self, pos: int) -> bool:
        """False once the run has ended, or when a node earlier than ``pos`` already failed."""
        return not self._ended and pos <= self._fail_pos

    def _lookup(self, pos: int, node: int) -> tuple[NodeSnapshot | None, Any, _Outcome | None]:
        """Load the snapshot and look it up: (snapshot, cache key, outcome when already decided)."""
        t0 = time.monotonic()
        with self._lock:
            if not self._may_start(pos):
                return None, None, _SKIPPED
            self._started.add(node)
        try:
            snap = self.load_snapshot(node)
        except StoreChangedError:
            # Not a node error: every later node would be read from a different build.
            self._fail(pos)
            raise StoreChangedError(
                f"the store was replaced (rebuilt?) while the query was reading it, at node {node}: the "
                "answers before it are kept; run the query again on the new store"
            ) from None
        except StoreError as exc:
            return None, None, _Outcome(None, False, str(exc), time.monotonic() - t0)
        key = None
        if self.cache is not None and snap.content_hash:
            # No content hash, no key: an unhashed snapshot could change under the same id.
            b = self.backend
            # A backend that sends the node's camera keyframes keys them too (``answer_content``).
            content = b.answer_content(snap) if hasattr(b, "answer_content") else snap.content_hash
            key = self.cache.key(content, self.question, b.name, b.model, b.prompt_version)
            try:
                with self._cache_lock:
                    hit = self.cache.get(key)
            except BaseException:
                self._fail(pos)
                raise
            if hit is not None:
                with self._lock:
                    self.stats.cache_hits += 1
                return snap, key, _Outcome(hit, True, None, time.monotonic() - t0)
        return snap, key, None

    def _call(self, pos: int, snap: NodeSnapshot, key: Any, t0: float, prepared: Prepared | None = None) -> _Outcome:
        with self._lock:
            # Checked again: the run may have stopped while the snapshot was loading.
            if not self._may_start(pos):
                return _SKIPPED
            self.stats.calls += 1
        try:
            if self._preparing is not None:
                answer = self._preparing.answer(snap, self.question, prepared)
            else:
                answer = self.backend.answer(snap, self.question)
        except BaseException:
            self._fail(pos)
            raise
        fatal = None
        if self.cache is not None and key is not None:
            try:
                with self._cache_lock:
                    self.cache.put(key, answer)
            except StoreError as exc:  # the answer is yielded, then the run stops with the cache's error
                self._fail(pos)
                fatal = exc
        return _Outcome(answer, False, None, time.monotonic() - t0, fatal)

    def _fail(self, pos: int) -> None:
        """Record that the node at ``pos`` failed: no node after it starts."""
        with self._lock:
            self._fail_pos = min(self._fail_pos, pos)

    def _ask(self, pos: int, node: int) -> _Outcome:
        """One stage: load, look up, ask (backends that do not prepare)."""
        t0 = time.monotonic()
        snap, key, done = self._lookup(pos, node)
        if done is not None:
            return done
        assert snap is not None  # no outcome yet: the snapshot was loaded
        return self._call(pos, snap, key, t0)

    def _stage_prepare(self, pos: int, node: int, payloads: Callable[[NodeSnapshot], Prepared]) -> _Ready:
        """Stage 1 (prepare pool): load, look up and, on a miss, make the payload."""
        t0 = time.monotonic()
        snap, key, done = self._lookup(pos, node)
        if done is not None:
            return _Ready(t0, done=done)
        assert snap is not None  # no outcome yet: the snapshot was loaded
        with self._lock:
            if not self._may_start(pos):
                return _Ready(t0, done=_SKIPPED)
        try:
            prepared = payloads(snap)
        except BaseException:
            self._fail(pos)
            raise
        return _Ready(t0, snap, key, None, prepared)

    def _stage_call(self, pos: int, first: Future[_Ready]) -> _Outcome:
        """Stage 2 (call pool): wait for the node's payload, then ask."""
        ready = first.result()
        if ready.done is not None:
            return ready.done
        assert ready.snap is not None
        return self._call(pos, ready.snap, ready.key, ready.t0, ready.prepared)

    # -- the ordered loop (runs in the caller's thread) ---------------------------------------

    def _result(self, visit: Visit, out: _Outcome, repeat: bool) -> QueryResult:
        a = out.answer
        return QueryResult(
            node=visit.node,
            hop=visit.hop,
            distance_m=visit.distance_m,
            position=visit.position,
            answer=a.answer if a else "",
            found=a.found if a else None,
            backend=a.backend if a else self.backend.name,
            model=a.model if a else self.backend.model,
            cached=out.cached,
            error=out.error,
            elapsed_s=0.0 if repeat else out.elapsed_s,
            details={**(a.details if a else {}), **self.node_details.get(visit.node, {})},
            step=visit.step,
            route=visit.route,
            repeat=repeat,
            detections=list(a.detections) if a else [],
        )

    def _run(self) -> Generator[QueryResult, None, None]:
        t0 = time.monotonic()
        stats = self.stats
        pool = ThreadPoolExecutor(max_workers=self.concurrency, thread_name_prefix="datagraph-query")
        prep_pool = None
        payloads = self._payloads
        if payloads is not None:
            prep_pool = ThreadPoolExecutor(max_workers=self.prepare_workers, thread_name_prefix="datagraph-prepare")
        blas = _blas_single_thread()
        blas.__enter__()
        by_node: dict[int, Future[_Outcome]] = {}  # one future per node for the whole run
        window: deque[tuple[Visit, Future[_Outcome], bool]] = deque()
        upcoming = iter(self._visits)
        counted = isinstance(self._visits, (list, tuple))
        reported: set[int] = set()  # nodes whose outcome was yielded at least once

        pos = 0  # traversal position of the next visit to submit

        def fill() -> None:
            nonlocal pos
            while len(window) < self.lookahead and self._fail_pos == float("inf"):
                visit = next(upcoming, None)
                if visit is None:
                    return
                fut = by_node.get(visit.node)
                repeat = fut is not None
                if fut is None:
                    if prep_pool is None or payloads is None:
                        fut = pool.submit(self._ask, pos, visit.node)
                    else:
                        first = prep_pool.submit(self._stage_prepare, pos, visit.node, payloads)
                        fut = pool.submit(self._stage_call, pos, first)
                    by_node[visit.node] = fut
                window.append((visit, fut, repeat))
                pos += 1

        try:
            fill()
            while window:
                visit, fut, repeat = window.popleft()
                out = fut.result()  # waits for this node only; raises the worker's LMMError
                result = self._result(visit, out, repeat)
                reported.add(visit.node)
                stats.nodes += 1
                stats.repeats += repeat
                stats.found += result.found is True
                stats.errors += result.error is not None
                if self.on_result is not None:
                    self.on_result(result)
                yield result
                if out.fatal is not None and not repeat:
                    raise out.fatal
                if self.stop_on_found and result.found is True:
                    stats.stopped = "found"
                    break
                fill()
        except GeneratorExit:
            stats.stopped = "closed"
            raise
        except KeyboardInterrupt:  # Ctrl-C (and SIGTERM, which the CLI raises as it)
            stats.stopped = "interrupted"
            raise
        except BaseException:
            stats.stopped = "error"
            raise
        finally:
            with self._lock:
                self._ended = True  # workers not yet started return at once; no new calls begin
                stats.discarded = len(self._started - reported)
            for _, fut, _ in window:
                fut.cancel()
            if stats.stopped == "found":
                for _, fut, _ in window:  # the calls under way: cached as they return
                    if not fut.cancelled():
                        with contextlib.suppress(Exception):
                            fut.result()
            pool.shutdown(wait=False, cancel_futures=True)
            if prep_pool is not None:
                prep_pool.shutdown(wait=False, cancel_futures=True)
            blas.__exit__(None, None, None)
            if not counted:  # every planned visit counts, drawn or not (early stop, error)
                try:
                    stats.total = pos + sum(1 for _ in upcoming)
                except Exception:  # noqa: BLE001 - the plan itself failed; that error is on its way up
                    stats.total = pos
            stats.remaining = stats.total - stats.nodes
            stats.elapsed_s = time.monotonic() - t0


def run_query(
    visits: Iterable[Visit],
    load_snapshot: Callable[[int], NodeSnapshot],
    backend: Backend,
    question: str,
    **options: Any,
) -> QueryRun:
    """Ask ``question`` of each visited node; iterate the returned QueryRun for results in order.

    ``options`` are QueryRun's: cache, concurrency (4), stop_on_found, on_result, lookahead,
    prepare_workers, payloads, node_details (per node id, keys added to its results' details).
    ``load_snapshot(node_id) -> NodeSnapshot`` runs in the worker threads;
    ``backend.answer(snapshot, question) -> Answer`` too. ``on_result`` is called with each result
    just before it is yielded.
    After iteration, ``run.stats`` (QueryStats) has the counts. See the module docstring for the
    error and stop-on-found rules.
    """
    return QueryRun(visits, load_snapshot, backend, question, **options)


def _jsonable(value: Any) -> Any:
    """Make backend details JSON-safe (numpy scalars and arrays, tuples, sets, odd keys)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and value != value:
        return None
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)
