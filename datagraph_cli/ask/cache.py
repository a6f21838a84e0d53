"""Answer cache: one sqlite file mapping (node content, question, backend, model, prompt) -> Answer.

A store's cache is ``STORE/cache.sqlite`` (``open_cache``); any other path works too.

The key is the sha256 of the node's ``content_hash``, the normalised question (stripped, runs of
whitespace collapsed to one space; case kept), the backend name, the model and the backend's
``prompt_version``. Changing any of them is a miss, so a re-run after editing a node, switching
model or bumping the prompt never returns a stale answer.

Beside the answers, a ``payloads`` table keeps each node's prepared request (geometry summary and
PNG views, ~100-150 KB a node at 512 px) so a new question on the same store skips the rendering.

Stored per row: the key, backend and model (for ``stats()``), the answer JSON (answer, found,
backend, model, details with anything secret-looking removed) and the creation time. The question
and node hash are not stored in clear, only inside the key.

Thread-safe: one connection shared behind a lock (LMM calls take seconds; the lock is never the
bottleneck). WAL journal plus a busy timeout let several processes share one file.

Corrupt file policy: the cache holds only derived data, so a file sqlite cannot read is moved aside
to ``<name>.corrupt-<unix time>`` (kept for inspection), a warning is logged, and a fresh cache is
started. A cache written by a NEWER datagraph (higher schema version) is not touched: StoreError.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sqlite3
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from datagraph_cli.errors import StoreError
from datagraph_cli.types import Answer

if TYPE_CHECKING:
    from datagraph_cli.graph.store import Store

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
CACHE_FILE = "cache.sqlite"  # a store's cache, in the store's folder

# details keys never written to disk (compared lower-cased, at any depth).
SECRET_KEYS = frozenset(
    {"api_key", "apikey", "key", "authorization", "auth", "headers", "password", "secret", "token", "cookie"}
)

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
    """JSON-safe copy of ``value`` without secret-looking keys; numpy scalars/arrays become Python."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items() if str(k).lower() not in SECRET_KEYS}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if hasattr(value, "tolist"):  # numpy scalar or array
        return _clean(value.tolist())
    return str(value)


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
        except OSError as exc:
            raise StoreError(
                f"cannot create the cache folder {self.path.parent} ({exc.strerror}): pick a writable path"
            ) from None
        self._lock = threading.Lock()
        self._conn = self._open()

    # -- opening ---------------------------------------------------------------------------------

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        try:
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise StoreError(
                    f"answer cache {self.path} was written by a newer datagraph (schema {version} > "
                    f"{SCHEMA_VERSION}): upgrade datagraph or use another cache file"
                )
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

    def _open(self) -> sqlite3.Connection:
        corrupt: sqlite3.DatabaseError
        try:
            return self._connect()
        except StoreError:
            raise
        except sqlite3.OperationalError as exc:
            if "readonly" in str(exc) or "unable to open" in str(exc):
                raise StoreError(
                    f"cannot open the answer cache {self.path} ({exc}): pick a writable place for the cache"
                ) from None
            corrupt = exc
        except sqlite3.DatabaseError as exc:  # "file is not a database", "database disk image is malformed"
            corrupt = exc
        aside = self.path.with_name(f"{self.path.name}.corrupt-{int(time.time())}")
        log.warning(
            "answer cache %s is unreadable (%s); moved it to %s and starting a new one", self.path, corrupt, aside
        )
        try:
            self.path.replace(aside)
            for suffix in ("-wal", "-shm"):
                side = self.path.with_name(self.path.name + suffix)
                if side.exists():
                    side.unlink()
        except OSError as exc:
            raise StoreError(
                f"answer cache {self.path} is corrupt and cannot be moved aside ({exc.strerror}): delete it"
            ) from None
        try:
            return self._connect()
        except sqlite3.DatabaseError as exc:
            raise StoreError(
                f"cannot create a new answer cache at {self.path} ({exc}): pick another cache file"
            ) from None

    def close(self) -> None:
        with self._lock:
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
                raise StoreError(
                    f"answer cache {self.path} failed ({exc}): delete the file or clear the cache"
                ) from None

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
            answer = Answer(
                answer=str(data["answer"]),
                found=found,
                backend=str(data["backend"]),
                model=str(data["model"]),
                details=dict(data.get("details") or {}),
            )
        except (ValueError, KeyError, TypeError):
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

    def get_payload(self, key: str) -> bytes | None:
        """A prepared request payload stored by ``put_payload``, or None."""
        row = self._run("SELECT data FROM payloads WHERE key = ?", (key,), "one")
        return None if row is None else bytes(row[0])

    def put_payload(self, key: str, data: bytes) -> None:
        self._run("INSERT OR REPLACE INTO payloads VALUES (?, ?, ?)", (key, sqlite3.Binary(data), time.time()))

    def clear(self) -> int:
        """Remove every entry (and every prepared payload); returns how many answers were removed."""
        self._run("DELETE FROM payloads")
        return self._run("DELETE FROM answers")

    def __len__(self) -> int:
        return self._run("SELECT count(*) FROM answers", (), "one")[0]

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
    """The store's answer cache (``STORE/cache.sqlite``), or None when disabled."""
    return AnswerCache(store.root / CACHE_FILE) if enabled else None
