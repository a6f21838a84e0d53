"""Laying one visit's cloud of a place onto another's before they become one cloud.

Loop closure leaves the poses of different laps a few decimetres apart (its ATE), and a place's
cloud built from every lap then holds the room two or three times, side by side: a person on the
floor, 1.75 m long, is measured 2.3 m long and is no longer person-sized. So a revisit's points
are registered onto the cloud the place already has (KISS-ICP's point-to-map ICP with its robust
kernel, the registration the loop closer verifies closures with, from where the corrected poses put
them) and blended only when they fit: most of the revisit's points lie on the earlier cloud after a
small rigid move. When a view does not fit, the place keeps the larger of the two rather than a
blend of views that disagree.
"""

from __future__ import annotations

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


def register_onto(fixed: np.ndarray, moving: np.ndarray) -> np.ndarray | None:
    """The rigid move (4x4) that lays ``moving`` onto ``fixed`` (both (N,3), one frame), or None
    when it does not fit: too few points, too little of it on ``fixed``, or a move too large to be a
    pose residual."""
    from scipy.spatial import cKDTree  # here: the build half loads scipy only when a place is revisited

    target = kiss.voxel_downsample(fixed, TARGET_VOXEL)
    source = kiss.voxel_downsample(moving, SOURCE_VOXEL)
    if len(target) < 100 or len(source) < 50:
        return None
    voxels = kiss.PointMap(target, voxel=TARGET_VOXEL, max_points_per_voxel=1)
    move = kiss.Aligner(ITERATIONS, 1e-4).align(
        source, SOURCE_VOXEL, voxels, np.eye(4), max_distance=MAX_DISTANCE, kernel=MAX_DISTANCE / 3
    )
    near, _ = cKDTree(target).query(moved(source, move), distance_upper_bound=FINE)
    fitness = float(np.mean(near <= FINE))
    if fitness < MIN_FITNESS or np.linalg.norm(move[:3, 3]) > MAX_SHIFT or rotation_angle_deg(move) > MAX_TURN_DEG:
        return None
    return np.asarray(move)


def moved(points: np.ndarray, move: np.ndarray) -> np.ndarray:
    """``points`` (N,3) after the rigid ``move`` (4x4)."""
    return points @ move[:3, :3].T + move[:3, 3]
