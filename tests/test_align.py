"""build.align: a revisit's view of a place is laid onto the place's cloud, or refused when it does not fit.

On the sample store's real node clouds (KISS-ICP registered, from the simulator's lidar)."""

import numpy as np

from datagraph_cli.build.align import MAX_SHIFT, moved, register_onto
from datagraph_cli.io.ply import read_ply


def _move(yaw_deg: float, x: float, y: float, z: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    M = np.eye(4)
    M[:2, :2] = [[c, -s], [s, c]]
    M[:3, 3] = [x, y, z]
    return M


def test_a_view_displaced_by_a_pose_residual_is_laid_back_onto_the_cloud(sample_store):
    cloud = read_ply(sample_store / "nodes" / "2.ply")
    half = cloud[cloud[:, 0] < np.median(cloud[:, 0])]  # a revisit sees part of the room
    residual = _move(2.0, 0.35, -0.25, 0.06)
    move = register_onto(cloud, moved(half, residual))
    assert move is not None
    back = moved(moved(half, residual), move)
    assert np.abs(back - half).max() < 0.05  # every point within 5 cm of where it belongs


def test_a_view_of_another_place_or_beyond_a_residual_is_not_blended(sample_store):
    cloud = read_ply(sample_store / "nodes" / "2.ply")
    other = read_ply(sample_store / "nodes" / "6.ply")
    assert register_onto(cloud, other) is None  # another room: too little of it lies on this cloud
    assert register_onto(cloud, moved(cloud, _move(0.0, MAX_SHIFT + 0.8, 0.0, 0.0))) is None
    assert register_onto(cloud, cloud[:20]) is None  # too few points to fix a rigid move


def test_a_residual_far_from_the_frame_origin_is_judged_by_how_far_it_moves_the_view(sample_store):
    """A place 150 m down a corridor: a 2-degree residual about the view turns it by 2 degrees and
    shifts it by decimetres, though the same move written about the frame's origin shifts by 5 m."""
    cloud = read_ply(sample_store / "nodes" / "2.ply") + np.array([150.0, 40.0, 0.0])
    half = cloud[cloud[:, 0] < np.median(cloud[:, 0])]
    about = np.eye(4)
    about[:3, 3] = half.mean(axis=0)
    residual = about @ _move(2.0, 0.3, -0.2, 0.0) @ np.linalg.inv(about)
    assert np.linalg.norm(residual[:3, 3]) > MAX_SHIFT  # as a move about the origin: metres
    move = register_onto(cloud, moved(half, residual))
    assert move is not None
    assert np.abs(moved(moved(half, residual), move) - half).max() < 0.05
