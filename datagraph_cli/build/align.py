"""Laying one visit's cloud of a place onto another's before they become one cloud.

Loop closure leaves the poses of different laps a few decimetres apart (its ATE), and a place's
cloud built from every lap then holds the room two or three times, side by side: a person on the
floor, 1.75 m long, is measured 2.3 m long and is no longer person-sized. So a revisit's points
are registered onto the cloud the place already has (Open3D's point-to-plane ICP, from where the
corrected poses put them) and blended only when they fit: most of the revisit's points lie on the
earlier cloud after a small rigid move. When a view does not fit, the place keeps the larger of the
two rather than a blend of views that disagree.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from open3d.pipelines import registration

from datagraph_cli.build.kiss import voxel_downsample

TARGET_VOXEL = 0.15  # the earlier cloud, thinned for the registration (m): the fit, not the points
SOURCE_VOXEL = 0.25  # the revisit's points, thinner still: they only have to pull
MAX_SHIFT = 1.0  # a larger move is not a residual of the corrected poses but a wrong match (m)
MAX_TURN_DEG = 10.0
MIN_FITNESS = 0.6  # share of the revisit's thinned points within FINE of the earlier cloud after the move
COARSE, FINE = 0.6, 0.15  # correspondence distances of the two ICP rounds (m)
ROUNDS = registration.ICPConvergenceCriteria(relative_fitness=1e-5, relative_rmse=1e-5, max_iteration=20)


def _cloud(points: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
    thin = np.ascontiguousarray(voxel_downsample(points, voxel), dtype=np.float64)
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(thin))


def register_onto(fixed: np.ndarray, moving: np.ndarray) -> np.ndarray | None:
    """The rigid move (4x4) that lays ``moving`` onto ``fixed`` (both (N,3), one frame), or None
    when it does not fit: too few points, too little of it on ``fixed``, or a move too large to be a
    pose residual."""
    target, source = _cloud(fixed, TARGET_VOXEL), _cloud(moving, SOURCE_VOXEL)
    if len(target.points) < 100 or len(source.points) < 50:
        return None
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * TARGET_VOXEL, max_nn=20))
    plane = registration.TransformationEstimationPointToPlane()
    move = np.eye(4)
    for distance in (COARSE, FINE):
        move = registration.registration_icp(source, target, distance, move, plane, ROUNDS).transformation
    fit = registration.evaluate_registration(source, target, FINE, move)
    cos = np.clip((np.trace(move[:3, :3]) - 1) / 2, -1.0, 1.0)
    if (
        fit.fitness < MIN_FITNESS
        or np.linalg.norm(move[:3, 3]) > MAX_SHIFT
        or np.degrees(np.arccos(cos)) > MAX_TURN_DEG
    ):
        return None
    return np.asarray(move)


def moved(points: np.ndarray, move: np.ndarray) -> np.ndarray:
    """``points`` (N,3) after the rigid ``move`` (4x4)."""
    return points @ move[:3, :3].T + move[:3, 3]
