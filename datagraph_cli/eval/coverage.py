"""Image coverage: how many of the objects the lidar snapshots see are in a photograph of a node that sees them.

For a store built with a camera from ``datagraph simulate --camera``, each keyframe is looked at again
through the simulator's own camera model (``sim.camera``: the pinhole, its mount on the lidar) from
where the robot truly was at the keyframe's stamp (the ground-truth trajectory), in the building the
scene's parameters rebuild (``sim.simulate.scene_of``), with the ray caster the images were rendered
with, walls and furniture occluding. An object is **in** a keyframe when at least ``MIN_RAYS`` rays
through every ``RAY_STEP``-th pixel end on it (about 30 pixels of a 320 x 240 image).

Coverage is the share of the objects some node sees (``eval.truth``: ``SEEN_POINTS`` lidar points in
its box) that are in at least one keyframe of a node that sees them: what a vision model asked about
that node could find in its photographs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from datagraph_cli.eval.truth import SEEN_POINTS, Truth
from datagraph_cli.graph.store import Store
from datagraph_cli.io.trajectory import interpolate_poses, read_tum

RAY_STEP = 4  # rays through every 4th pixel of every 4th row: 80 x 60 of a 320 x 240 frame
MIN_RAYS = 2  # ... of which this many on an object: it is in the picture, not a sliver of it


@dataclass
class ImageCoverage:
    """Objects seen by the lidar snapshots, those also in a keyframe of a node that sees them, by label."""

    keyframes: int
    seen: int
    covered: int
    by_label: dict[str, tuple[int, int]] = field(default_factory=dict)  # label -> (covered, seen)
    missed: list[int] = field(default_factory=list)  # object indices seen but in no keyframe

    @property
    def share(self) -> float | None:
        return round(self.covered / self.seen, 4) if self.seen else None

    def to_json(self) -> dict[str, Any]:
        return {
            "keyframes": self.keyframes,
            "objects_seen": self.seen,
            "objects_in_keyframes": self.covered,
            "coverage": self.share,
            "by_label": {k: {"in_keyframes": c, "seen": n} for k, (c, n) in sorted(self.by_label.items())},
            "missed_objects": self.missed,
        }


def image_coverage(store: Store, truth: Truth, scene: Any) -> ImageCoverage | None:
    """The store's image coverage against the scene file ``scene`` (``formats.scene.SceneFile``), or
    None: no keyframes, or a scene without a camera (not ``simulate --camera``)."""
    if not store.has_images or scene.camera is None or scene.frames is None or scene.frames.T_world_first_scan is None:
        return None
    from datagraph_cli.sim.camera import CameraRenderer, PinholeCamera
    from datagraph_cli.sim.raycast import RayCaster
    from datagraph_cli.sim.simulate import scene_of

    cam = scene.camera
    camera = PinholeCamera(width=cam.width, height=cam.height, hfov_deg=cam.hfov_deg, mount=tuple(cam.mount_m))
    building = scene_of(scene.parameters)
    renderer = CameraRenderer(building, RayCaster(building), camera)
    T_world_first = np.asarray(scene.frames.T_world_first_scan, dtype=np.float64)
    gt_stamps, gt_poses = read_tum(truth.gt_path)
    in_node: dict[int, set[int]] = {}  # node -> objects in its keyframes
    keyframes = 0
    for nid, rec in store.nodes.items():
        for k in rec.keyframes:
            stamp = np.array([round(k.stamp * 1e9)], dtype=np.int64)
            if not gt_stamps[0] <= stamp[0] <= gt_stamps[-1]:
                continue
            lidar = T_world_first @ interpolate_poses(gt_stamps, gt_poses, stamp)[0]
            rays = renderer.visible(camera.pose(lidar), RAY_STEP)
            in_node.setdefault(nid, set()).update(int(i) for i in np.flatnonzero(rays >= MIN_RAYS))
            keyframes += 1
    out = ImageCoverage(keyframes, 0, 0)
    for o in truth.objects:
        seers = [n for n, counts in truth.points_in.items() if counts.get(o.index, 0) >= SEEN_POINTS]
        if not seers:
            continue
        covered = any(o.index in in_node.get(n, ()) for n in seers)
        out.seen += 1
        out.covered += covered
        c, n = out.by_label.get(o.label, (0, 0))
        out.by_label[o.label] = (c + covered, n + 1)
        if not covered:
            out.missed.append(o.index)
    return out
