"""One deadline over a whole HTTP attempt: connect, TLS, request, status line, headers and body.

httpx's timeouts bound each socket operation, not an attempt: a server that sends its status line and
then one header line a second holds a request for as long as it likes. Here every socket operation of
the calling thread's attempt gets at most the time left before the attempt's deadline, and none
starts after it (httpcore's ReadTimeout / WriteTimeout / ConnectTimeout, which httpx reports as its
own). The deadline is per thread: several threads share one client, each with its own attempt.

``deadline_transport`` is an ``httpx.HTTPTransport`` whose connection pool opens its sockets through
``DeadlineBackend`` (httpx has no public hook for the network backend, so the pool's is wrapped).
``DeadlineBackend.abort`` ends every attempt now (the client is closing: Ctrl-C): each open socket is
shut down, which wakes a thread blocked reading it, and no socket operation starts again.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
import typing
import weakref
from collections.abc import Iterator

import httpcore
import httpx

_local = threading.local()


@contextlib.contextmanager
def attempt_deadline(seconds: float) -> Iterator[None]:
    """Within the block, this thread's socket operations end ``seconds`` from now at the latest."""
    previous = getattr(_local, "at", None)
    _local.at = time.monotonic() + seconds
    try:
        yield
    finally:
        _local.at = previous


def _left(timeout: float | None, error: type[Exception], aborted: threading.Event) -> float | None:
    """The timeout of the next socket operation: ``timeout`` capped at the time left, or ``error``."""
    if aborted.is_set():
        raise error("the client was closed")
    at = getattr(_local, "at", None)
    if at is None:
        return timeout
    left = at - time.monotonic()
    if left <= 0:
        raise error("the attempt's deadline passed")
    return left if timeout is None else min(timeout, left)


class DeadlineStream(httpcore.NetworkStream):
    def __init__(self, stream: httpcore.NetworkStream, aborted: threading.Event) -> None:
        self._stream = stream
        self._aborted = aborted

    def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        return self._stream.read(max_bytes, _left(timeout, httpcore.ReadTimeout, self._aborted))

    def write(self, buffer: bytes, timeout: float | None = None) -> None:
        self._stream.write(buffer, _left(timeout, httpcore.WriteTimeout, self._aborted))

    def close(self) -> None:
        self._stream.close()

    def start_tls(self, ssl_context, server_hostname: str | None = None, timeout: float | None = None):
        tls = self._stream.start_tls(
            ssl_context, server_hostname, _left(timeout, httpcore.ConnectTimeout, self._aborted)
        )
        return DeadlineStream(tls, self._aborted)

    def get_extra_info(self, info: str) -> typing.Any:
        return self._stream.get_extra_info(info)


class DeadlineBackend(httpcore.NetworkBackend):
    def __init__(self, backend: httpcore.NetworkBackend) -> None:
        self._backend = backend
        self._aborted = threading.Event()
        self._open: weakref.WeakSet[DeadlineStream] = weakref.WeakSet()
        self._lock = threading.Lock()

    def _opened(self, stream: httpcore.NetworkStream) -> DeadlineStream:
        wrapped = DeadlineStream(stream, self._aborted)
        with self._lock:
            self._open.add(wrapped)
        return wrapped

    def connect_tcp(self, host, port, timeout=None, local_address=None, socket_options=None):
        left = _left(timeout, httpcore.ConnectTimeout, self._aborted)
        return self._opened(self._backend.connect_tcp(host, port, left, local_address, socket_options))

    def connect_unix_socket(self, path, timeout=None, socket_options=None):
        left = _left(timeout, httpcore.ConnectTimeout, self._aborted)
        return self._opened(self._backend.connect_unix_socket(path, left, socket_options))

    def abort(self) -> None:
        """End every attempt of every thread now (see the module's docstring)."""
        self._aborted.set()
        with self._lock:
            streams = list(self._open)
        for s in streams:
            sock = s.get_extra_info("socket")
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)

    def sleep(self, seconds: float) -> None:
        self._backend.sleep(seconds)


def deadline_transport(**kwargs: typing.Any) -> tuple[httpx.HTTPTransport, DeadlineBackend]:
    """An ``httpx.HTTPTransport(**kwargs)`` whose sockets keep the thread's attempt deadline, and the
    network backend that opens them (to ``abort``)."""
    transport = httpx.HTTPTransport(**kwargs)
    pool = transport._pool
    backend = DeadlineBackend(pool._network_backend)
    pool._network_backend = backend
    return transport, backend
