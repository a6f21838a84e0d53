"""The query API: the paper's Algorithm 1 (query-near) and Algorithm 2 (query-path) over a store.

Glue only: traversal order comes from ``traverse``, asking from ``query`` (concurrency, order, early
stop), answers from an ``lmm`` backend, caching from ``cache``. The CLI prints what these return::

    from datagraph_cli import load_store
    from datagraph_cli.ask.queries import query_near
    store = load_store("building.datagraph")
    run, plan = query_near(store, "is there a person lying on the floor?", node=0, stop_on_found=True)
    for result in run:
        print(result.node, result.found, result.answer)
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from datagraph_cli.ask.cache import AnswerCache
from datagraph_cli.ask.engine import QueryResult, QueryRun, run_query
from datagraph_cli.errors import InputError
from datagraph_cli.graph.store import Store
from datagraph_cli.graph.traverse import (
    NearPlan,
    check_near_options,
    check_node,
    check_path,
    k_routes,
    nearest_node,
    plan_near,
    route_visits,
    shortest_path,
)
from datagraph_cli.types import NodeSnapshot, Visit

CACHE_FILE = "cache.sqlite"


@dataclass
class PathPlan:
    """The routes a path query asks along (one for --path / --from --to, K for --routes)."""

    routes: list[list[int]]
    lengths_m: list[float]
    requested: int = 1
    exhausted: bool = False


@dataclass
class Asking:
    """How to ask: the backend, the cache, parallel calls, and where to keep the images sent.

    ``payload_workers``: processes that make LMM payloads (openai backend) beside the query's own
    threads when the store's payloads are not cached yet; None: one per CPU core but one, and none
    at concurrency 1 (see ``_PayloadWorkers``). ``close()`` stops them (they stop at exit anyway)."""

    backend: Any
    cache: AnswerCache | None = None
    concurrency: int = 4
    save_views: Path | None = None
    image_size: int = 512
    on_result: Callable[[QueryResult], None] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    payload_workers: int | None = None
    _workers: dict[str, _PayloadWorkers] = field(default_factory=dict, init=False, repr=False)

    def close(self) -> None:
        """Stop the payload worker processes (if any were started)."""
        for workers in self._workers.values():
            workers.close()
        self._workers.clear()


def open_cache(store: Store, enabled: bool = True) -> AnswerCache | None:
    """The store's answer cache (``STORE/cache.sqlite``), or None when disabled."""
    return AnswerCache(store.root / CACHE_FILE) if enabled else None


def _loader(store: Store, asking: Asking) -> Callable[[int], NodeSnapshot]:
    """Snapshot loading; with --save-views and a backend that sends no images of its own (builtin),
    the views are rendered here. A backend that prepares images saves those (``_SavingViews``)."""
    if asking.save_views is None or _prepares(asking.backend):
        return store.snapshot
    folder = _views_folder(asking)

    def load(node_id: int) -> NodeSnapshot:
        from datagraph_cli.render.views import render_node_views

        snap = store.snapshot(node_id)
        for name, img in render_node_views(snap.points, snap.position, snap.orientation, size=asking.image_size):
            img.save(folder / f"node{node_id:05d}_{name}.png")
        return snap

    return load


def _prepares(backend: Any) -> bool:
    return callable(getattr(backend, "prepare", None))


def _views_folder(asking: Asking) -> Path:
    folder = Path(asking.save_views)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


class _SavingViews:
    """A preparing backend whose prepared PNGs are also written to --save-views: exactly the bytes sent."""

    def __init__(self, backend: Any, folder: Path) -> None:
        self._backend, self._folder = backend, folder

    def __getattr__(self, name: str) -> Any:
        return getattr(self._backend, name)

    def prepare(self, snapshot: NodeSnapshot) -> Any:
        prepared = self._backend.prepare(snapshot)
        for name, _w, _h, png in prepared.views:
            (self._folder / f"node{snapshot.node_id:05d}_{name}.png").write_bytes(png)
        return prepared


def _backend(asking: Asking, store: Store) -> Any:
    _share_payload_cache(asking)
    _share_payload_workers(asking, store)
    if asking.save_views is not None and _prepares(asking.backend):
        return _SavingViews(asking.backend, _views_folder(asking))
    return asking.backend


def _share_payload_workers(asking: Asking, store: Store) -> None:
    """Let a backend that caches payloads (OpenAIBackend) have its misses made by worker processes."""
    backend, count = asking.backend, _payload_worker_count(asking)
    if count == 0 or not hasattr(backend, "payload_maker") or getattr(backend, "payload_cache", None) is None:
        return
    root = str(store.root)
    if root not in asking._workers:
        asking._workers[root] = _PayloadWorkers(root, count, int(backend.image_size))
    backend.payload_maker = asking._workers[root].make


def _payload_worker_count(asking: Asking) -> int:
    if asking.payload_workers is not None:
        return max(0, int(asking.payload_workers))
    if asking.concurrency <= 1:
        return 0  # one call at a time: the query's own thread makes payloads faster than they are asked for
    return max(0, (os.cpu_count() or 1) - 1)


class _PayloadWorkers:
    """Payloads from worker processes beside the query's own prepare threads, on a cold store
    (``make`` is the backend's ``payload_maker``: OpenAIBackend.prepare asks it on a cache miss).

    Payloads (analyst summary, renders, PNG) are small numpy calls under the GIL: the query's prepare
    threads make ~12 a second on any number of cores, fewer than a high --concurrency asks for, and
    they hold back the threads that talk to the model. On the second payload not in the cache (the
    first node's, which the first answer waits on, keeps the CPU to itself) this spawns ``count``
    processes (spawn: safe beside threads). While they start (~0.4 s: interpreter and imports, on an
    otherwise idle core) the threads carry on alone. Then a prepare thread hands its node to a free
    worker and waits (GIL released) while the others go on in-thread: the capacities add up. A
    worker's payload is ``_payload_job``'s, the same bytes as the thread's (same code, same node
    content, cached under the same key); if a worker fails or the pool breaks, the node is made in
    the thread, which raises its errors.
    """

    def __init__(self, root: str, count: int, image_size: int) -> None:
        self._root, self._count, self._image_size = root, count, image_size
        self._lock = threading.Lock()
        self._pool: Any = None
        self._ready: Any = None  # a future done once a worker has started
        self._busy = 0
        self._misses = 0  # payloads asked for before the workers started
        self._broken = False
        self.made = 0  # payloads the workers made

    def make(self, snapshot: NodeSnapshot, key: str) -> bytes | None:
        """The node's payload bytes from a free worker, or None: make it in the calling thread
        (no worker up or free yet, a worker failed, or its key is not the caller's)."""
        job = self._submit(snapshot.node_id)
        if job is None:
            return None
        try:
            _node, made_key, blob, _error = job.result()  # an error: made_key None
        except Exception:  # noqa: BLE001 - a broken pool or a worker's failure: the thread makes it
            self._broken = True
            return None
        finally:
            with self._lock:
                self._busy -= 1
        if made_key != key:
            return None
        with self._lock:
            self.made += 1
        return blob

    def _submit(self, node_id: int) -> Any:
        """A worker's future for this node, or None: make it in this thread."""
        with self._lock:
            if self._broken:
                return None
            if self._pool is None:
                self._misses += 1
                if self._misses >= 2:  # not on the first: a process starting beside it slows the first answer
                    try:
                        self._start()
                    except Exception:  # noqa: BLE001 - no processes here (limits, platform): threads only
                        self._broken = True
                return None
            if not self._ready.done() or self._busy >= self._count:
                return None
            self._busy += 1
        try:
            return self._pool.submit(_payload_job, self._root, node_id, self._image_size)
        except Exception:  # noqa: BLE001 - the pool is shut down or broken
            with self._lock:
                self._busy -= 1
                self._broken = True
            return None

    def start(self, wait: float | None = None) -> None:
        """Start the workers now rather than on the first miss; ``wait`` seconds for one to be up."""
        with self._lock:
            if self._pool is None and not self._broken:
                self._start()  # raises here: the caller asked for workers explicitly
            ready = self._ready
        if wait is not None and ready is not None:
            ready.result(timeout=wait)

    def _start(self) -> None:
        import atexit
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self._pool = ProcessPoolExecutor(
            max_workers=self._count,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_payload_worker_init,
            initargs=(self._root,),
        )
        self._ready = self._pool.submit(int, 0)  # done once a worker is up (its initializer has run)
        atexit.register(self.close)  # the CLI leaves through os._exit: workers must not outlive it

    def close(self) -> None:
        """Stop the workers now (a payload being made is dropped; nothing is half-written)."""
        with self._lock:
            pool, self._pool, self._broken = self._pool, None, True
        if pool is None:
            return
        procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown forgets them
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.kill()  # ProcessPoolExecutor has no public terminate before Python 3.14


def _share_payload_cache(asking: Asking) -> None:
    """Let a backend that prepares payloads (OpenAIBackend) keep them in the store's cache file."""
    if (
        asking.cache is not None
        and hasattr(asking.backend, "payload_cache")
        and asking.backend.payload_cache is None
        and hasattr(asking.cache, "get_payload")
    ):
        asking.backend.payload_cache = asking.cache


def start_node(store: Store, node: int | None, near: list[float] | None) -> int:
    """--node ID, or the node nearest to --near X,Y[,Z]; exactly one must be given."""
    if (node is None) == (near is None):
        raise InputError("give exactly one of --node ID or --near X,Y[,Z] as the starting place")
    if node is not None:
        if type(node) is int and node in store.nodes:
            return node  # a known id: no graph needed (query_near asks it before the search)
        return check_node(store.graph, node)  # the error names the ids that exist
    return nearest_node(store.graph, near)[0]


class LazyNearPlan:
    """``plan_near``'s result (same attributes as ``NearPlan``), computed when first needed.

    ``query_near`` asks its start node before the graph search runs: the start is always visit 0,
    and the search (with networkx's ~0.1 s import) then overlaps the first model call.
    """

    def __init__(self, store: Store, start: int, **options: Any) -> None:
        self.start = start
        self._store, self._options = store, options
        self._plan: NearPlan | None = None

    def plan(self) -> NearPlan:
        if self._plan is None:
            self._plan = plan_near(self._store.graph, self.start, **self._options)
        return self._plan

    def __getattr__(self, name: str) -> Any:  # order, visits, reachable, unreachable, limited
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.plan(), name)

    def visits_iter(self) -> Any:
        """The visits, the start first without waiting for the search."""
        rec = self._store.nodes[self.start]
        x, y, z = (float(v) for v in list(rec.position)[:3])
        yield Visit(self.start, 0, 0.0, (x, y, z))
        yield from self.plan().visits[1:]


def query_near(
    store: Store,
    question: str,
    asking: Asking,
    *,
    node: int | None = None,
    near: list[float] | None = None,
    order: Literal["hops", "metric"] = "hops",
    max_nodes: int | None = None,
    max_hops: int | None = None,
    radius: float | None = None,
    stop_on_found: bool = False,
) -> tuple[QueryRun, LazyNearPlan]:
    """Algorithm 1: ask every node outward from the start, nearest first (see ``traverse.plan_near``).

    The plan is a ``LazyNearPlan``: the start node is asked at once and the search runs while the
    model answers it; reading any of the plan's attributes (other than ``start``) runs it then."""
    _check_question(question)
    check_near_options(order, max_nodes, max_hops, radius)
    start = start_node(store, node, near)
    plan = LazyNearPlan(store, start, order=order, max_nodes=max_nodes, max_hops=max_hops, radius=radius)
    run = run_query(
        plan.visits_iter(),
        _loader(store, asking),
        _backend(asking, store),
        question,
        cache=asking.cache,
        concurrency=asking.concurrency,
        stop_on_found=stop_on_found,
        on_result=asking.on_result,
    )
    return run, plan


def query_path(
    store: Store,
    question: str,
    asking: Asking,
    *,
    path: list[int] | None = None,
    source: int | None = None,
    target: int | None = None,
    routes: int = 1,
    stop_on_found: bool = False,
) -> tuple[QueryRun, PathPlan]:
    """Algorithm 2: ask every node along a path in order; with ``routes`` > 1, along the K shortest routes."""
    _check_question(question)
    g = store.graph
    if path is not None:
        if source is not None or target is not None or routes != 1:
            raise InputError("--path lists the route itself: do not combine it with --from/--to/--routes")
        visits = check_path(g, path)
        plan = PathPlan([list(path)], [visits[-1].distance_m])
    else:
        if source is None or target is None:
            raise InputError("give the route as --path 3,4,9 or as --from A --to B")
        if routes > 1:
            found = k_routes(g, source, target, routes)
            plan = PathPlan([list(r) for r in found], list(found.lengths_m), routes, found.exhausted)
        else:
            r = shortest_path(g, source, target)
            plan = PathPlan([r], [check_path(g, r)[-1].distance_m])
        visits = route_visits(g, plan.routes) if len(plan.routes) > 1 else check_path(g, plan.routes[0])
    run = run_query(
        visits,
        _loader(store, asking),
        _backend(asking, store),
        question,
        cache=asking.cache,
        concurrency=asking.concurrency,
        stop_on_found=stop_on_found,
        on_result=asking.on_result,
    )
    return run, plan


def route_verdicts(plan: PathPlan, results: list[QueryResult]) -> list[dict[str, Any]]:
    """Per route: the nodes where the answer was yes, and a verdict (found / not found / unknown)."""
    out = []
    for i, (route, length) in enumerate(zip(plan.routes, plan.lengths_m)):
        rows = [r for r in results if (r.route if r.route is not None else 0) == i]
        yes = sorted({r.node for r in rows if r.found is True})
        asked = len(rows)
        if yes:
            verdict = "found"
        elif asked == len(route) and all(r.found is False for r in rows):
            verdict = "not found"
        else:
            verdict = "unknown"
        out.append(
            {
                "route": i,
                "nodes": route,
                "length_m": round(length, 2),
                "asked": asked,
                "found_at": yes,
                "verdict": verdict,
            }
        )
    return out


def _check_question(question: str) -> None:
    if not question or not question.strip():
        raise InputError("the question is empty; ask something, e.g. 'is there a person lying on the floor?'")


# --------------------------------------------------------------------------------------------------
# Payloads ahead of time (`datagraph prepare`)


@dataclass
class PrepareResult:
    """What ``prepare_store`` did: node payloads made, found already cached, failed (node -> reason)."""

    nodes: int
    prepared: int
    cached: int
    failed: dict[int, str]
    bytes: int
    workers: int
    elapsed_s: float

    def to_json(self) -> dict[str, Any]:
        return {
            "nodes": self.nodes,
            "prepared": self.prepared,
            "cached": self.cached,
            "failed": len(self.failed),
            "failures": {str(k): v for k, v in sorted(self.failed.items())},
            "payload_bytes": self.bytes,
            "workers": self.workers,
            "elapsed_s": round(self.elapsed_s, 3),
        }


_job_stores: dict[str, Store] = {}  # per worker process: the store, loaded once


def _payload_worker_init(root: str) -> None:
    """A payload worker's start: it exits with its parent (however the parent ends: a killed query
    must not leave workers behind), then the payload code is imported and the store loaded."""
    import multiprocessing

    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=_exit_with, args=(parent.sentinel,), name="datagraph-parent-watch", daemon=True).start()
    from datagraph_cli.render import views as render  # noqa: F401 - imported now, not in the first job

    try:
        _job_store(root)
    except Exception:  # noqa: BLE001 - the job reports it (and the query's thread makes the node)
        pass


def _job_store(root: str) -> Store:
    """This worker process's store, loaded once."""
    from datagraph_cli.graph.store import load_store

    if root not in _job_stores:
        _job_stores[root] = load_store(root)
    return _job_stores[root]


def _exit_with(sentinel: int) -> None:
    from multiprocessing.connection import wait

    wait([sentinel])  # ready once the parent process has ended
    os._exit(0)


def _payload_job(root: str, node_id: int, image_size: int) -> tuple[int, str | None, bytes | None, str | None]:
    """One node's payload in a worker process: (node, cache key, payload bytes, error)."""
    from datagraph_cli.backends.openai import make_payload, payload_key
    from datagraph_cli.blas import single_thread as _blas_single_thread
    from datagraph_cli.errors import DatagraphError

    try:
        snap = _job_store(root).snapshot(node_id)
        with _blas_single_thread():
            prepared = make_payload(snap, image_size)
    except DatagraphError as exc:
        return node_id, None, None, str(exc)
    return node_id, payload_key(snap.content_hash, image_size), prepared.to_bytes(), None


def prepare_store(
    store: Store,
    *,
    image_size: int = 512,
    workers: int | None = None,
    cache: AnswerCache | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> PrepareResult:
    """Render every node's LMM payload (geometry summary + PNG views, as ``lmm.OpenAIBackend`` sends
    them) into the store's cache, so the first question on the store waits only on the model.

    Question- and model-independent; nodes already cached are skipped. ``workers`` processes (default:
    one per CPU core) share the CPU work; the cache is written by this process only. A node that
    cannot be read is reported in ``failed`` and the others are still prepared; what was prepared
    before an interrupt stays cached. ``on_progress(done, total)`` after each node.
    """
    import multiprocessing
    import os
    import time
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from datagraph_cli.backends.openai import check_image_size, payload_key
    from datagraph_cli.errors import StoreError
    from datagraph_cli.graph.store import sha256_file

    image_size = check_image_size(image_size)
    if cache is None:
        with open_cache(store, True) as own:
            return prepare_store(store, image_size=image_size, workers=workers, cache=own, on_progress=on_progress)
    t0 = time.monotonic()
    ids = sorted(store.nodes)
    failed: dict[int, str] = {}
    todo, cached = [], 0
    for n in ids:
        try:
            path = store.node_path(n)
            digest = sha256_file(path)  # the snapshot's content hash, without parsing the PLY
        except (OSError, StoreError) as exc:
            failed[n] = (
                str(exc) if isinstance(exc, StoreError) else f"node {n}: cannot read {path.name}: {exc.strerror or exc}"
            )
            continue
        if cache.get_payload(payload_key(digest, image_size)) is not None:
            cached += 1
        else:
            todo.append(n)
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    done = cached + len(failed)
    made = size = 0

    def take(result: tuple[int, str | None, bytes | None, str | None]) -> None:
        nonlocal done, made, size
        node_id, key, blob, error = result
        if error is not None:
            failed[node_id] = error
        else:
            cache.put_payload(key, blob)
            made += 1
            size += len(blob)
        done += 1
        if on_progress:
            on_progress(done, len(ids))

    root = str(store.root)
    if workers == 1:
        for n in todo:
            take(_payload_job(root, n, image_size))
    else:
        # spawn, not fork: the parent may run threads (progress display). The query's payload workers'
        # start: each loads the store once, and exits with this process if it is killed.
        with ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_payload_worker_init,
            initargs=(root,),
        ) as pool:
            futures = [pool.submit(_payload_job, root, n, image_size) for n in todo]
            try:
                for fut in as_completed(futures):
                    take(fut.result())
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
    return PrepareResult(
        nodes=len(ids),
        prepared=made,
        cached=cached,
        failed=failed,
        bytes=size,
        workers=workers,
        elapsed_s=time.monotonic() - t0,
    )
