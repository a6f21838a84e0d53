"""Payloads for a preparing backend (the openai one): ahead of time, and beside a query.

A node's payload (``backends.payload.Prepared``: geometry summary and PNG views) is CPU work that
does not depend on the question or the model, so it is kept in the store's cache (``payloads``
table) under the backend's ``payload_key``:

* ``prepare_store`` (``datagraph prepare``) makes every node's payload ahead of time, in worker
  processes, so the first question on the store waits only on the model;
* during a query, ``StorePayloads`` gives the engine each node's payload: from the cache, else from
  a ``PayloadWorkers`` process when one is free, else made in the calling thread; what is made is
  cached, and with ``--save-views`` its PNGs are written out (exactly the bytes sent).

Worker processes are started with ``spawn`` (safe beside threads), load the store once, and exit
with their parent however it ends: a killed query or prepare leaves no process behind. When the
parent stops early (Ctrl-C, an error, a worker that died) it kills its workers at once rather than
waiting for their jobs: nothing they make is written but by the parent, so nothing is half-written.
Workers ignore SIGINT once started: a Ctrl-C at the terminal reaches the parent, which stops them.
"""

from __future__ import annotations

import atexit
import errno
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from datagraph_cli.ask.cache import CACHE_FILE, AnswerCache
from datagraph_cli.backends.base import PreparingBackend
from datagraph_cli.backends.payload import Prepared, check_image_size, make_payload, payload_key
from datagraph_cli.blas import single_thread as _blas_single_thread
from datagraph_cli.errors import DatagraphError, InputError, StoreError
from datagraph_cli.graph.store import Store, load_store, sha256_file
from datagraph_cli.types import NodeSnapshot

# --------------------------------------------------------------------------------------------------
# The worker processes' side

_T = TypeVar("_T")
_JobResult = tuple[int, str | None, bytes | None, str | None]  # (node, cache key, payload bytes, error)
_job_stores: dict[str, Store] = {}  # per worker process: the store, loaded once


def _payload_worker_init(root: str) -> None:
    """A payload worker's start: it exits with its parent (however the parent ends: a killed query
    must not leave workers behind), then the payload code is imported and the store loaded."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops its workers
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # born blocked (_ctrl_c_held): now ignored
    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=_exit_with, args=(parent.sentinel,), name="datagraph-parent-watch", daemon=True).start()
    from datagraph_cli.render import views  # noqa: F401 - imported now, not in the first job

    try:
        _job_store(root)
    except Exception:  # noqa: BLE001 - the job reports it (and the query's thread makes the node)
        pass


def _job_store(root: str) -> Store:
    """This worker process's store, loaded once."""
    if root not in _job_stores:
        _job_stores[root] = load_store(root)
    return _job_stores[root]


def _exit_with(sentinel: int) -> None:
    from multiprocessing.connection import wait

    wait([sentinel])  # ready once the parent process has ended
    os._exit(0)


def _payload_job(root: str, node_id: int, image_size: int, prompt_version: str) -> _JobResult:
    """One node's default payload (``make_payload``) in a worker process."""
    try:
        snap = _job_store(root).snapshot(node_id)
        with _blas_single_thread():
            prepared = make_payload(snap, image_size)
    except DatagraphError as exc:
        return node_id, None, None, str(exc)
    return node_id, payload_key(snap.content_hash, image_size, prompt_version), prepared.to_bytes(), None


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now: pending jobs cancelled, worker processes killed (their jobs dropped) and reaped,
    and the pool's manager thread ended. Left running, that thread closes its wake-up pipe while the
    interpreter's exit handler writes to it (not locked in Python 3.11; CPython gh-125451): a
    traceback on the terminal after the last line, now and then."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown forgets them
    manager = getattr(pool, "_executor_manager_thread", None)  # and this
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.kill()  # ProcessPoolExecutor has no public terminate before Python 3.14
    for proc in procs:
        proc.join(timeout=5)
    if manager is not None:
        manager.join(timeout=5)


@contextmanager
def _ctrl_c_held() -> Iterator[None]:
    """SIGINT blocked in this thread while it may start worker processes (``_WorkerPool.submit``). A
    Ctrl-C reaches the whole process group: a worker still starting Python, before its initializer
    ignores SIGINT, died of it with a traceback on the terminal. A worker inherits the
    blocked mask through fork and exec and lifts it once SIGINT is ignored (as multiprocessing's own
    resource tracker is started); this process takes a Ctrl-C held here when the block ends."""
    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, held)


class _WorkerPool(ProcessPoolExecutor):
    """The payload workers' pool: ``submit`` (which starts worker processes as they are needed) holds
    Ctrl-C back in the submitting thread (``_ctrl_c_held``)."""

    def submit(self, fn: Callable[..., _T], /, *args: Any, **kwargs: Any) -> Future[_T]:
        with _ctrl_c_held():
            return super().submit(fn, *args, **kwargs)


def _spawn_pool(root: str, count: int) -> ProcessPoolExecutor:
    return _WorkerPool(
        max_workers=count,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_payload_worker_init,
        initargs=(root,),
    )


# --------------------------------------------------------------------------------------------------
# Beside a query


def default_payload_workers(concurrency: int) -> int:
    """Payload worker processes for a query: one per CPU core but one, none at concurrency 1 (one
    call at a time: the query's own thread makes payloads faster than they are asked for)."""
    if concurrency <= 1:
        return 0
    return max(0, (os.cpu_count() or 1) - 1)


class PayloadWorkers:
    """Default payloads (``make_payload``) made by worker processes beside a query's prepare threads.

    Payloads are small numpy calls under the GIL: a query's prepare threads together make them at
    one core's pace, slower than a high ``concurrency`` asks for, and they hold back the threads that
    talk to the model. So on the second payload not in the cache (the first node's, which the first
    answer waits on, keeps the CPU to itself) ``count`` processes are started; until one is up the
    threads carry on alone. Then a prepare thread hands its node to a free worker and waits (GIL
    released) while the others go on in-thread: the capacities add up. A worker's payload is the
    same bytes as the thread's (same code, same node content, cached under the same key); if a worker
    fails or the pool breaks, the node is made in the thread, which raises its errors.

    ``backend``: whose payloads they are (its ``image_size`` and ``prompt_version`` key them; a payload
    whose key is not the backend's ``payload_key`` is not taken). ``made`` counts the payloads the
    workers made. ``close()`` stops them; they also stop when the
    process exits, and by themselves when it is killed.
    """

    def __init__(self, root: str | Path, count: int, backend: PreparingBackend) -> None:
        self._root, self._count = str(root), int(count)
        self._image_size, self._prompt_version = int(backend.image_size), backend.prompt_version
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self._ready: Future[int] | None = None  # done once a worker has started
        self._busy = 0
        self._misses = 0  # payloads asked for before the workers started
        self._broken = False
        self.made = 0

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

    def _submit(self, node_id: int) -> Future[_JobResult] | None:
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
            if self._ready is None or not self._ready.done() or self._busy >= self._count:
                return None
            self._busy += 1
            pool = self._pool
        try:
            return pool.submit(_payload_job, self._root, node_id, self._image_size, self._prompt_version)
        except Exception:  # noqa: BLE001 - the pool is shut down or broken
            with self._lock:
                self._busy -= 1
                self._broken = True
            return None

    def start(self, wait: float | None = None) -> None:
        """Start the workers now rather than on the second miss; ``wait`` seconds for one to be up."""
        with self._lock:
            if self._pool is None and not self._broken:
                self._start()  # raises here: the caller asked for workers explicitly
            ready = self._ready
        if wait is not None and ready is not None:
            ready.result(timeout=wait)

    def _start(self) -> None:
        self._pool = _spawn_pool(self._root, self._count)
        self._ready = self._pool.submit(int, 0)  # done once a worker is up (its initializer has run)
        atexit.register(self.close)

    def close(self) -> None:
        """Stop the workers now (a payload being made is dropped; nothing is half-written)."""
        with self._lock:
            pool, self._pool, self._broken = self._pool, None, True
        if pool is not None:
            _stop_pool(pool)


def view_write_error(exc: OSError, path: Path) -> InputError:
    """A view that cannot be saved (a full disk, a folder gone): the query stops, naming the file."""
    why = "no space left on the device" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
    return InputError(
        f"cannot save the view {path}: {why}; free space or choose another `save_views`", param="save_views"
    )


class StorePayloads:
    """A preparing backend's payloads on one store, for the query engine (``payloads=``).

    ``get(snapshot)``: the cached payload when the backend gives a key and the cache has it; else
    one from ``workers`` when given and free; else ``backend.prepare``. What was made is cached;
    with ``save_views`` each payload's PNGs are written there as ``node00012_top.png`` etc.
    """

    def __init__(
        self,
        backend: PreparingBackend,
        cache: AnswerCache | None = None,
        workers: PayloadWorkers | None = None,
        save_views: Path | None = None,
    ) -> None:
        self.backend, self.cache, self.workers, self.save_views = backend, cache, workers, save_views
        if save_views is not None:
            Path(save_views).mkdir(exist_ok=True)

    def get(self, snapshot: NodeSnapshot) -> Prepared:
        prepared = self._cached(snapshot)
        if self.save_views is not None:
            for name, _w, _h, png in prepared.views:
                path = self.save_views / f"node{snapshot.node_id:05d}_{name}.png"
                try:
                    path.write_bytes(png)
                except OSError as exc:
                    raise view_write_error(exc, path) from None
        return prepared

    def _cached(self, snapshot: NodeSnapshot) -> Prepared:
        key = self.backend.payload_key(snapshot) if self.cache is not None else None
        if self.cache is None or key is None:
            return self.backend.prepare(snapshot)
        blob = self.cache.get_payload(key)
        prepared = Prepared.from_bytes(blob) if blob is not None else None
        if prepared is None and self.workers is not None:
            blob = self.workers.make(snapshot, key)
            prepared = Prepared.from_bytes(blob) if blob is not None else None
            if prepared is not None and blob is not None:
                self.cache.put_payload(key, blob)
        if prepared is None:
            prepared = self.backend.prepare(snapshot)
            self.cache.put_payload(key, prepared.to_bytes())
        return prepared


# --------------------------------------------------------------------------------------------------
# Ahead of time (`datagraph prepare`)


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


def prepare_store(
    store: Store,
    backend: PreparingBackend | None = None,
    *,
    image_size: int | None = None,
    workers: int | None = None,
    cache: AnswerCache | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> PrepareResult:
    """Render every node's LMM payload (geometry summary + PNG views) for ``backend`` into the
    store's cache, so the first question on the store waits only on the model.

    ``backend``: a preparing backend whose payloads are the default ones (``make_payload``), keyed by
    its ``payload_key``; None: the openai backend's, at ``image_size`` px (default 512). Given a
    backend, ``image_size`` is its own. Question- and model-independent; nodes already cached are
    skipped. ``workers`` processes (default: one per CPU core) share the CPU work; the cache is written
    by this process only. A node that cannot be read is reported in ``failed`` and the others are still
    prepared; what was prepared before an interrupt stays cached. ``on_progress(done, total)`` after
    each node.
    """
    image_size, prompt_version = _payload_version(store, backend, image_size)
    if cache is None:
        with AnswerCache(store.root / CACHE_FILE) as own:
            return _prepare(store, image_size, prompt_version, workers, own, on_progress)
    return _prepare(store, image_size, prompt_version, workers, cache, on_progress)


def _payload_version(store: Store, backend: PreparingBackend | None, image_size: int | None) -> tuple[int, str]:
    """(image size, prompt version) that key the payloads ``prepare_store`` makes for ``backend``."""
    if backend is None:
        from datagraph_cli.backends.openai import PROMPT_VERSION  # the default backend (imports httpx)

        return check_image_size(512 if image_size is None else image_size), PROMPT_VERSION
    if image_size is not None and image_size != backend.image_size:
        raise InputError(
            f"`image_size` {image_size} is not the backend's ({backend.image_size}): leave it out when giving a "
            "backend",
            param="image_size",
        )
    for n in sorted(store.nodes):  # the workers make the default payload: it must be what the backend caches
        try:
            snap = store.snapshot(n)
        except StoreError:
            continue  # an unreadable node is reported in `failed`; the next one says
        if backend.payload_key(snap) != payload_key(snap.content_hash, backend.image_size, backend.prompt_version):
            raise InputError(
                f"the {backend.name} backend's payloads are not the default ones cached by content (custom "
                "describe or render functions): there is nothing to prepare ahead for it"
            )
        break
    return backend.image_size, backend.prompt_version


def _prepare(
    store: Store,
    image_size: int,
    prompt_version: str,
    workers: int | None,
    cache: AnswerCache,
    on_progress: Callable[[int, int], None] | None,
) -> PrepareResult:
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
        if cache.get_payload(payload_key(digest, image_size, prompt_version)) is not None:
            cached += 1
        else:
            todo.append(n)
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    done = cached + len(failed)
    made = size = 0

    def take(result: _JobResult) -> None:
        nonlocal done, made, size
        node_id, key, blob, error = result
        if key is None or blob is None:
            failed[node_id] = error or f"node {node_id}: no payload made"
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
            take(_payload_job(root, n, image_size, prompt_version))
    else:
        # The query's payload workers' start: each loads the store once, and exits with this process
        # if it is killed. However the loop ends early, the workers are stopped before this returns:
        # a pool left to the interpreter's exit handler waits on them.
        pool = _spawn_pool(root, workers)
        try:
            futures = [pool.submit(_payload_job, root, n, image_size, prompt_version) for n in todo]
            for fut in as_completed(futures):
                take(fut.result())
        except BrokenProcessPool:
            _stop_pool(pool)
            raise DatagraphError(
                f"a payload worker process died ({made} node payload(s) were prepared and are cached): run "
                "`datagraph prepare` again, with fewer `workers` if memory is short"
            ) from None
        except BaseException:
            _stop_pool(pool)
            raise
        pool.shutdown(wait=True)
    return PrepareResult(
        nodes=len(ids),
        prepared=made,
        cached=cached,
        failed=failed,
        bytes=size,
        workers=workers,
        elapsed_s=time.monotonic() - t0,
    )
