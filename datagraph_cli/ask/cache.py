"""Answer cache: one sqlite file mapping (node content, question, backend, model, prompt) -> Answer.

A store's cache is ``STORE/cache.sqlite`` (``open_cache``); any other path works too.

The key is the sha256 of the node's ``content_hash``, the normalised question (stripped, runs of
whitespace collapsed to one space; case kept), the backend name, the model and the backend's
``prompt_version``. Changing any of them is a miss, so a re-run after editing a node, switching
model or bumping the prompt never returns a stale answer.

Beside the answers, a ``payloads`` table keeps each node's prepared request (geometry summary and
PNG views, ~100-150 KB a node at 512 px) so a new question on the same store skips the rendering.
A payload is sent to the model as the node's geometry, so a payload row is bound to the copy of the
store that made it: its row key is the payload key sealed with the identity (device, inode) of the
cache's folder. A cache received with a store (copied, unpacked) has its payload rows under another
folder's seal: they are never read, and each node's payload is made again from its own PLY. Cached
answers are not sealed: a received store's answers are its sender's (``clear`` removes them).

Stored per row: the key, backend and model (for ``stats()``), the answer JSON (answer, found,
backend, model, details with anything secret-looking removed) and the creation time. The question
and node hash are not stored in clear, only inside the key.

Thread-safe: one connection shared behind a lock (LMM calls take seconds; the lock is never the
bottleneck). WAL journal plus a busy timeout let several processes share one file.

Corrupt file policy: the cache holds only derived data, so a file that fails sqlite's integrity
check (``PRAGMA quick_check``, or not a database at all) is moved aside to
``<name>.corrupt-<UTC time>-<pid>-<random>`` (never overwriting: kept for inspection), a warning is
logged, and a fresh cache is started. Moving aside happens under an exclusive lock on
``<name>.lock`` beside the cache, and the file is checked again once the lock is held, so parallel
queries that open one corrupt cache move it aside once and then share the new one. Any other
failure (disk full, I/O error, permissions) is a StoreError naming it, and the file stays where it
is: a valid cache is never discarded because its disk is full.

A file that is not a datagraph answer cache (tables of another program, or ours with other columns)
is not touched when opened: every operation raises a StoreError that says so, and ``clear()`` moves
it aside (``<name>.foreign-...``) and starts an empty cache, as ``datagraph cache clear`` does. A
cache written by a NEWER datagraph (higher schema version) is not touched: StoreError.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import secrets
import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from datagraph_cli.errors import StoreError
from datagraph_cli.types import Answer, Detection

if TYPE_CHECKING:
    from datagraph_cli.graph.store import Store

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
CACHE_FILE = "cache.sqlite"  # a store's cache, in the store's folder

# details keys never written to disk (compared lower-cased, at any depth).
SECRET_KEYS = frozenset(
    {"api_key", "apikey", "key", "authorization", "auth", "headers", "password", "secret", "token", "cookie"}
)

# The columns of our tables, in order: a file with these tables and other columns is not ours.
_COLUMNS = {
    "answers": ["key", "backend", "model", "answer_json", "created"],
    "payloads": ["key", "data", "created"],
}

# sqlite's primary result codes (``sqlite3.Error.sqlite_errorcode & 0xFF``).
_CORRUPT_CODES = frozenset({11, 26})  # SQLITE_CORRUPT, SQLITE_NOTADB
_IO_CODES = frozenset({10, 13})  # SQLITE_IOERR, SQLITE_FULL
_ACCESS_CODES = frozenset({3, 8, 14, 23})  # SQLITE_PERM, SQLITE_READONLY, SQLITE_CANTOPEN, SQLITE_AUTH

_SCHEMA = """
CREATE TABLE IF NOT EXISTS answers (
    key         TEXT PRIMARY KEY,
    backend     TEXT NOT NULL,
    model       TEXT NOT NULL,
    answer_json TEXT NOT NULL,
    created     REAL NOT NULL
)
"""

# Prepared request payloads (backends.payload.Prepared: summary text + PNG views), keyed by node content, image
# size and version. Question-independent: a new question on the same store skips the rendering.
_PAYLOADS = """
CREATE TABLE IF NOT EXISTS payloads (
    key     TEXT PRIMARY KEY,
    data    BLOB NOT NULL,
    created REAL NOT NULL
)
"""


def normalise_question(question: str) -> str:
    """Strip and collapse whitespace: "  is there\\n a door? " -> "is there a door?"."""
    return " ".join(question.split())


def cache_key(content_hash: str, question: str, backend: str, model: str, prompt_version: str) -> str:
    """sha256 hex of the five components (JSON-encoded, so no separator can make two keys collide)."""
    if not content_hash:
        # An empty hash would make every node share one answer: refuse rather than answer wrongly.
        raise ValueError("content_hash is empty: a node without a content hash cannot be cached")
    parts = [content_hash, normalise_question(question), backend, model or "", prompt_version or ""]
    return hashlib.sha256(json.dumps(parts, ensure_ascii=False).encode("utf-8")).hexdigest()


def _clean(value: Any) -> Any:
    """JSON-safe copy of ``value`` without secret-looking keys; numpy scalars/arrays become Python,
    NaN and infinities None (JSON has no spelling for them)."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items() if str(k).lower() not in SECRET_KEYS}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if hasattr(value, "tolist"):  # numpy scalar or array
        return _clean(value.tolist())
    return str(value)


def _code(exc: BaseException) -> int:
    """sqlite's primary result code of an error (0 when it carries none)."""
    return (getattr(exc, "sqlite_errorcode", 0) or 0) & 0xFF


_NO_CACHE = "or ask without the cache (`cache`)"  # the CLI says --no-cache


class AnswerCache:
    """sqlite-backed cache of Answers. ``AnswerCache(path)`` creates the file (and its folder)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise StoreError(
                f"answer cache path {self.path} is a directory: pass a file path (e.g. {self.path}/answers.sqlite)"
            )
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            folder = self.path.parent.stat()
        except OSError as exc:
            raise StoreError(
                f"cannot create the cache folder {self.path.parent} ({exc.strerror}): make it writable {_NO_CACHE}"
            ) from None
        # The seal of payload rows: this copy of the folder (see the module docstring).
        self._seal = f"{folder.st_dev}:{folder.st_ino}"
        self._lock = threading.Lock()
        self._foreign: str | None = None  # why the file is not ours (then there is no connection)
        self._conn: sqlite3.Connection | None = self._open()

    # -- opening ---------------------------------------------------------------------------------

    def _not_ours(self, conn: sqlite3.Connection) -> str | None:
        """Why the open file is not a datagraph answer cache, or None (ours, or empty). Reads only."""
        tables = conn.execute("SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'")
        for (name,) in tables.fetchall():
            if name not in _COLUMNS:
                return f"it holds a table {name!r} of another program"
            columns = [row[1] for row in conn.execute(f"PRAGMA table_info({name})").fetchall()]
            if columns != _COLUMNS[name]:
                return f"its table {name!r} has the columns {', '.join(columns)}, not datagraph's"
        return None

    def _connect(self) -> sqlite3.Connection | None:
        """A connection to a checked, ready cache; None when the file is not ours (``_foreign`` says why)."""
        conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        try:
            # Nothing is written before the file is known to be ours.
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise StoreError(
                    f"answer cache {self.path} was written by a newer datagraph (schema {version} > "
                    f"{SCHEMA_VERSION}): upgrade datagraph or use another cache file"
                )
            self._foreign = self._not_ours(conn)
            if self._foreign is not None:
                conn.close()
                return None
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.execute(_SCHEMA)
            conn.execute(_PAYLOADS)
            if version < SCHEMA_VERSION:
                conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
            conn.execute("SELECT count(*) FROM answers").fetchone()
            # quick_check reads every page: catches a damaged file the header check would pass.
            status = conn.execute("PRAGMA quick_check").fetchone()[0]
            if status != "ok":
                raise sqlite3.DatabaseError(f"quick_check: {status}")
        except BaseException:
            conn.close()
            raise
        return conn

    def _open(self) -> sqlite3.Connection | None:
        try:
            return self._connect()
        except sqlite3.DatabaseError:
            pass
        # Something failed: decide under the lock, so that parallel openers of one corrupt file move
        # it aside once (the others find the new cache when they get the lock).
        with self._exclusive():
            try:
                return self._connect()
            except sqlite3.DatabaseError as exc:
                failure = exc
            if not self._fails_integrity_check():
                raise self._error(failure) from None
            aside = self._move_aside("corrupt")
            log.warning(
                "answer cache %s is corrupt (%s); moved it to %s and starting a new one", self.path, failure, aside.name
            )
            try:
                return self._connect()
            except sqlite3.DatabaseError as exc:
                raise self._error(exc, "cannot create a new answer cache at") from None

    @contextlib.contextmanager
    def _exclusive(self) -> Iterator[None]:
        """An exclusive lock on ``<name>.lock`` beside the cache, between processes and threads."""
        try:
            import fcntl
        except ImportError:  # no flock on this platform: the rename itself stays unique
            yield
            return
        lock_path = self.path.with_name(self.path.name + ".lock")
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
        except OSError as exc:
            raise StoreError(
                f"cannot lock the answer cache {self.path} ({exc.strerror}): make its folder writable {_NO_CACHE}"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # releases the lock

    def _fails_integrity_check(self) -> bool:
        """True when sqlite says the file is damaged or not a database; False when it is sound or when
        it cannot be checked at all (a disk that fails, a file that cannot be opened: not corruption)."""
        try:
            conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        except sqlite3.DatabaseError as exc:
            return _code(exc) in _CORRUPT_CODES
        try:
            return conn.execute("PRAGMA quick_check").fetchone()[0] != "ok"
        except sqlite3.DatabaseError as exc:
            return _code(exc) in _CORRUPT_CODES
        finally:
            conn.close()

    def _move_aside(self, why: str) -> Path:
        """Rename the cache (and its -wal, -shm) to a name no other run uses; never overwrite."""
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        while True:
            aside = self.path.with_name(f"{self.path.name}.{why}-{stamp}-{os.getpid()}-{secrets.token_hex(4)}")
            if not aside.exists():
                break
        try:
            self.path.rename(aside)
            for suffix in ("-wal", "-shm"):
                side = self.path.with_name(self.path.name + suffix)
                if side.exists():
                    side.rename(aside.with_name(aside.name + suffix))
        except OSError as exc:
            raise StoreError(
                f"answer cache {self.path} is {why} and cannot be moved aside ({exc.strerror}): remove it by hand"
            ) from None
        return aside

    def _error(self, exc: sqlite3.DatabaseError, what: str = "answer cache") -> StoreError:
        """The StoreError for a failure of sqlite on this cache, named for what it is."""
        code = _code(exc)
        if code in _IO_CODES:
            return StoreError(
                f"{what} {self.path}: {exc} (an I/O error; the cache file is kept as it is): "
                f"free some space on its disk or check the disk, {_NO_CACHE}"
            )
        if code in _ACCESS_CODES:
            return StoreError(f"cannot write the answer cache {self.path} ({exc}): make it writable {_NO_CACHE}")
        if code in _CORRUPT_CODES:
            return StoreError(
                f"answer cache {self.path} is damaged ({exc}): the next query moves it aside and starts a new one"
            )
        return StoreError(f"{what} {self.path} failed ({exc}): {_NO_CACHE.removeprefix('or ')}")

    def _foreign_error(self) -> StoreError:
        return StoreError(
            f"{self.path} is not a datagraph answer cache ({self._foreign}); it was left as it is: "
            f"`datagraph cache clear` on the store moves it aside and starts a new cache, {_NO_CACHE}"
        )

    def check(self) -> None:
        """Raise StoreError when this file cannot serve as a cache (not a datagraph answer cache)."""
        if self._foreign is not None:
            raise self._foreign_error()

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()

    def __enter__(self) -> AnswerCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"AnswerCache({str(self.path)!r})"

    # -- operations ------------------------------------------------------------------------------

    key = staticmethod(cache_key)

    def _run(self, sql: str, args: tuple = (), fetch: str = "") -> Any:
        """Execute under the lock; fetch "one", "all" or "rowcount" inside it too."""
        with self._lock:
            if self._conn is None:
                raise self._foreign_error()
            try:
                cur = self._conn.execute(sql, args)
                if fetch == "one":
                    return cur.fetchone()
                if fetch == "all":
                    return cur.fetchall()
                return cur.rowcount
            except sqlite3.ProgrammingError:
                raise StoreError(f"answer cache {self.path} is closed: open a new AnswerCache") from None
            except sqlite3.DatabaseError as exc:
                raise self._error(exc) from None

    def get(self, key: str) -> Answer | None:
        """The cached Answer (details gain ``"cached": True``), or None on a miss."""
        row = self._run("SELECT answer_json FROM answers WHERE key = ?", (key,), "one")
        if row is None:
            return None
        try:
            data = json.loads(row[0])
            found = data["found"]
            if found not in (True, False, None):
                raise ValueError("found")
            detections = [Detection.from_json(d) for d in data.get("detections") or []]
            if any(d is None for d in detections):
                raise ValueError("detections")
            answer = Answer(
                answer=str(data["answer"]),
                found=found,
                backend=str(data["backend"]),
                model=str(data["model"]),
                details=dict(data.get("details") or {}),
                detections=[d for d in detections if d is not None],
            )
        except (ValueError, KeyError, TypeError, RecursionError):  # RecursionError: absurdly nested JSON
            log.warning("answer cache %s: dropping an unreadable entry", self.path)
            self._run("DELETE FROM answers WHERE key = ?", (key,))
            return None
        answer.details["cached"] = True
        return answer

    def put(self, key: str, answer: Answer) -> None:
        """Store ``answer`` under ``key``, replacing any previous one."""
        record = _clean(asdict(answer))
        record["details"].pop("cached", None)
        blob = json.dumps(record, ensure_ascii=False, allow_nan=False, default=str)
        self._run(
            "INSERT OR REPLACE INTO answers VALUES (?, ?, ?, ?, ?)",
            (key, answer.backend, answer.model, blob, time.time()),
        )

    def _sealed(self, key: str) -> str:
        """The row key of payload ``key`` in this copy of the cache's folder (see the module docstring)."""
        return hashlib.sha256(json.dumps(["sealed-payload", self._seal, key]).encode()).hexdigest()

    def get_payload(self, key: str) -> bytes | None:
        """A prepared request payload stored by ``put_payload`` in this copy of the folder, or None."""
        row = self._run("SELECT data FROM payloads WHERE key = ?", (self._sealed(key),), "one")
        return None if row is None else bytes(row[0])

    def put_payload(self, key: str, data: bytes) -> None:
        row = (self._sealed(key), sqlite3.Binary(data), time.time())
        self._run("INSERT OR REPLACE INTO payloads VALUES (?, ?, ?)", row)

    def clear(self) -> int:
        """Remove every entry (and every prepared payload); returns how many answers were removed.

        A file that is not a datagraph answer cache is moved aside instead (nothing of ours was in
        it: 0) and an empty cache takes its place."""
        if self._foreign is not None:
            with self._lock, self._exclusive():
                aside = self._move_aside("foreign")
                log.warning("%s was not a datagraph answer cache; moved it to %s", self.path, aside.name)
                try:
                    self._conn = self._connect()
                except sqlite3.DatabaseError as exc:
                    raise self._error(exc, "cannot create a new answer cache at") from None
            return 0
        self._run("DELETE FROM payloads")
        return self._run("DELETE FROM answers")

    def __len__(self) -> int:
        return self._run("SELECT count(*) FROM answers", (), "one")[0]

    def payload_count(self) -> int:
        """How many prepared payloads the cache holds (``clear`` removes them with the answers)."""
        return self._run("SELECT count(*) FROM payloads", (), "one")[0]

    def stats(self) -> dict[str, Any]:
        """Entries, file size, entries per backend/model, oldest and newest creation times (unix s)."""
        n, oldest, newest = self._run("SELECT count(*), min(created), max(created) FROM answers", (), "one")
        per = self._run(
            "SELECT backend, model, count(*) FROM answers GROUP BY backend, model ORDER BY 3 DESC", (), "all"
        )
        size = sum(p.stat().st_size for p in (self.path, self.path.with_name(self.path.name + "-wal")) if p.exists())
        return {
            "path": str(self.path),
            "entries": n,
            "bytes": size,
            "by_backend": {f"{b}/{m}": c for b, m, c in per},
            "oldest": oldest,
            "newest": newest,
        }


def open_cache(store: Store, enabled: bool = True) -> AnswerCache | None:
    """The store's answer cache (``STORE/cache.sqlite``), or None when disabled. The cache and the files
    sqlite and its lock keep beside it must be regular files of the store, never links out of it."""
    if not enabled:
        return None
    for suffix in ("", "-wal", "-shm", "-journal", ".lock"):
        store.own_file(CACHE_FILE + suffix)
    return AnswerCache(store.root / CACHE_FILE)
