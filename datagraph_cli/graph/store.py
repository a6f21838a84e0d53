"""The datagraph store: a folder with ``graph.json``, ``nodes/*.ply`` and the trajectory.

Layout::

    STORE/
      graph.json        networkx node-link JSON (edges key "edges"); graph attributes = provenance
      nodes/<id>.ply    one binary PLY per node (nodes/0.ply, nodes/1.ply, ...), odometry frame, metres
      trajectory.tum    every registered scan: t x y z qx qy qz qw (t in s, ns precision)
      trajectory.kitti  the same poses, 12 values (row-major 3x4) a line
      cache.sqlite      answers of earlier queries (created by the first query)

Writing is atomic: everything goes into a temporary folder beside the target, renamed at the end.
Only an empty folder or a folder that loads as a datagraph store is ever replaced; temporary folders
left by builds that died are swept at the next build of the same target.

Reading validates ``graph.json`` against a schema before use (finite numbers, typed provenance) and
refuses any graph.json or node cloud that is not a regular file inside the store: a symlink out of
the store or a FIFO is an error, never followed or read. A loaded store remembers the identity of its
folder; reading a node after the folder was replaced (a ``build --force`` during a query) raises
``StoreChangedError`` instead of mixing the old graph with the new clouds.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import shutil
import stat
import threading
import uuid
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, StrictInt, ValidationError, field_validator

from datagraph_cli.errors import StoreError
from datagraph_cli.io.ply import parse_ply
from datagraph_cli.types import NodeSnapshot

FORMAT_VERSION = 1
GRAPH_FILE = "graph.json"
MAX_GRAPH_BYTES = 64 * 1024 * 1024
MAX_PLY_BYTES = 256 * 1024 * 1024

Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
Quat = tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat]


class StoreChangedError(StoreError):
    """The store folder was replaced (rebuilt) after it was loaded: its graph and clouds no longer match."""


class NodeRecord(BaseModel):
    model_config = ConfigDict(extra="allow")

    id: int = Field(ge=0)
    position: Vec3
    orientation: Quat
    time_range: tuple[FiniteFloat, FiniteFloat]
    scans: int = Field(ge=0)
    points: int = Field(ge=0)
    ply: str = Field(max_length=4096)
    content_hash: str = ""
    visits: list[tuple[FiniteFloat, FiniteFloat]] = []
    degraded: bool = False  # built (in part) from scans where the odometry was degraded

    @field_validator("ply")
    @classmethod
    def _relative_inside(cls, v: str) -> str:
        if any(ord(c) < 32 or ord(c) == 127 for c in v):
            raise ValueError(f"ply path {v!r} contains a control character (NUL, newline, ...)")
        p = Path(v)
        if p.is_absolute() or v.startswith(("/", "\\")) or ".." in p.parts or ":" in v:
            raise ValueError(f"ply path {v!r} must be relative to the store and stay inside it")
        return v


class EdgeRecord(BaseModel):
    model_config = ConfigDict(extra="allow")

    source: int
    target: int
    distance_m: FiniteFloat = Field(ge=0)
    kind: Literal["traversed", "proximity"]


class LogRecord(BaseModel):
    model_config = ConfigDict(extra="allow")

    path: str | None = None
    name: str | None = None
    sha256: str | None = None


class Provenance(BaseModel):
    """The graph attributes of graph.json: how the store was built. The fields that datagraph reads
    are typed; anything else a newer version writes is kept as it is."""

    model_config = ConfigDict(extra="allow")

    format_version: StrictInt | None = None
    datagraph_version: str | None = None
    store_id: str | None = None
    created: str | None = None
    log: LogRecord = LogRecord()
    topic: str | None = None
    truncated: bool = False
    scans: dict[str, Any] = {}
    time_span: tuple[FiniteFloat, FiniteFloat] | None = None
    duration_s: FiniteFloat | None = None
    path_length_m: FiniteFloat | None = None
    loop_closure: dict[str, Any] = {}
    odometry_health: dict[str, Any] = {}


class GraphFile(BaseModel):
    model_config = ConfigDict(extra="allow")

    directed: bool = False
    multigraph: bool = False
    graph: Provenance
    nodes: list[NodeRecord]
    edges: list[EdgeRecord]


def _components(graph) -> int:
    import networkx as nx

    return nx.number_connected_components(graph)


def _fmt_ids(ids: list[int]) -> str:
    """Compact id list: 0-12, 15, 20-30."""
    ids = sorted(ids)
    out, i = [], 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(f"{ids[i]}-{ids[j]}" if j > i else str(ids[i]))
        i = j + 1
    return ", ".join(out)


class Store:
    """A loaded datagraph store. ``graph`` is a networkx Graph with the node/edge attributes of graph.json."""

    def __init__(self, root: Path, data: GraphFile) -> None:
        self.root = root
        self.data = data
        self.meta: dict[str, Any] = data.graph.model_dump()
        self._identity = _folder_identity(root)
        self.nodes: dict[int, NodeRecord] = {n.id: n for n in data.nodes}
        self.neighbours: dict[int, list[int]] = {n: [] for n in self.nodes}
        for e in data.edges:
            for a, b in ((e.source, e.target), (e.target, e.source)):
                if b not in self.neighbours[a]:
                    self.neighbours[a].append(b)
        self._graph = None
        self._graph_lock = threading.Lock()

    @property
    def graph(self):
        """The networkx Graph, built on first use (importing networkx costs ~0.1 s that `build`, and
        a query's first node, need not wait for)."""
        if self._graph is None:
            with self._graph_lock:
                if self._graph is None:
                    import networkx as nx

                    g = nx.Graph(**self.meta)
                    for n in self.data.nodes:
                        g.add_node(n.id, **n.model_dump())
                    for e in self.data.edges:
                        g.add_edge(e.source, e.target, **e.model_dump(exclude={"source", "target"}))
                    self._graph = g
        return self._graph

    # -- nodes ---------------------------------------------------------------------------------
    @property
    def store_id(self) -> str | None:
        """The id the build gave this store (None for stores written before ids were recorded)."""
        return self.data.graph.store_id

    def check_unchanged(self) -> None:
        """Raise StoreChangedError when the store folder was replaced since it was loaded."""
        try:
            now = _folder_identity(self.root)
        except StoreError:
            now = None
        if now != self._identity:
            raise StoreChangedError(
                f"{self.root} was replaced while it was being read (rebuilt?); its graph and node clouds no "
                "longer match: load the store again"
            )

    def own_file(self, name: str) -> Path:
        """``STORE/name`` for a file that datagraph keeps in the store (the answer cache and its
        companions), refused when anything but a regular file stands there: a symlink (it would be
        followed out of the store), a FIFO or a folder."""
        path = self.root / name
        if path.is_symlink() or (path.exists() and not path.is_file()):
            raise StoreError(
                f"{path} is not a regular file of the store (a link, a FIFO or a folder); refused: remove it, "
                "or ask with --no-cache"
            )
        return path

    def node_path(self, node_id: int) -> Path:
        """The node's PLY path, refused when it resolves (e.g. through a symlink) outside the store."""
        rec = self.nodes[node_id]
        path = self.root / rec.ply
        real, root = path.resolve(), self.root.resolve()
        if root != real and root not in real.parents:
            raise StoreError(f"node {node_id}: ply path {rec.ply!r} resolves outside the store ({real}); refused")
        return path

    def load_points(self, node_id: int) -> tuple[np.ndarray, str]:
        """The node's points (N,3) and the sha256 of its PLY bytes."""
        self.check_unchanged()
        path = self.node_path(node_id)
        try:
            st = path.stat()
            if not stat.S_ISREG(st.st_mode):
                raise StoreError(f"node {node_id}: {self.nodes[node_id].ply} is not a regular file; refused")
            size = st.st_size
            if size > MAX_PLY_BYTES:
                raise StoreError(f"node {node_id}: {path.name} is {size} bytes, over the {MAX_PLY_BYTES} limit")
            data = path.read_bytes()
        except FileNotFoundError:
            raise StoreError(
                f"node {node_id}: its cloud {self.nodes[node_id].ply} is missing; rebuild the store"
            ) from None
        except OSError as exc:
            raise StoreError(f"node {node_id}: cannot read {self.nodes[node_id].ply}: {exc.strerror or exc}") from None
        points = parse_ply(data, f"node {node_id} ({self.nodes[node_id].ply})")
        self.check_unchanged()  # the folder may have been swapped while the file was read
        return points, hashlib.sha256(data).hexdigest()

    def snapshot(self, node_id: int) -> NodeSnapshot:
        rec = self.nodes[node_id]
        points, digest = self.load_points(node_id)
        return NodeSnapshot(
            node_id=node_id,
            position=np.array(rec.position),
            orientation=np.array(rec.orientation),
            points=points,
            content_hash=digest,
            extra={
                "neighbours": sorted(self.neighbours[node_id]),
                "scans": rec.scans,
                "nearby_nodes": self.nearby_nodes(node_id),
            },
        )

    def nearby_nodes(self, node_id: int, radius: float = 12.0) -> dict[int, list[float]]:
        """Other nodes within ``radius`` m (horizontal) of this one: their snapshots overlap this one's."""
        here = np.array(self.nodes[node_id].position[:2])
        return {
            nid: list(rec.position)
            for nid, rec in self.nodes.items()
            if nid != node_id and float(np.linalg.norm(np.array(rec.position[:2]) - here)) <= radius
        }

    def check_node(self, node_id: int) -> None:
        if node_id not in self.nodes:
            raise StoreError(f"no node {node_id} in {self.root}; nodes are {_fmt_ids(list(self.nodes))}")

    # -- summary -------------------------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        pos = np.array([n.position for n in self.data.nodes]) if self.nodes else np.zeros((0, 3))
        kinds: dict[str, int] = {}
        for e in self.data.edges:
            kinds[e.kind] = kinds.get(e.kind, 0) + 1
        m = self.meta
        return {
            "store": str(self.root),
            "nodes": len(self.nodes),
            "edges": len(self.data.edges),
            "edges_by_kind": kinds,
            "components": _components(self.graph) if self.nodes else 0,
            "extent_m": (pos.max(axis=0) - pos.min(axis=0)).round(3).tolist() if len(pos) else [0, 0, 0],
            "path_length_m": m.get("path_length_m"),
            "scans": m.get("scans", {}),
            "time_span": m.get("time_span"),
            "duration_s": m.get("duration_s"),
            "log": m.get("log", {}),
            "topic": m.get("topic"),
            "points": int(sum(n.points for n in self.data.nodes)),
            "truncated": m.get("truncated", False),
            "format_version": m.get("format_version"),
            "datagraph_version": m.get("datagraph_version"),
            "store_id": m.get("store_id"),
            "loop_closure": _loop_closure_summary(m.get("loop_closure") or {}),
            "odometry_health": _health_summary(m.get("odometry_health") or {}, self.degraded_nodes()),
        }

    def degraded_nodes(self) -> list[int]:
        """Ids of the nodes built (in part) from scans where the odometry was degraded."""
        return [n.id for n in self.data.nodes if n.degraded]


def _loop_closure_summary(lc: dict[str, Any]) -> dict[str, Any] | None:
    """What ``info`` shows of the loop closure record; None for stores built before it existed."""
    if not lc:
        return None
    keys = (
        "enabled",
        "local_maps",
        "candidates",
        "accepted",
        "largest_correction_m",
        "largest_correction_deg",
        "plausible",
    )
    return {k: lc[k] for k in keys if k in lc}


def _health_summary(health: dict[str, Any], degraded_nodes: list[int]) -> dict[str, Any] | None:
    """What ``info`` shows of the odometry health record; None for stores built before it existed."""
    if not health:
        return None
    return {
        "degraded": bool(health.get("degraded")),
        "spans": [s.get("from_start_s") for s in health.get("spans", [])],
        "largest_correction_m": health.get("largest_correction_m"),
        "largest_correction_deg": health.get("largest_correction_deg"),
        "degraded_nodes": degraded_nodes,
    }


def _folder_identity(root: Path) -> tuple[int, int]:
    """(device, inode) of the store folder: an atomic replace gives the path a new inode."""
    try:
        st = os.stat(root)
    except OSError as exc:
        raise StoreError(f"cannot read the store folder {root}: {exc.strerror or exc}") from None
    return st.st_dev, st.st_ino


def _regular_file_inside(root: Path, path: Path, what: str) -> None:
    """Refuse ``path`` unless it is a regular file whose real location is inside ``root``."""
    real, top = path.resolve(), root.resolve()
    if top not in real.parents:
        raise StoreError(f"{path}: {what} resolves outside the store ({real}); refused")
    if not stat.S_ISREG(os.stat(real).st_mode):
        raise StoreError(f"{path}: {what} is not a regular file; refused")


def load_store(path: str | os.PathLike) -> Store:
    """Load and validate a store folder. Raises StoreError with a one-line reason."""
    root = Path(path)
    if not root.exists():
        raise StoreError(f"no store at {root}; build one with: datagraph build LOG -o {shlex.quote(str(root))}")
    if not root.is_dir():
        raise StoreError(f"{root} is a file, not a store folder; build one with: datagraph build LOG -o STORE")
    gfile = root / GRAPH_FILE
    if not gfile.exists():
        # A build writes into an empty folder, never into one holding other files.
        into = (
            shlex.quote(str(root)) if not any(root.iterdir()) else "NEW.datagraph (a new folder: this one holds files)"
        )
        raise StoreError(
            f"{root} is not a datagraph store: {GRAPH_FILE} is missing; build one with: datagraph build LOG -o {into}"
        )
    _regular_file_inside(root, gfile, GRAPH_FILE)
    size = gfile.stat().st_size
    if size > MAX_GRAPH_BYTES:
        raise StoreError(f"{gfile} is {size} bytes, over the {MAX_GRAPH_BYTES} byte limit; refused")
    try:
        raw = json.loads(gfile.read_bytes())
    except RecursionError:
        raise StoreError(f"{gfile} is nested too deeply to be a datagraph; refused") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise StoreError(f"{gfile} is not valid JSON ({exc}); the store is corrupt, rebuild it") from None
    if not isinstance(raw, dict):
        raise StoreError(f"{gfile} is not a datagraph (top level is not an object); rebuild the store")
    version = (raw.get("graph") or {}).get("format_version") if isinstance(raw.get("graph"), dict) else None
    if version is not None and (not isinstance(version, int) or isinstance(version, bool)):
        raise StoreError(f"{gfile}: format_version is {version!r}, not an integer; the store is corrupt, rebuild it")
    if isinstance(version, int) and version > FORMAT_VERSION:
        raise StoreError(
            f"{root} was written in store format {version}, newer than this datagraph reads "
            f"({FORMAT_VERSION}); upgrade datagraph"
        )
    try:
        data = GraphFile.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(x) for x in err["loc"])
        raise StoreError(
            f"{gfile} fails the store schema at {where}: {err['msg']} ({exc.error_count()} problem(s)); "
            "rebuild the store"
        ) from None
    ids = [n.id for n in data.nodes]
    if len(set(ids)) != len(ids):
        raise StoreError(f"{gfile} lists a node id twice; the store is corrupt, rebuild it")
    known = set(ids)
    for e in data.edges:
        if e.source not in known or e.target not in known:
            raise StoreError(f"{gfile}: edge {e.source}-{e.target} names a node that does not exist; rebuild the store")
    return Store(root, data)


class StoreWriter:
    """Builds a store in a temporary folder beside ``target`` and renames it into place on commit.

    The target may be absent, an empty folder, or (with ``force``) a folder that loads as a datagraph
    store; anything else is refused before anything is written. A symlinked target is written where
    the link points, and the link is kept.
    """

    def __init__(self, target: str | os.PathLike, force: bool = False) -> None:
        self.target = _writable_target(Path(target), force)
        self.target.parent.mkdir(parents=True, exist_ok=True)
        sweep_dead_builds(self.target)
        self.tmp = self.target.parent / f".{self.target.name}.tmp-{os.getpid()}"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        (self.tmp / "nodes").mkdir(parents=True)

    @property
    def nodes_dir(self) -> Path:
        return self.tmp / "nodes"

    def commit(self, graph_data: dict[str, Any]) -> Path:
        graph_data["graph"].setdefault("store_id", uuid.uuid4().hex)
        GraphFile.model_validate(graph_data)  # never write what we would refuse to read
        with open(self.tmp / GRAPH_FILE, "w") as f:
            json.dump(graph_data, f, indent=1, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        old = None
        if self.target.exists():
            old = self.target.parent / f".{self.target.name}.old-{os.getpid()}"
            os.replace(self.target, old)
        os.replace(self.tmp, self.target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.target

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.tmp.exists():
            self.abort()


def _writable_target(target: Path, force: bool) -> Path:
    """The folder a build may write to, or a StoreError saying what is in the way."""
    if target.is_symlink():
        target = target.resolve()
    if not target.exists():
        return target
    if not target.is_dir():
        raise StoreError(f"{target} is a file, not a store folder; choose another `output`", param="output")
    entries = sorted(p.name for p in target.iterdir())
    if not entries:
        return target
    if GRAPH_FILE not in entries:
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise StoreError(
            f"{target} is not a datagraph store (it holds {len(entries)} other entries: {shown}); "
            "refusing to replace it, choose another `output`"
        )
    try:
        load_store(target)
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
    return target


_LEFTOVER = re.compile(r"\.(?P<name>.+)\.(?:tmp|old)-(?P<pid>\d+)$")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_dead_builds(target: Path) -> list[Path]:
    """Remove the temporary folders (``.NAME.tmp-PID``, ``.NAME.old-PID``) that builds of ``target``
    left when they died: their process is gone. Returns what was removed."""
    removed: list[Path] = []
    parent = target.parent
    if not parent.is_dir():
        return removed
    for p in parent.iterdir():
        m = _LEFTOVER.match(p.name)
        if not m or m["name"] != target.name or int(m["pid"]) == os.getpid() or _alive(int(m["pid"])):
            continue
        if p.is_symlink() or not p.is_dir():
            p.unlink(missing_ok=True)
        else:
            shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def sha256_file(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()
