"""The ground truth of a store: its scene file, the odometry frame aligned to it, what each node sees.

The simulator (``datagraph simulate``) writes beside each log a scene file (``<stem>_scene.json``:
rooms and the corridor as boxes, every labelled object with its box) and a ground-truth trajectory
(``<stem>_gt.tum``), both in the first scan's sensor frame. ``load_truth`` reads them for a store:

1. **The right log.** A scene that records its log's sha256 (``log_sha256``) must name the log the
   store was built from. Older scenes carry no hash: then the scan count the scene records must be
   the store's, the ground truth must span the store's trajectory, the alignment below must be
   tighter (``UNCHECKED_MAX_RESIDUAL_M``), and a warning says the log could not be checked.
2. **Alignment.** The store's trajectory (KISS-ICP, stamped at the end of each sweep) is paired with
   the ground truth interpolated to the same stamps and aligned to it by Umeyama (rotation and
   translation). A residual above ``max(MAX_RESIDUAL_M, MAX_RESIDUAL_FRACTION * path length)`` means
   the scene is not this log's (or the odometry failed): refused.
   **Where each node is.** A node's pose is that of one of its scans, so its true position is the
   ground truth at that scan's stamp: drift does not move a node in the truth. Each node also gets
   its local transform (its ground-truth pose times the inverse of its odometry pose), which takes a
   point of its cloud (a detection) into the ground-truth frame without the drift accumulated before
   it; the global Umeyama transform serves a node whose scan is not found in the trajectory.
3. **What a node sees.** Each node's snapshot (its PLY), carried into the ground truth by its own
   transform, is tested against every object's box (grown by ``BOX_MARGIN_M`` for the noise, its
   bottom raised by as much so that the floor under it does not count): a node **sees** an object
   when at least ``SEEN_POINTS`` of its points lie in the box, the evidence a model shown that
   snapshot has; it **glimpses** one with fewer (neither a yes nor a no about it is wrong there).
   How much of the object it sees is reported beside: the share of the object's long side
   (``SPAN_SLICE_M`` slices) that holds its points (``span_in``). Under ``SEEN_WHOLE`` the node sees
   it **in part** (a body's near half, its far half in the shadow): a miss there is reported apart
   (``missed_in_part_nodes``), since no one shown that snapshot can measure the whole object.
4. **Ownership, for counting only.** An object is owned by the nearest node (horizontally) that sees
   it: one object, one node, so that a count counts each once. An object no node sees is owned by
   none, and counts leave it out (``in_scene`` still counts it). Each node also stands in one space
   (``node_space``: the room whose box holds it, else the corridor, else the nearest box), reported
   beside the figures. From the same spaces: the rooms the robot entered where no node stands
   (``rooms_without_node``) and the nearest two nodes of one space (``closest_same_space``), the
   place rule's figures, measured where the ground truth had each node so that drift moves no node
   out of its room.
"""

from __future__ import annotations

import json
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from datagraph_cli.errors import InputError
from datagraph_cli.formats.scene import Box, SceneFile
from datagraph_cli.graph.store import Store
from datagraph_cli.io.trajectory import align_umeyama, interpolate_poses, read_tum

MAX_RESIDUAL_M = 1.5
MAX_RESIDUAL_FRACTION = 0.03
"""A store whose trajectory stays further than this (RMSE after alignment) from the ground truth is
not the scene's log, or its odometry failed; either way node truth would be guesswork."""
UNCHECKED_MAX_RESIDUAL_M = 0.15
"""The bound instead when the log cannot be checked (the scene or the store records no log hash): the
trajectories' fit is then the check, so it must be close. The sample's own scene aligns to 0.06 m;
scenes of other 8-room buildings, driven the same way, to 0.19-0.38 m."""
UNCHECKED_MIN_COVER = 0.95
"""Without a log hash the ground truth must also span this share of the store's poses."""
WARN_RESIDUAL_M = 0.5
DEFAULT_SNAPSHOT_RADIUS = 5.0
SEEN_POINTS = 20
"""A node sees an object when this many of its snapshot's points lie in the object's box: enough for a
model to tell what it is (a person at 5 m on a 16-beam sensor leaves a few dozen)."""
SEEN_WHOLE = 0.8
"""A node sees an object whole when its points reach over this share of the object's long side."""
SPAN_SLICE_M = 0.1
"""The slices along an object's long side that ``span_in`` counts."""
BOX_MARGIN_M = 0.06
"""An object's box is grown by this much each way (range noise, the drift within a node), and its
bottom raised by as much: the floor it stands on is not the object."""


@dataclass(frozen=True)
class TruthObject:
    """A labelled object of the scene: ground-truth frame (the first scan's), metres."""

    index: int
    label: str
    room: int | None
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0  # the box's rotation about z (its size is along its own axes)


@dataclass
class Truth:
    """A store's ground truth: aligned node positions, what each node sees, the objects and their owners."""

    scene_path: Path
    gt_path: Path
    objects: list[TruthObject]
    node_xyz: dict[int, np.ndarray]  # ground-truth frame
    node_space: dict[int, int | None]  # room index, None: the corridor
    owner: dict[int, int | None]  # object index -> node id (None: no node sees it)
    rotation: np.ndarray  # odometry -> ground truth, whole trajectory: x_gt = R @ x_odom + t
    translation: np.ndarray
    residual_m: float  # RMSE of the aligned trajectory
    pairs: int
    log_checked: bool  # the scene's log hash matched the store's (False: the scene records none)
    snapshot_radius: float = DEFAULT_SNAPSHOT_RADIUS
    warnings: list[str] = field(default_factory=list)
    local: dict[int, np.ndarray] = field(default_factory=dict)  # node -> 4x4 odometry -> ground truth near it
    points_in: dict[int, dict[int, int]] = field(default_factory=dict)  # node -> object index -> points in its box
    span_in: dict[int, dict[int, float]] = field(default_factory=dict)  # node -> object index -> share of its long side
    entered: dict[int, str] = field(default_factory=dict)  # space -> the names of the rooms the robot entered there

    def rooms_without_node(self) -> list[str]:
        """The rooms the robot entered (the scene's ``visited``) in whose space no node stands, by name."""
        held = set(self.node_space.values())
        return sorted(name for space, name in self.entered.items() if space not in held)

    def closest_same_space(self) -> tuple[float, int, int] | None:
        """(horizontal distance m, node, node): the nearest two nodes standing in one space (a room, a
        hall, the corridor); None when no space holds two."""
        best = None
        nodes = sorted(self.node_xyz)
        for i, a in enumerate(nodes):
            for b in nodes[i + 1 :]:
                if self.node_space[a] == self.node_space[b]:
                    d = float(np.hypot(*(self.node_xyz[a][:2] - self.node_xyz[b][:2])))
                    if best is None or d < best[0]:
                        best = (d, a, b)
        return best

    @property
    def labels(self) -> set[str]:
        return {o.label for o in self.objects}

    @property
    def seen_labels(self) -> set[str]:
        """The labels of the objects some node sees: what the datagraph can answer about."""
        return {o.label for o in self.objects if self.owner.get(o.index) is not None}

    def matching(self, labels: Collection[str]) -> list[TruthObject]:
        return [o for o in self.objects if o.label in labels]

    def seen_by(self, node: int, labels: Collection[str]) -> list[TruthObject]:
        """The objects with one of the labels that the node sees (``SEEN_POINTS`` in their box)."""
        counts = self.points_in.get(node, {})
        return [o for o in self.matching(labels) if counts.get(o.index, 0) >= SEEN_POINTS]

    def seers(self, labels: Collection[str]) -> set[int]:
        """The nodes that see at least one object with one of the labels."""
        return {n for n in self.node_xyz if self.seen_by(n, labels)}

    def owners(self, labels: Collection[str]) -> set[int]:
        """The nodes that own at least one object with one of the labels (counting)."""
        return {n for o in self.matching(labels) if (n := self.owner[o.index]) is not None}

    def node_truth(self, node: int, labels: Collection[str]) -> bool | None:
        """True: the node sees such an object; None: it only glimpses one (a few of its points lie in
        the box: neither answer is wrong); False otherwise."""
        if self.seen_by(node, labels):
            return True
        counts = self.points_in.get(node, {})
        if any(counts.get(o.index, 0) > 0 for o in self.matching(labels)):
            return None
        return False

    def seen_in_part(self, node: int, labels: Collection[str]) -> bool:
        """Whether the node sees such objects (``seen_by``), each of them only in part: its points reach
        over less than ``SEEN_WHOLE`` of the object's long side."""
        seen = self.seen_by(node, labels)
        spans = self.span_in.get(node, {})
        return bool(seen) and all(spans.get(o.index, 1.0) < SEEN_WHOLE for o in seen)

    def to_truth_frame(self, xyz: Any, node: int | None = None) -> np.ndarray:
        """A point (or (N,3) points) in the odometry frame, in the ground-truth frame: through the
        local transform of ``node`` (the node that saw it) when it has one, else the global one."""
        p = np.asarray(xyz, dtype=np.float64)
        T = self.local.get(node) if node is not None else None
        if T is not None:
            return p @ T[:3, :3].T + T[:3, 3]
        return p @ self.rotation.T + self.translation

    def to_odometry_frame(self, xyz: Any, node: int | None = None) -> np.ndarray:
        """The inverse of ``to_truth_frame``: a ground-truth point as the node's cloud has it."""
        p = np.asarray(xyz, dtype=np.float64)
        T = self.local.get(node) if node is not None else None
        if T is not None:
            return (p - T[:3, 3]) @ T[:3, :3]
        return (p - self.translation) @ self.rotation

    def distance_to(self, node: int, obj: TruthObject) -> float:
        """Horizontal distance from a node's (aligned) position to an object's box (0 inside it)."""
        c, half = np.asarray(obj.center[:2]), np.asarray(obj.size[:2]) / 2
        gap = np.maximum(np.abs(self.node_xyz[node][:2] - c) - half, 0.0)
        return float(np.hypot(*gap))


def default_scene_path(store: Store) -> Path | None:
    """``<log stem>_scene.json`` beside the log the store was built from, when the store names it."""
    log = store.provenance.log.path
    if not isinstance(log, str) or not log:
        return None
    p = Path(log)
    return p.with_name(p.stem + "_scene.json")


def read_scene(path: Path) -> SceneFile:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(
            f"no scene file {path}: give the `scene` the simulator wrote beside the log (<log>_scene.json)",
            param="scene",
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or exc
        raise InputError(f"cannot read the scene file {path}: {reason}", param="scene") from None
    try:
        # plain json.loads: a NaN or Infinity reaches the typed model, which refuses it naming the field
        return SceneFile.model_validate(json.loads(text))
    except RecursionError:
        raise InputError(f"{path} is nested too deeply to be a simulator scene file", param="scene") from None
    except ValueError as exc:  # not JSON, or the schema fails (ValidationError)
        first = exc.errors()[0] if isinstance(exc, ValidationError) else None
        loc = ".".join(map(str, first["loc"])) if first else ""
        where = ((loc + ": " if loc else "") + first["msg"]) if first else str(exc)
        raise InputError(f"{path} is not a simulator scene file ({where})", param="scene") from None


def _log_sha256(store: Store) -> str | None:
    sha = store.provenance.log.sha256
    return sha if isinstance(sha, str) and sha else None


def _space_of(xy: np.ndarray, scene: SceneFile) -> int | None:
    """The space of the room whose box holds the point, else the corridor (None), else the nearest box's."""
    boxes: list[tuple[int | None, Box]] = [(r.index, r) for r in scene.rooms] + [(None, scene.corridor)]
    best, best_d = None, float("inf")
    for key, b in boxes:
        gap = np.maximum(np.maximum(np.asarray(b.min[:2]) - xy, xy - np.asarray(b.max[:2])), 0.0)
        d = float(np.hypot(*gap))
        if d == 0.0 and key is not None:
            return _space(scene, key)
        if d < best_d - 1e-9 or (d == best_d and key is None):
            best, best_d = key, d
    return _space(scene, best)


def _space(scene: SceneFile, room: int | None) -> int | None:
    """A room's open space: its ``space`` (a hall's two halves are one), else its own index."""
    if room is None:
        return None
    rec = next((r for r in scene.rooms if r.index == room), None)
    return room if rec is None or rec.space is None else rec.space


def load_truth(store: Store, scene_path: str | Path | None = None, gt_path: str | Path | None = None) -> Truth:
    """The store's ground truth from a simulator scene file (default: beside the store's log) and its
    ground-truth trajectory (default: the ``gt`` it names, else ``<stem>_gt.tum`` beside it)."""
    if scene_path is None:
        scene_path = default_scene_path(store)
        if scene_path is None or not scene_path.is_file():
            raise InputError(
                "no scene file given and none beside the store's log: give the `scene` the simulator wrote "
                "(<log>_scene.json)",
                param="scene",
            )
    scene_path = Path(scene_path)
    scene = read_scene(scene_path)
    warnings: list[str] = []

    store_sha = _log_sha256(store)
    if scene.log_sha256 and store_sha and scene.log_sha256 != store_sha:
        raise InputError(
            f"the scene {scene_path} belongs to another log (sha256 {scene.log_sha256[:12]}; this store was "
            f"built from {store_sha[:12]}): give the scene written beside this store's log",
            param="scene",
        )
    log_checked = bool(scene.log_sha256 and store_sha)
    unchecked = "the scene records no log hash" if not scene.log_sha256 else "the store records no hash of its log"
    read = store.provenance.scans.read
    if not log_checked and scene.summary is not None and None not in (scene.summary.scans, read):
        if scene.summary.scans != read:
            raise InputError(
                f"the scene {scene_path} records {scene.summary.scans} scans, this store read {read}: it belongs "
                "to another log; give the scene written beside this store's log",
                param="scene",
            )

    if gt_path is None:
        # beside the scene under the simulator's naming, else the name the scene recorded (files renamed
        # together keep the first; a scene renamed alone, the second)
        stem = scene_path.name.removesuffix("_scene.json") if scene_path.name.endswith("_scene.json") else None
        candidates = [scene_path.with_name(f"{stem or scene_path.stem}_gt.tum")]
        if scene.gt:
            candidates.append(scene_path.with_name(Path(scene.gt).name))
        gt_path = next((c for c in candidates if c.is_file()), candidates[0])
    gt_path = Path(gt_path)
    if not gt_path.is_file():
        raise InputError(
            f"no ground-truth trajectory {gt_path} beside the scene: give `gt` (the <log>_gt.tum)", param="gt"
        )
    gt_stamps, gt_poses = read_tum(gt_path)
    if len(gt_stamps) < 2 or np.any(np.diff(gt_stamps) <= 0):
        raise InputError(
            f"{gt_path} is not a ground-truth trajectory: it needs 2 or more poses in increasing time order",
            param="gt",
        )
    try:
        est_stamps, est_poses = read_tum(store.own_file("trajectory.tum"))
    except InputError as exc:
        raise InputError(f"cannot read the store's trajectory: {exc}", param="store") from None
    inside = (est_stamps >= gt_stamps[0]) & (est_stamps <= gt_stamps[-1])
    if inside.sum() < 3:
        raise InputError(
            f"the store's trajectory and {gt_path.name} share no time span: the scene {scene_path} belongs to "
            "another log; give the scene written beside this store's log",
            param="scene",
        )
    if not log_checked and inside.sum() < UNCHECKED_MIN_COVER * len(est_stamps):
        raise InputError(
            f"{unchecked} and {gt_path.name} covers {int(inside.sum())} of the store's {len(est_stamps)} poses: "
            f"it belongs to another log; give the scene written beside this store's log",
            param="scene",
        )
    est_xyz = est_poses[inside, :3, 3]
    gt_xyz = interpolate_poses(gt_stamps, gt_poses, est_stamps[inside])[:, :3, 3]
    R, t, _ = align_umeyama(est_xyz, gt_xyz)
    residual = float(np.sqrt((((est_xyz @ R.T + t) - gt_xyz) ** 2).sum(axis=1).mean()))
    path_len = float(np.linalg.norm(np.diff(gt_xyz, axis=0), axis=1).sum())
    limit = max(MAX_RESIDUAL_M, MAX_RESIDUAL_FRACTION * path_len) if log_checked else UNCHECKED_MAX_RESIDUAL_M
    if residual > limit:
        bound = "" if log_checked else ", the bound for a scene without a log hash"
        raise InputError(
            f"the store's trajectory does not align with {gt_path.name} ({residual:.2f} m RMSE after alignment, "
            f"more than {limit:.2f} m{bound}): the scene {scene_path} belongs to another log, or the odometry "
            "failed",
            param="scene",
        )
    if not log_checked:
        warnings.append(
            f"{unchecked}: the store could not be checked against its log, only by its trajectory "
            f"({residual:.2f} m RMSE after alignment) and scan count; a scene `datagraph simulate` writes now "
            "records the hash"
        )
    if residual > WARN_RESIDUAL_M:
        warnings.append(
            f"the store's trajectory is {residual:.2f} m (RMSE) from the ground truth after alignment: "
            "the odometry drifted, so clouds of places visited twice may be smeared (each node is scored "
            "where the ground truth had it)"
        )

    local = _local_transforms(store, est_stamps, est_poses, gt_stamps, gt_poses)
    node_xyz = {}
    for nid, rec in store.nodes.items():
        T = local.get(nid)
        p = np.asarray(rec.position, dtype=np.float64)
        node_xyz[nid] = p @ T[:3, :3].T + T[:3, 3] if T is not None else p @ R.T + t
    node_space = {nid: _space_of(xyz[:2], scene) for nid, xyz in node_xyz.items()}
    objects = [
        TruthObject(i, o.label, o.room, tuple(map(float, o.center)), tuple(map(float, o.size)), float(o.yaw or 0.0))  # type: ignore[arg-type]
        for i, o in enumerate(scene.objects)
    ]
    points_in, span_in = {}, {}
    for nid in store.nodes:
        T = local.get(nid)
        if T is None:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
        points, _ = store.load_points(nid)
        points_in[nid], span_in[nid] = points_in_boxes(points @ T[:3, :3].T + T[:3, 3], objects)
    owner: dict[int, int | None] = {}
    for o in objects:
        seeing = [n for n, counts in points_in.items() if counts.get(o.index, 0) >= SEEN_POINTS]
        c = np.asarray(o.center[:2])
        owner[o.index] = min(seeing, key=lambda n: (float(np.hypot(*(node_xyz[n][:2] - c))), n)) if seeing else None
    seg = store.provenance.segmentation
    radius = seg.snapshot_radius if seg is not None else None
    return Truth(
        scene_path=scene_path,
        gt_path=gt_path,
        objects=objects,
        node_xyz=node_xyz,
        node_space=node_space,
        owner=owner,
        rotation=R,
        translation=t,
        residual_m=residual,
        pairs=int(inside.sum()),
        log_checked=log_checked,
        snapshot_radius=float(radius) if isinstance(radius, (int, float)) and radius > 0 else DEFAULT_SNAPSHOT_RADIUS,
        warnings=warnings,
        local=local,
        points_in=points_in,
        span_in=span_in,
        entered=_entered(scene),
    )


def _entered(scene: SceneFile) -> dict[int, str]:
    """Space -> the names (joined by '+') of the rooms the robot entered in it."""
    names: dict[int, list[str]] = {}
    for r in scene.rooms:
        space = _space(scene, r.index)
        if r.visited and space is not None:
            names.setdefault(space, []).append(r.name or str(r.index))
    return {space: "+".join(n) for space, n in names.items()}


def points_in_boxes(points: np.ndarray, objects: list[TruthObject]) -> tuple[dict[int, int], dict[int, float]]:
    """Object index -> how many of the points (ground-truth frame) lie in its box, grown by
    ``BOX_MARGIN_M`` with its bottom raised as much (objects with none are left out); and for the same
    objects, the share of the box's long side whose ``SPAN_SLICE_M`` slices hold any of them."""
    counts: dict[int, int] = {}
    spans: dict[int, float] = {}
    if not len(points) or not objects:
        return counts, spans
    lo_xy, hi_xy = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    centres = np.array([o.center[:2] for o in objects])
    reach = np.array([np.hypot(o.size[0], o.size[1]) / 2 for o in objects]) + BOX_MARGIN_M
    near = ((centres + reach[:, None] >= lo_xy) & (centres - reach[:, None] <= hi_xy)).all(axis=1)
    for k in np.flatnonzero(near):  # only the objects within the cloud's extent can hold its points
        o = objects[k]
        c, half = np.asarray(o.center), np.asarray(o.size) / 2
        d = points - c
        if o.yaw:
            cos, sin = np.cos(o.yaw), np.sin(o.yaw)  # into the box's own axes
            d = np.column_stack([cos * d[:, 0] + sin * d[:, 1], -sin * d[:, 0] + cos * d[:, 1], d[:, 2]])
        inside = (np.abs(d[:, 0]) <= half[0] + BOX_MARGIN_M) & (np.abs(d[:, 1]) <= half[1] + BOX_MARGIN_M)
        inside &= (d[:, 2] >= -half[2] + BOX_MARGIN_M) & (d[:, 2] <= half[2] + BOX_MARGIN_M)
        n = int(np.count_nonzero(inside))
        if n:
            counts[o.index] = n
            axis = 0 if abs(half[0]) >= abs(half[1]) else 1  # the long side (a wall-mounted box's depth may be < 0)
            length = 2 * abs(half[axis])
            slices = max(1, int(np.ceil(length / SPAN_SLICE_M)))
            at = np.clip(((d[inside, axis] + length / 2) / length * slices).astype(int), 0, slices - 1)
            spans[o.index] = round(len(np.unique(at)) / slices, 3)
    return counts, spans


def _local_transforms(store: Store, est_stamps, est_poses, gt_stamps, gt_poses) -> dict[int, np.ndarray]:
    """node -> the 4x4 transform from the odometry frame to the ground truth at the node's own scan
    (the trajectory pose its position is, within a millimetre), for the nodes whose scan is found."""
    xyz = est_poses[:, :3, 3]
    out = {}
    for nid, rec in store.nodes.items():
        d = np.linalg.norm(xyz - np.asarray(rec.position, dtype=np.float64), axis=1)
        k = int(np.argmin(d))
        if d[k] <= 1e-3 and gt_stamps[0] <= est_stamps[k] <= gt_stamps[-1]:
            T_gt = interpolate_poses(gt_stamps, gt_poses, est_stamps[k : k + 1])[0]
            out[nid] = T_gt @ np.linalg.inv(est_poses[k])
    return out
