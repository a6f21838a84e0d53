"""Laying one cloud onto another of the same place, and judging whether it fits.

Loop closure leaves the poses of different laps a few decimetres apart (its ATE), and a place's
cloud built from every lap then holds the room two or three times, side by side: a person on the
floor, 1.75 m long, is measured 2.3 m long and is no longer person-sized. So a revisit's points
are registered onto the cloud the place already has (KISS-ICP's point-to-map ICP with its robust
kernel, the registration the loop closer verifies closures with, from where the corrected poses put
them) and blended only when they fit: most of the revisit's points lie on the earlier cloud after a
small rigid move. When a view does not fit, the place keeps the larger of the two rather than a
blend of views that disagree. The repair of degraded odometry (``build.repair``) judges a
re-registered scan by the same fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagraph_cli.build import kiss
from datagraph_cli.io.trajectory import rotation_angle_deg

TARGET_VOXEL = 0.15  # the earlier cloud's voxel map for the registration (m): the fit, not the points
SOURCE_VOXEL = 0.25  # the revisit's points, thinner still: they only have to pull
MAX_DISTANCE = 0.6  # correspondences farther than this do not pull (m): a residual, not a wrong room
ITERATIONS = 30
MAX_SHIFT = 1.0  # a larger move is not a residual of the corrected poses but a wrong match (m)
MAX_TURN_DEG = 10.0
MIN_FITNESS = 0.6  # share of the revisit's thinned points within FINE of the earlier cloud after the move
FINE = 0.15  # m


@dataclass
class Fit:
    """A registration's result: the rigid ``move`` (4x4) and how well the moved cloud fits."""

    move: np.ndarray
    fitness: float  # share of the moving cloud's thinned points within FINE of the fixed cloud
    shift_m: float  # how far the move shifts the moving cloud's centre
    turn_deg: float

    def good(self, max_shift: float = MAX_SHIFT, max_turn_deg: float = MAX_TURN_DEG) -> bool:
        """Most of the moved cloud lies on the fixed one, after a move small enough to be a residual."""
        return self.fitness >= MIN_FITNESS and self.shift_m <= max_shift and self.turn_deg <= max_turn_deg


def fit(fixed: np.ndarray, moving: np.ndarray, max_distance: float = MAX_DISTANCE) -> Fit | None:
    """Register ``moving`` onto ``fixed`` (both (N,3), one frame) from where they lie; None when either
    has too few points to tell. ``max_distance``: correspondences farther apart do not pull."""
    from scipy.spatial import cKDTree  # here: the build half loads scipy only when a cloud is registered

    # Registered about the moving cloud's centre: a move is judged by how far it shifts the cloud
    # itself, and a turn about the frame's origin, 100 m away, would shift it by metres.
    centre = np.mean(moving, axis=0)
    target = kiss.voxel_downsample(fixed - centre, TARGET_VOXEL)
    source = kiss.voxel_downsample(moving - centre, SOURCE_VOXEL)
    if len(target) < 100 or len(source) < 50:
        return None
    voxels = kiss.PointMap(target, voxel=TARGET_VOXEL, max_points_per_voxel=1)
    local = np.asarray(
        kiss.Aligner(ITERATIONS, 1e-4).align(
            source, SOURCE_VOXEL, voxels, np.eye(4), max_distance=max_distance, kernel=max_distance / 3
        )
    )
    near, _ = cKDTree(target).query(moved(source, local), distance_upper_bound=FINE)
    move = local.copy()  # the same move in the clouds' frame: about the centre, not the origin
    move[:3, 3] = centre + local[:3, 3] - local[:3, :3] @ centre
    return Fit(move, float(np.mean(near <= FINE)), float(np.linalg.norm(local[:3, 3])), rotation_angle_deg(local))


def register_onto(fixed: np.ndarray, moving: np.ndarray) -> np.ndarray | None:
    """The rigid move (4x4) that lays ``moving`` onto ``fixed`` (both (N,3), one frame), or None
    when it does not fit: too few points, too little of it on ``fixed``, or a move too large to be a
    pose residual."""
    result = fit(fixed, moving)
    return result.move if result is not None and result.good() else None


def moved(points: np.ndarray, move: np.ndarray) -> np.ndarray:
    """``points`` (N,3) after the rigid ``move`` (4x4)."""
    return points @ move[:3, :3].T + move[:3, 3]
