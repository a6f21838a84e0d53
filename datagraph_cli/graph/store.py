"""The datagraph store: a folder with ``graph.json``, ``nodes/*.ply`` and the trajectory.

Layout::

    STORE/
      graph.json        networkx node-link JSON (edges key "edges"); graph attributes = provenance
      nodes/<id>.ply    one binary PLY per node (nodes/0.ply, nodes/1.ply, ...), odometry frame, metres
      nodes/NNNNN_<camera>_<k>.jpg  camera keyframes of node NNNNN (five digits), k in time order
      trajectory.tum    every registered scan: t x y z qx qy qz qw (t in s, ns precision)
      trajectory.kitti  the same poses, 12 values (row-major 3x4) a line
      cache.sqlite      answers of earlier queries (created by the first query)

Writing (``graph.writer``) is atomic: everything goes into a temporary folder beside the target,
renamed at the end, under a lock; only what a store consists of is ever replaced.

Reading validates ``graph.json`` against a schema before use (finite numbers, typed provenance) and
refuses any graph.json or node cloud that is not a regular file inside the store: a symlink out of
the store or a FIFO is an error, never followed or read. A loaded store remembers the identity of its
folder; reading a node after the folder was replaced (a ``build --force`` during a query) raises
``StoreChangedError`` instead of mixing the old graph with the new clouds.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shlex
import stat
import threading
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
from pydantic import ValidationError

from datagraph_cli import jsonio
from datagraph_cli.errors import DatagraphError, StoreError
from datagraph_cli.formats.graph import (
    FORMAT_VERSION,
    CameraStatus,
    GraphFile,
    HealthSummary,
    LoopClosureSummary,
    NodeRecord,
    Provenance,
    StoreInfo,
)
from datagraph_cli.geometry.camera import CameraGeometry
from datagraph_cli.io.ply import parse_ply
from datagraph_cli.io.trajectory import quaternion_to_rotation, read_tum_values
from datagraph_cli.types import KeyframeImage, NodeSnapshot

GRAPH_FILE = "graph.json"
MAX_GRAPH_BYTES = 64 * 1024 * 1024
MAX_PLY_BYTES = 256 * 1024 * 1024


class StoreChangedError(StoreError):
    """The store folder was replaced (rebuilt) after it was loaded: its graph and clouds no longer match."""


def _components(graph) -> int:
    import networkx as nx

    return nx.number_connected_components(graph)


class Store:
    """A loaded datagraph store. ``graph`` is a networkx Graph with the node/edge attributes of graph.json."""

    def __init__(self, root: Path, data: GraphFile) -> None:
        self.root = root
        self.data = data
        self.provenance: Provenance = data.graph
        self.meta: dict[str, Any] = data.graph.model_dump()  # the same as plain data (networkx's graph attributes)
        self._identity = _folder_identity(root)
        self.nodes: dict[int, NodeRecord] = {n.id: n for n in data.nodes}
        # Each node's neighbours once, in the order of the edges (dicts as ordered sets: linear in edges).
        adjacent: dict[int, dict[int, None]] = {n: {} for n in self.nodes}
        for e in data.edges:
            adjacent[e.source][e.target] = None
            adjacent[e.target][e.source] = None
        self.neighbours: dict[int, list[int]] = {n: list(adj) for n, adj in adjacent.items()}
        self._near_index: Any = None  # (ids, KD-tree of horizontal positions), built on first use
        self._trajectory: tuple[np.ndarray, np.ndarray] | None = None  # (stamps, positions), read on first use
        self._trajectory_lock = threading.Lock()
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
                "or ask without the cache (`cache`)"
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
        data = self._node_bytes(node_id)
        points = parse_ply(data, f"node {node_id} ({self.nodes[node_id].ply})")
        self.check_unchanged()  # the folder may have been swapped while the file was read
        return points, hashlib.sha256(data).hexdigest()

    def node_digest(self, node_id: int) -> str:
        """The sha256 of the node's PLY bytes (its snapshot's ``content_hash``), without parsing it."""
        return hashlib.sha256(self._node_bytes(node_id)).hexdigest()

    def _node_bytes(self, node_id: int) -> bytes:
        """The node's PLY bytes; a file that is not a regular file (a FIFO would block), is over the size
        limit, is missing or cannot be read is refused with the reason."""
        self.check_unchanged()
        path = self.node_path(node_id)
        try:
            st = path.stat()
            if not stat.S_ISREG(st.st_mode):
                raise StoreError(f"node {node_id}: {self.nodes[node_id].ply} is not a regular file; refused")
            size = st.st_size
            if size > MAX_PLY_BYTES:
                raise StoreError(f"node {node_id}: {path.name} is {size} bytes, over the {MAX_PLY_BYTES} limit")
            return path.read_bytes()
        except FileNotFoundError:
            raise StoreError(
                f"node {node_id}: its cloud {self.nodes[node_id].ply} is missing; rebuild the store"
            ) from None
        except OSError as exc:
            raise StoreError(f"node {node_id}: cannot read {self.nodes[node_id].ply}: {exc.strerror or exc}") from None

    def snapshot(self, node_id: int) -> NodeSnapshot:
        rec = self.nodes[node_id]
        points, digest = self.load_points(node_id)
        near = self.nearby_nodes(node_id)
        return NodeSnapshot(
            node_id=node_id,
            position=np.array(rec.position),
            orientation=np.array(rec.orientation),
            points=points,
            content_hash=digest,
            extra={
                "neighbours": sorted(self.neighbours[node_id]),
                "scans": rec.scans,
                "degraded": rec.degraded,  # mapped (in part) from scans where the odometry was degraded
                "nearby_nodes": near,
                "stood_at": self.stood_at(node_id),  # where the robot stood for its scans
                # The nearby places' edges and state, and their snapshots and PLY digests read only when a
                # backend asks (the builtin analyst carries a body a nearby place measures whole).
                "nearby_edges": {n: sorted(self.neighbours[n]) for n in near},
                "nearby_degraded": sorted(n for n in near if self.nodes[n].degraded),
                "nearby_snapshot": self.snapshot,
                "nearby_digest": self.node_digest,
            },
            images=self.keyframes(node_id),
        )

    def keyframes(self, node_id: int) -> list[KeyframeImage]:
        """The node's camera keyframes (none for a store built without a camera); a file that resolves
        outside the store is refused."""
        out = []
        cameras: dict[str, CameraGeometry | str] = {}
        root = self.root.resolve()
        for k in self.nodes[node_id].keyframes:
            path = self.root / k.file
            real = path.resolve()
            if root not in real.parents:
                raise StoreError(f"node {node_id}: keyframe {k.file!r} resolves outside the store ({real}); refused")
            pose = np.eye(4)
            pose[:3, :3] = quaternion_to_rotation(k.orientation)
            pose[:3, 3] = k.position
            heading = math.degrees(math.atan2(pose[1, 0], pose[0, 0]))
            if k.topic not in cameras:  # one calibrated camera per topic, not one per keyframe
                cameras[k.topic] = self.camera_geometry(k.topic)
            geometry = cameras[k.topic]
            if not isinstance(geometry, str):
                geometry = geometry.at_size(k.width, k.height)
            out.append(
                KeyframeImage(
                    path,
                    k.file,
                    k.sha256,
                    k.width,
                    k.height,
                    k.topic,
                    k.camera,
                    k.stamp,
                    round(heading, 1),
                    k.frame_id,
                    pose=pose,
                    geometry=geometry,
                )
            )
        return out

    def camera_geometry(self, topic: str) -> CameraGeometry | str:
        """The calibrated camera of an image topic (its CameraInfo and extrinsic as graph.json holds
        them), or why there is none (a store built before they were read has neither)."""
        cam = self.data.graph.camera
        rec = next((t for t in cam.topics if t.topic == topic), None) if cam is not None else None
        if rec is None:
            return f"the store records no camera for {topic}"
        return CameraGeometry.of_topic(topic, rec.info, rec.extrinsic)

    @property
    def has_images(self) -> bool:
        """Whether any node has camera keyframes."""
        return any(rec.keyframes for rec in self.nodes.values())

    def stood_at(self, node_id: int) -> np.ndarray:
        """(K,2) where the robot stood for the node's scans: the trajectory's positions within its visits
        (empty when the store keeps no readable trajectory)."""
        with self._trajectory_lock:
            if self._trajectory is None:
                try:
                    stamps, values = read_tum_values(self.own_file("trajectory.tum"))
                    self._trajectory = (stamps / 1e9, values[:, :2])
                except (DatagraphError, OSError, ValueError):
                    self._trajectory = (np.zeros(0), np.zeros((0, 2)))
        stamps, xy = self._trajectory
        keep = np.zeros(len(stamps), dtype=bool)
        for t0, t1 in self.nodes[node_id].visits:
            keep |= (stamps >= t0 - 1e-3) & (stamps <= t1 + 1e-3)
        return xy[keep]

    def nearby_nodes(self, node_id: int, radius: float = 12.0) -> dict[int, list[float]]:
        """Other nodes within ``radius`` m (horizontal) of this one: their snapshots overlap this one's."""
        if self._near_index is None:
            from scipy.spatial import cKDTree

            ids = list(self.nodes)
            xy = np.array([self.nodes[i].position[:2] for i in ids], dtype=float).reshape(-1, 2)
            self._near_index = (ids, cKDTree(xy))
        ids, tree = self._near_index
        found = sorted(tree.query_ball_point(self.nodes[node_id].position[:2], radius))
        return {ids[k]: list(self.nodes[ids[k]].position) for k in found if ids[k] != node_id}

    # -- summary -------------------------------------------------------------------------------
    def info(self) -> StoreInfo:
        """The store summed up: counts, extent, provenance (``datagraph info``)."""
        pos = np.array([n.position for n in self.data.nodes]) if self.nodes else np.zeros((0, 3))
        kinds: dict[str, int] = {}
        for e in self.data.edges:
            kinds[e.kind] = kinds.get(e.kind, 0) + 1
        m = self.provenance
        return StoreInfo(
            store=str(self.root),
            nodes=len(self.nodes),
            edges=len(self.data.edges),
            edges_by_kind=kinds,
            components=_components(self.graph) if self.nodes else 0,
            extent_m=tuple((pos.max(axis=0) - pos.min(axis=0)).round(3).tolist()) if len(pos) else (0.0, 0.0, 0.0),
            path_length_m=m.path_length_m,
            scans=m.scans,
            time_span=m.time_span,
            duration_s=m.duration_s,
            log=m.log,
            topic=m.topic,
            points=int(sum(n.points for n in self.data.nodes)),
            truncated=m.truncated,
            format_version=m.format_version,
            datagraph_version=m.datagraph_version,
            store_id=m.store_id,
            loop_closure=LoopClosureSummary.of(m.loop_closure),
            odometry_health=HealthSummary.of(m.odometry_health, self.degraded_nodes()),
            camera_topics=[t.topic for t in m.camera.topics] if m.camera is not None else [],
            keyframes=sum(len(n.keyframes) for n in self.data.nodes),
            cameras=[
                CameraStatus(
                    topic=t.topic,
                    keyframes=t.keyframes,
                    calibrated=t.info is not None,
                    extrinsic=t.extrinsic.source if t.extrinsic is not None else None,
                    choice=t.choice,
                )
                for t in (m.camera.topics if m.camera is not None else [])
            ],
        )

    def degraded_nodes(self) -> list[int]:
        """Ids of the nodes built (in part) from scans where the odometry was degraded."""
        return [n.id for n in self.data.nodes if n.degraded]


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
    text = gfile.read_bytes()
    try:
        raw = jsonio.loads(text)
    except jsonio.NonFiniteNumber as exc:
        _refuse_non_finite(gfile, text, exc)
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


def _refuse_non_finite(gfile: Path, text: bytes, exc: jsonio.NonFiniteNumber) -> NoReturn:
    """A NaN or Infinity in graph.json: a StoreError naming the field where the schema declares it."""
    try:
        GraphFile.model_validate(json.loads(text))
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise StoreError(
            f"{gfile} fails the store schema at {where}: {first['msg']} ({exc}); rebuild the store"
        ) from None
    except (ValueError, RecursionError):
        pass
    raise StoreError(f"{gfile} is not valid JSON ({exc}); the store is corrupt, rebuild it") from None


def sha256_file(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()
