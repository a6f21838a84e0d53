"""Writing a store: a temporary folder beside the target, renamed into place at the end.

The rules, each there because losing a user's data is worse than refusing a build:

- One writer per target. A build holds an exclusive lock (``fcntl.flock``) on ``.NAME.lock`` beside
  the target from its first check to its commit; a second build of the same target is refused at
  once, naming the holder. The lock keeps datagraph's own writers out, not every program, so the
  target is checked again at commit: what stands there must still be what was checked at start.
- Only a store is replaced. The target may be absent, an empty folder, or (with ``force``) a folder
  that loads as a store and holds nothing but what a store consists of (``STORE_FILES``); a file a
  user saved in it (``render -o STORE/map.png``) is named and the build refused, never deleted.
- Replacing is two renames (target -> ``.NAME.old-PID``, temporary -> target) with Ctrl-C and SIGTERM
  held off between them; when the second fails the old store is put back. A build killed between
  them (SIGKILL, power loss) leaves ``.NAME.old-PID``: the next build of the target puts it back when
  no store stands there, and deletes an ``.old-`` folder only when one does.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from datagraph_cli import jsonio
from datagraph_cli.errors import StoreError
from datagraph_cli.formats.graph import GraphFile
from datagraph_cli.graph.store import GRAPH_FILE, load_store

# What a store consists of: everything else found in a target is a user's and is never deleted.
STORE_FILES = re.compile(
    r"^(?:graph\.json|nodes|trajectory\.tum|trajectory\.kitti|trajectory_odometry\.tum"
    r"|cache\.sqlite(?:-wal|-shm|-journal|\.lock|\.(?:corrupt|foreign)-.+)?)$"
)
_LEFTOVER = re.compile(r"\.(?P<name>.+)\.(?P<kind>tmp|old)-(?P<pid>\d+)$")


class StoreWriter:
    """Builds a store in a temporary folder beside ``target`` and renames it into place on commit.

    The target may be absent, an empty folder, or (with ``force``) a store (see the module's rules);
    anything else is refused before anything is written. Its parent folder must exist. A symlinked
    target is written where the link points, and the link is kept.
    """

    def __init__(self, target: str | os.PathLike, force: bool = False) -> None:
        target = Path(target)
        self.target = target.resolve() if target.is_symlink() else target
        self.force = force
        parent = self.target.parent
        if parent.exists() and not parent.is_dir():
            raise StoreError(
                f"cannot write {self.target}: {parent} is a file, not a folder; choose another `output`",
                param="output",
            )
        if not parent.is_dir():
            raise StoreError(
                f"cannot write {self.target}: the folder {parent} does not exist; create it or choose another `output`",
                param="output",
            )
        self._lock = _TargetLock(self.target)  # raises when another build holds it
        self.tmp = parent / f".{self.target.name}.tmp-{os.getpid()}"
        try:
            sweep_dead_builds(self.target)
            check_writable(self.target, force)
            self._seen = _identity(self.target)
            if self.tmp.exists():
                shutil.rmtree(self.tmp)
            (self.tmp / "nodes").mkdir(parents=True)
        except BaseException:
            self._lock.release()
            raise

    @property
    def nodes_dir(self) -> Path:
        return self.tmp / "nodes"

    def commit(self, graph: GraphFile | dict[str, Any]) -> Path:
        """Write ``graph.json`` (a new ``store_id`` unless it has one) and rename the store into place."""
        # Validated either way: never write what we would refuse to read.
        # Only the fields the build gave are written (no defaults added: a record of loop closure that
        # was off stays `{"enabled": false}`).
        data = graph if isinstance(graph, dict) else graph.model_dump(mode="json", exclude_unset=True)
        graph = GraphFile.model_validate(data)
        if graph.graph.store_id is None:
            graph.graph.store_id = uuid.uuid4().hex
        with open(self.tmp / GRAPH_FILE, "w") as f:
            f.write(jsonio.dumps(graph.model_dump(mode="json", exclude_unset=True), strict=True, indent=1))
            f.flush()
            os.fsync(f.fileno())
        # Checked again: a program that does not take the lock may have written there meanwhile.
        if _identity(self.target) != self._seen:
            raise StoreError(
                f"{self.target} was changed by another program while this build ran; refusing to replace it: "
                "build again, or choose another `output`"
            )
        check_writable(self.target, self.force)
        old = self.target.parent / f".{self.target.name}.old-{os.getpid()}" if self.target.exists() else None
        with _signals_held():
            if old is not None:
                os.replace(self.target, old)
            try:
                os.replace(self.tmp, self.target)
            except BaseException:
                if old is not None:
                    os.replace(old, self.target)
                raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.target

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if self.tmp.exists():
                self.abort()
        finally:
            self._lock.release()


def check_writable(target: Path, force: bool) -> None:
    """Raise a StoreError saying what is in the way when a build may not write ``target``."""
    if not target.exists():
        return
    if not target.is_dir():
        raise StoreError(f"{target} is a file, not a store folder; choose another `output`", param="output")
    entries = sorted(p.name for p in target.iterdir())
    if not entries:
        return
    if GRAPH_FILE not in entries:
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise StoreError(
            f"{target} is not a datagraph store (it holds {len(entries)} other entries: {shown}); "
            "refusing to replace it, choose another `output`"
        )
    try:
        store = load_store(target)
    except StoreError as exc:
        raise StoreError(
            f"{target} holds a {GRAPH_FILE} that does not load as a datagraph store ({exc}); refusing to "
            "replace it: remove it yourself or choose another `output`"
        ) from None
    if not force:
        raise StoreError(
            f"{target} already holds a datagraph store; pass `force` to replace it or choose another `output`",
            param="force",
        )
    # The store's own files in nodes/: each node's PLY and its camera keyframes, as graph.json names them.
    own = {n.ply for n in store.data.nodes} | {k.file for n in store.data.nodes for k in n.keyframes}
    foreign = _foreign_entries(target, entries, own)
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise StoreError(
            f"{target} holds {len(foreign)} file(s) that are not part of a datagraph store ({shown}); "
            "`force` replaces only a store: move them out, or choose another `output`"
        )


def _foreign_entries(target: Path, entries: list[str], own: set[str]) -> list[str]:
    """The entries of a store folder that a build did not write (``own``: the files of nodes/ that
    graph.json names): a user's files."""
    foreign = [e for e in entries if not STORE_FILES.match(e)]
    nodes = target / "nodes"
    if nodes.is_dir() and not nodes.is_symlink():
        foreign += [
            f"nodes/{p.name}" for p in sorted(nodes.iterdir()) if f"nodes/{p.name}" not in own or not p.is_file()
        ]
    for e in entries:
        p = target / e
        if STORE_FILES.match(e) and e != "nodes" and (p.is_symlink() or not p.is_file()):
            foreign.append(e)  # a folder or a link named like a store file is not ours to delete
    return sorted(foreign)


def _identity(target: Path) -> tuple[int, ...] | None:
    """What a check at start saw at ``target``: None when absent; else the folder's and its graph.json's
    identity, which any replacement changes."""
    try:
        st = os.stat(target)
    except FileNotFoundError:
        return None
    try:
        g = os.stat(target / GRAPH_FILE)
        graph: tuple[int, ...] = (g.st_ino, g.st_size, g.st_mtime_ns)
    except OSError:
        graph = ()
    return (st.st_dev, st.st_ino, *graph)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Ctrl-C and SIGTERM wait until the block is done (on the main thread; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


class _TargetLock:
    """An exclusive ``flock`` on ``.NAME.lock`` beside the target, taken at once or refused.

    The file is removed on release while the lock is held; a writer that opened it just before checks,
    once it holds the lock, that the path still names the file it locked, and tries again if not."""

    def __init__(self, target: Path) -> None:
        import fcntl

        self.path = target.parent / f".{target.name}.lock"
        self._fd: int | None = None
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 32).decode("ascii", "replace").strip()
                os.close(fd)
                by = f" (pid {holder})" if holder.isdigit() else ""
                raise StoreError(
                    f"another datagraph build is writing {target}{by}; wait for it to finish or choose another "
                    "`output`",
                    param="output",
                ) from None
            except BaseException:
                os.close(fd)
                raise
            try:
                same = os.stat(self.path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # removed by the holder that released it: lock the new file
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.close(self._fd)
        self._fd = None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holds_store(target: Path) -> bool:
    try:
        load_store(target)
    except StoreError:
        return False
    return True


def sweep_dead_builds(target: Path) -> list[Path]:
    """Clear what builds of ``target`` left when they died (their process is gone): a temporary folder
    ``.NAME.tmp-PID`` is removed; an old store ``.NAME.old-PID`` is put back at the target when none
    stands there, and removed only when one does. Returns what was removed or put back."""
    done: list[Path] = []
    parent = target.parent
    if not parent.is_dir():
        return done
    dead = []
    for p in parent.iterdir():
        m = _LEFTOVER.match(p.name)
        if m and m["name"] == target.name and int(m["pid"]) != os.getpid() and not _alive(int(m["pid"])):
            dead.append((m["kind"], p))
    olds = sorted((p for kind, p in dead if kind == "old" and p.is_dir() and not p.is_symlink()), key=_mtime)
    if olds and not target.exists() and not target.is_symlink() and _holds_store(olds[-1]):
        os.replace(olds[-1], target)  # the newest old store, back where its build took it from
        done.append(olds.pop())
    for kind, p in dead:
        if not p.exists() and not p.is_symlink():
            continue
        if kind == "old" and p.is_dir() and not p.is_symlink() and any(p.iterdir()) and not _holds_store(target):
            continue  # never delete an old store while no store stands in its place
        if p.is_symlink() or not p.is_dir():
            p.unlink(missing_ok=True)
        else:
            shutil.rmtree(p, ignore_errors=True)
        done.append(p)
    return done


def _mtime(p: Path) -> float:
    try:
        return p.stat().st_mtime
    except OSError:
        return 0.0
