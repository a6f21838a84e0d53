"""Keyframes that show the node: for a calibrated camera, the images that together see most of its lidar cloud.

A camera with its calibration (CameraInfo) and its extrinsic (``build.extrinsic``) sees, from the
robot's pose at an image's stamp, the node's lidar points that project into the image and stand in
front along their ray (``in_view``). A vision model asked about the node can only find what its
photographs show, and the lidar cloud is what the node claims to hold: so the keyframes are chosen to
show as much of that cloud as they can together (``CoverChoice``), which a spread of heading and time
only approximates (a forward camera that drives past a doorway sees the room the lidar sees through it
in one or two frames, which a spread in heading and time rarely picks).

What is covered is judged on the node's cloud thinned to ``COVER_VOXEL_M`` cells (``CoverTarget``),
floor and ceiling left out: each cell's point counts once, so a wall or a shelf counts by its area, not
by how often the lidar swept it.
Occlusion is a depth buffer on a coarse grid of the image (``GRID_CELLS`` across): in each grid cell,
points within ``DEPTH_BAND_M`` of the nearest are seen, the ones behind are hidden.

Everything here is decided from the image's stamp and pose alone, before the image is decoded: an
image that would add too little to what the candidates show already is never decoded
(``CoverChoice.wants``); only those that would enter are decoded and judged for sharpness.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datagraph_cli.build.kiss import voxel_downsample
from datagraph_cli.geometry.camera import CameraGeometry

COVER_VOXEL_M = 0.2  # the node's cloud thinned to one point per 20 cm cell: what "covered" counts
# The depth buffer's grid: the image's width in 20 cells (4.5 degrees each for a 90 degree camera),
# about the angle between thinned points 2.5 m away, so that a surface that near leaves no cell
# without a point of its own for the points behind it to show through.
GRID_CELLS = 20
DEPTH_BAND_M = 0.5  # a point this far behind the nearest one of its grid cell is still on that surface
MIN_GAIN = 0.02  # an image adding less than this share of what the candidates show is not looked at
CACHED_TARGETS = 4  # node clouds held in memory at once (images come place by place, in log order)


def in_view(points: np.ndarray, camera: CameraGeometry, robot_pose: np.ndarray) -> np.ndarray:
    """Which of ``points`` (odometry frame) the camera sees from ``robot_pose``: in the image, in front
    of the lens, and not behind a nearer surface (the coarse depth buffer of the module)."""
    uv, depth, inside = camera.project(points, robot_pose)
    seen = np.zeros(len(points), dtype=bool)
    idx = np.flatnonzero(inside)
    if not len(idx):
        return seen
    cell_px = camera.width / GRID_CELLS
    col, row = ((uv[idx] + 0.5) // cell_px).astype(np.int64).T  # pixel edges from -0.5: cells from 0
    cell = row * (GRID_CELLS + 1) + col
    nearest = np.full(int(cell.max()) + 1, np.inf)
    np.minimum.at(nearest, cell, depth[idx])
    seen[idx] = depth[idx] <= nearest[cell] + DEPTH_BAND_M
    return seen


def between_floor_and_ceiling(points: np.ndarray) -> np.ndarray:
    """``points`` without the floor and the ceiling (``geometry.floor``): both are in every view, and
    would count for the view that shows the most floor; what tells views apart is what stands on it."""
    from datagraph_cli.geometry.floor import FLOOR_BAND, floor_or_lowest

    floor = floor_or_lowest(points)
    h = floor.heights_above(points)
    keep = h >= FLOOR_BAND
    if floor.room_height is not None:
        keep &= h <= floor.room_height - FLOOR_BAND
    return points[keep]


class CoverTarget:
    """Each place's cloud (its PLY, by place index), thinned to ``COVER_VOXEL_M``, read when first
    needed; at most ``CACHED_TARGETS`` held at once (memory bounded however long the log)."""

    def __init__(self, plys: Sequence[Path]) -> None:
        self.plys = list(plys)
        self._clouds: OrderedDict[int, np.ndarray] = OrderedDict()

    def points(self, place: int) -> np.ndarray:
        from datagraph_cli.io.ply import read_ply

        if place in self._clouds:
            self._clouds.move_to_end(place)
            return self._clouds[place]
        cloud = read_ply(self.plys[place]) if self.plys[place].exists() else np.zeros((0, 3))
        cloud = between_floor_and_ceiling(voxel_downsample(cloud, COVER_VOXEL_M)) if len(cloud) else cloud
        self._clouds[place] = cloud
        if len(self._clouds) > CACHED_TARGETS:
            self._clouds.popitem(last=False)
        return cloud


@dataclass(slots=True)
class Covering:
    """A candidate of ``CoverChoice``: what it sees of the node's thinned cloud, and the candidate."""

    seen: np.ndarray  # bool per point of the node's thinned cloud
    candidate: Any  # camera._Candidate


class CoverChoice:
    """One place's candidates for a calibrated camera, kept to show the most of the node's cloud.

    As images arrive: one that adds less than ``MIN_GAIN`` of what the candidates show together is
    left out undecoded (``wants``); past ``capacity`` candidates, the one
    whose loss would hide the fewest points is dropped, the blurrier of equals (``offer``). At the end
    (``chosen``): among the sharp enough, greedily the one that shows the most not yet shown; once
    nothing more is shown, ``fill`` (the heading/time spread) picks the rest."""

    def __init__(
        self, keyframes: int, capacity: int, blur_ratio: float, fill: Callable[[list[Any], list[Any]], Any]
    ) -> None:
        self.keyframes = keyframes
        self.capacity = capacity
        self.blur_ratio = blur_ratio
        self.fill = fill  # (picked, rest) -> the next pick when coverage cannot tell
        self.pool: list[Covering] = []
        self.sharpest = 0.0

    @property
    def candidates(self) -> list[Any]:
        return [c.candidate for c in self.pool]

    def _union(self) -> np.ndarray | None:
        return np.logical_or.reduce([c.seen for c in self.pool]) if self.pool else None

    def wants(self, seen: np.ndarray | None, stamp_ns: int = 0, heading_deg: float = 0.0) -> bool:
        """Whether an image seeing ``seen`` is worth decoding: the pool has room, or it shows at least
        ``MIN_GAIN`` of the pool's view (and one point) that no candidate shows. The stamp and the
        heading are the spread's measure (``camera.KeyframeChoice.wants``), unused here."""
        if len(self.pool) < self.capacity:
            return True
        assert seen is not None
        union = self._union()
        assert union is not None
        gain = int(np.count_nonzero(seen & ~union))
        return gain >= max(1, MIN_GAIN * int(np.count_nonzero(union)))

    def blurred(self, sharpness: float) -> bool:
        """Much blurrier than the sharpest candidate so far: motion blur, not a keyframe."""
        return sharpness < self.blur_ratio * self.sharpest

    def offer(self, cand: Any, seen: np.ndarray | None) -> Any | None:
        """Take ``cand`` (seeing ``seen``); returns the candidate dropped to stay within capacity."""
        assert seen is not None
        self.sharpest = max(self.sharpest, cand.sharpness)
        self.pool.append(Covering(seen, cand))
        if len(self.pool) <= self.capacity:
            return None
        stack = np.array([c.seen for c in self.pool])
        alone = stack & (stack.sum(axis=0) == 1)
        unique = alone.sum(axis=1)
        drop = min(range(len(self.pool)), key=lambda i: (int(unique[i]), self.pool[i].candidate.sharpness))
        return self.pool.pop(drop).candidate

    def chosen(self) -> list[Any]:
        """Up to ``keyframes`` candidates, greedy in what they show together (see the class); in time order."""
        if not self.pool:
            return []
        pool = [c for c in self.pool if not self.blurred(c.candidate.sharpness)]
        shown = np.zeros_like(pool[0].seen)
        picked: list[Covering] = []
        while pool and len(picked) < self.keyframes:
            gains = [int(np.count_nonzero(c.seen & ~shown)) for c in pool]
            best = max(range(len(pool)), key=lambda i: (gains[i], pool[i].candidate.sharpness))
            if gains[best] == 0:
                break
            shown |= pool[best].seen
            picked.append(pool.pop(best))
        out = [c.candidate for c in picked]
        rest = [c.candidate for c in pool]
        while rest and len(out) < self.keyframes:
            nxt = self.fill(out, rest)
            out.append(nxt)
            rest.remove(nxt)
        return sorted(out, key=lambda c: c.stamp_ns)
