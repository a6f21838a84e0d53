"""The ground truth of a store: its scene file, the odometry frame aligned to it, and who owns what.

The simulator (``datagraph simulate``) writes beside each log a scene file (``<stem>_scene.json``:
rooms and the corridor as boxes, every labelled object with its box) and a ground-truth trajectory
(``<stem>_gt.tum``), both in the first scan's sensor frame. ``load_truth`` reads them for a store:

1. **The right log.** A scene that records its log's sha256 (``log_sha256``) must name the log the
   store was built from; older scenes carry no hash, and then the alignment below is the check.
2. **Alignment.** The store's trajectory (KISS-ICP, stamped at the end of each sweep) is paired with
   the ground truth interpolated to the same stamps and aligned to it by Umeyama (rotation and
   translation). A residual above ``max(MAX_RESIDUAL_M, MAX_RESIDUAL_FRACTION * path length)`` means
   the scene is not this log's (or the odometry failed): refused.
   **Where each node is.** A node's pose is that of one of its scans, so its true position is the
   ground truth at that scan's stamp: drift does not move a node in the truth. Each node also gets
   its local transform (its ground-truth pose times the inverse of its odometry pose), which takes a
   point of its cloud (a detection) into the ground-truth frame without the drift accumulated before
   it; the global Umeyama transform serves a node whose scan is not found in the trajectory.
3. **Spaces.** Each node stands in one space: the room whose box holds its position, else the
   corridor, else the nearest box (a node in a doorway). Each object's space is its ``room``'s (null:
   the corridor). A room's space is its ``space`` when it has one (a hall's two halves share one).
4. **Ownership.** An object is owned by the nearest node (horizontally) standing in its space, the
   rule the builtin analyst counts by: one object, one node. An object in a space no node stands in
   (a room seen only through its door) is owned by none: a node that reports it is neither right nor
   wrong (``node_truth`` gives None there), and counts leave it out.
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
WARN_RESIDUAL_M = 0.5
DEFAULT_SNAPSHOT_RADIUS = 5.0


@dataclass(frozen=True)
class TruthObject:
    """A labelled object of the scene: ground-truth frame (the first scan's), metres."""

    index: int
    label: str
    room: int | None
    center: tuple[float, float, float]
    size: tuple[float, float, float]


@dataclass
class Truth:
    """A store's ground truth: aligned node positions, their spaces, the objects and their owners."""

    scene_path: Path
    gt_path: Path
    objects: list[TruthObject]
    node_xyz: dict[int, np.ndarray]  # ground-truth frame
    node_space: dict[int, int | None]  # room index, None: the corridor
    owner: dict[int, int | None]  # object index -> node id (None: no node stands in its space)
    rotation: np.ndarray  # odometry -> ground truth, whole trajectory: x_gt = R @ x_odom + t
    translation: np.ndarray
    residual_m: float  # RMSE of the aligned trajectory
    pairs: int
    log_checked: bool  # the scene's log hash matched the store's (False: the scene records none)
    snapshot_radius: float = DEFAULT_SNAPSHOT_RADIUS
    warnings: list[str] = field(default_factory=list)
    local: dict[int, np.ndarray] = field(default_factory=dict)  # node -> 4x4 odometry -> ground truth near it

    @property
    def labels(self) -> set[str]:
        return {o.label for o in self.objects}

    def matching(self, labels: Collection[str]) -> list[TruthObject]:
        return [o for o in self.objects if o.label in labels]

    def owners(self, labels: Collection[str]) -> set[int]:
        """The nodes that own at least one object with one of the labels."""
        return {n for o in self.matching(labels) if (n := self.owner[o.index]) is not None}

    def node_truth(self, node: int, labels: Collection[str]) -> bool | None:
        """True: the node owns such an object; None: it owns none but one nobody owns lies within its
        snapshot (it may see it; neither answer is wrong); False otherwise."""
        if node in self.owners(labels):
            return True
        here = self.node_xyz[node][:2]
        for o in self.matching(labels):
            if self.owner[o.index] is None and np.hypot(*(np.asarray(o.center[:2]) - here)) <= self.snapshot_radius:
                return None
        return False

    def to_truth_frame(self, xyz: Any, node: int | None = None) -> np.ndarray:
        """A point (or (N,3) points) in the odometry frame, in the ground-truth frame: through the
        local transform of ``node`` (the node that saw it) when it has one, else the global one."""
        p = np.asarray(xyz, dtype=np.float64)
        T = self.local.get(node) if node is not None else None
        if T is not None:
            return p @ T[:3, :3].T + T[:3, 3]
        return p @ self.rotation.T + self.translation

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


def _read_scene(path: Path) -> SceneFile:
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
        return SceneFile.model_validate(json.loads(text))
    except ValueError as exc:  # not JSON, or not the scene schema (a ValidationError)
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
    scene = _read_scene(scene_path)
    warnings: list[str] = []

    store_sha = _log_sha256(store)
    if scene.log_sha256 and store_sha and scene.log_sha256 != store_sha:
        raise InputError(
            f"the scene {scene_path} belongs to another log (sha256 {scene.log_sha256[:12]}; this store was "
            f"built from {store_sha[:12]}): give the scene written beside this store's log",
            param="scene",
        )
    log_checked = bool(scene.log_sha256 and store_sha)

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
    est_xyz = est_poses[inside, :3, 3]
    gt_xyz = interpolate_poses(gt_stamps, gt_poses, est_stamps[inside])[:, :3, 3]
    R, t, _ = align_umeyama(est_xyz, gt_xyz)
    residual = float(np.sqrt((((est_xyz @ R.T + t) - gt_xyz) ** 2).sum(axis=1).mean()))
    path_len = float(np.linalg.norm(np.diff(gt_xyz, axis=0), axis=1).sum())
    limit = max(MAX_RESIDUAL_M, MAX_RESIDUAL_FRACTION * path_len)
    if residual > limit:
        raise InputError(
            f"the store's trajectory does not align with {gt_path.name} ({residual:.2f} m RMSE after alignment, "
            f"more than {limit:.2f} m): the scene {scene_path} belongs to another log, or the odometry failed",
            param="scene",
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
        TruthObject(i, o.label, o.room, tuple(map(float, o.center)), tuple(map(float, o.size)))  # type: ignore[arg-type]
        for i, o in enumerate(scene.objects)
    ]
    owner: dict[int, int | None] = {}
    for o in objects:
        space = _space(scene, o.room)
        here = [n for n, s in node_space.items() if s == space]
        c = np.asarray(o.center[:2])
        owner[o.index] = min(here, key=lambda n: (float(np.hypot(*(node_xyz[n][:2] - c))), n)) if here else None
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
    )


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
