"""The threading stages the build is made of, each usable and tested on its own.

* ``prefetch(source, depth)``: iterate a source on a thread, up to ``depth`` items ahead;
* ``ReadAhead``: the same with depth 0 meaning "inline", and the time spent in the source counted;
* ``InOrder``: call a function in submission order, on its own thread or inline in batches;
* ``Background``: one call on a daemon thread, its value or error collected later.

The rules they share: order is kept (items come out, and calls run, in the order they went in); an
error raised on a helper thread is raised again on the caller's thread, at the item or call where it
happened; stopping early (``close``, or closing the generator) ends the helper thread and closes the
source, so no thread outlives the stage and no file stays open. Helper threads are daemons, so a
failed or interrupted build never waits for one.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import time
from collections.abc import Callable, Generator, Iterator
from typing import Any, Generic, TypeVar

T = TypeVar("T")

_POLL_S = 0.05  # how often a blocked helper looks whether it was told to stop


def prefetch(source: Iterator[T], depth: int, *, name: str = "datagraph-prefetch") -> Generator[T, None, None]:
    """Iterate ``source`` on a daemon thread named ``name``, up to ``depth`` (>= 1) items ahead.

    Items come out in ``source``'s order; an exception from ``source`` is raised here at the item
    where it happened. Closing this generator (or dropping it) stops the thread, and the thread
    closes ``source`` (a generator's ``finally`` runs, its files close) before it ends.
    """
    q: queue.Queue[tuple[bool, Any]] = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()
    end = object()

    def put(item: tuple[bool, Any]) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for item in source:
                if not put((True, item)):
                    return
            put((True, end))
        except BaseException as err:  # noqa: BLE001 - raised on the consumer's side
            put((False, err))
        finally:
            close = getattr(source, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is end:
                return
            yield item
    finally:
        stop.set()
        while thread.is_alive():  # unblock a put() waiting on a full queue
            try:
                q.get(timeout=_POLL_S)
            except queue.Empty:
                pass
        thread.join()


class ReadAhead(Generic[T]):
    """Iterate ``source``, up to ``depth`` items ahead on a thread (``prefetch``), or inline with
    ``depth`` 0. ``busy``: seconds spent inside ``source`` (on whichever thread ran it).

    An exception from ``source`` is raised here at the item where it happened. ``close()`` stops the
    thread and closes ``source`` (so its files close); call it in a ``finally``.
    """

    def __init__(self, source: Iterator[T], depth: int, *, name: str = "datagraph-read") -> None:
        self.busy = 0.0
        timed = self._timed(source)
        self._it: Generator[T, None, None] = prefetch(timed, depth, name=name) if depth > 0 else timed

    def _timed(self, source: Iterator[T]) -> Generator[T, None, None]:
        try:
            while True:
                t = time.perf_counter()
                try:
                    item = next(source)
                except StopIteration:
                    return
                finally:
                    self.busy += time.perf_counter() - t
                yield item
        finally:
            close = getattr(source, "close", None)
            if close is not None:
                close()

    def __iter__(self) -> ReadAhead[T]:
        return self

    def __next__(self) -> T:
        return next(self._it)

    def close(self) -> None:
        self._it.close()


_END = object()


class InOrder:
    """Call ``fn(*args)`` for every ``submit(*args)``, in submission order.

    ``depth`` > 0: on one thread of its own, with up to ``depth`` calls queued. ``depth`` 0: on the
    caller's thread, in batches of up to ``batch`` calls or ``batch_size`` units (each ``submit``
    says its ``size``), so that the caller and ``fn`` each run a stretch with their data warm.
    ``join()`` runs (or waits for) what is left.

    The first exception ``fn`` raises is re-raised by the ``submit`` or ``join`` that ran it (on a
    thread: the next one); later calls are then dropped. ``close()`` stops without finishing (after
    an error or an interrupt). ``busy``: seconds spent inside ``fn``.
    """

    def __init__(
        self,
        fn: Callable[..., Any],
        depth: int,
        batch: int = 1,
        batch_size: float = float("inf"),
        *,
        name: str = "datagraph-in-order",
    ) -> None:
        self._fn = fn
        self.busy = 0.0
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._batch, self._batch_size = max(1, batch), batch_size
        self._pending: list[tuple[Any, ...]] = []
        self._pending_size = 0.0
        self._q: queue.Queue[Any] = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        if depth > 0:
            self._thread = threading.Thread(target=self._run, name=name, daemon=True)
            self._thread.start()

    def _call(self, args: tuple[Any, ...]) -> None:
        t = time.perf_counter()
        try:
            self._fn(*args)
        finally:
            self.busy += time.perf_counter() - t

    def _run(self) -> None:
        while True:
            args = self._q.get()
            if args is _END or self._stop.is_set():
                return
            if self._error is None:
                try:
                    self._call(args)
                except BaseException as err:  # noqa: BLE001 - re-raised on the caller's thread
                    self._error = err

    def _raise(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def submit(self, *args: Any, size: float = 0.0) -> None:
        if self._thread is None:
            self._pending.append(args)
            self._pending_size += size
            if len(self._pending) >= self._batch or self._pending_size >= self._batch_size:
                self._run_pending()
            return
        self._raise()
        self._q.put(args)

    def _run_pending(self) -> None:
        pending, self._pending, self._pending_size = self._pending, [], 0.0
        for args in pending:
            self._call(args)

    def join(self) -> None:
        """Wait for (or run) every submitted call; raise the first error."""
        if self._thread is None:
            self._run_pending()
        else:
            self._q.put(_END)
            self._thread.join()
            self._raise()

    def close(self) -> None:
        """Stop without finishing the queue (after an error or an interrupt); idempotent."""
        if self._thread is None or not self._thread.is_alive():
            return
        self._stop.set()
        while self._thread.is_alive():
            try:
                self._q.put(_END, timeout=_POLL_S)
            except queue.Full:
                pass
        self._thread.join()


class Background(Generic[T]):
    """``fn(*args)`` on a daemon thread, started at once; ``result()`` waits for it and returns its
    value or raises its error. ``nice``: added to the thread's own scheduling niceness (a build run
    under ``nice`` stays below it), where the OS has per-thread niceness (Linux), so the work runs on
    cores the rest of the build leaves idle."""

    def __init__(self, fn: Callable[..., T], *args: Any, nice: int = 0, name: str = "datagraph-background") -> None:
        self._out: tuple[bool, Any] = (False, None)
        self._nice = nice
        self._thread = threading.Thread(target=self._run, args=(fn, args), name=name, daemon=True)
        self._thread.start()

    def _run(self, fn: Callable[..., T], args: tuple[Any, ...]) -> None:
        if self._nice and sys.platform.startswith("linux"):
            try:  # Linux: PRIO_PROCESS with a thread id sets that thread alone
                tid = threading.get_native_id()
                os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + self._nice))
            except OSError:
                pass
        try:
            self._out = (True, fn(*args))
        except BaseException as err:  # noqa: BLE001 - raised by result(), on the caller's thread
            self._out = (False, err)

    def result(self) -> T:
        self._thread.join()
        ok, value = self._out
        if not ok:
            raise value
        return value
