"""Places settled on the final poses: two visits' places that end side by side in one room are one.

Synthetic scans through the real Segmenter (no log): the rule on its own, fast.
"""

from __future__ import annotations

import numpy as np

from datagraph_cli.build.places import Segmenter


def _floor_patch(rng, n=400):
    """Points on the floor around the sensor (1 m below it), sensor frame."""
    return np.c_[rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), np.full(n, -1.0)]


def _at(x: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = x
    return pose


def test_two_visits_places_that_settle_side_by_side_in_one_room_become_one(tmp_path):
    from datagraph_cli.build.places import SegmentConfig
    from datagraph_cli.io.ply import read_ply

    (tmp_path / "nodes").mkdir()
    seg = Segmenter(SegmentConfig(), tmp_path / "nodes")  # spacing 3 m: "near" is 1.2 m
    rng = np.random.default_rng(3)
    s = 1_000_000_000
    # the first visit: 0 -> 2.9 m (one place, settling near 1.4 m); the second opens a place at 3.1 m
    # (more than the spacing from the first's anchor) and lingers back towards the first
    xs = list(np.arange(0.0, 3.0, 0.1)) + [3.1, 2.9, 2.7, 2.5, 2.4, 2.3, 2.2, 2.1, 2.0, 1.9]
    for k, x in enumerate(xs):
        seg.add(k * s, _at(x), _floor_patch(rng))
    assert len(seg.places) == 2
    medoids = [p.medoid_pose()[0, 3] for p in seg.places]
    assert abs(medoids[0] - medoids[1]) < 1.2  # side by side once settled
    edges = seg.finish()
    assert len(seg.places) == 1 and seg.places[0].id == 0
    place = seg.places[0]
    assert place.scans == len(xs) and len(place.visits) == 2
    assert sorted((tmp_path / "nodes").iterdir()) == [tmp_path / "nodes" / "0.ply"]  # the other's PLY is gone
    assert len(read_ply(tmp_path / "nodes" / "0.ply")) == place.points > 0
    assert edges == []  # the traversal between the two is inside one place now


def test_near_places_with_a_wall_between_stay_two(tmp_path):
    from datagraph_cli.build.places import FreeSpaceMap, SegmentConfig

    (tmp_path / "nodes").mkdir()
    seg = Segmenter(SegmentConfig(), tmp_path / "nodes")
    for k, x in enumerate([0.0, 0.2, 3.1, 3.0, 2.9, 2.8, 2.7]):
        seg.add(k, _at(x), None)
    seg.places[0].final_pose, seg.places[1].final_pose = _at(0.9), _at(1.9)  # 1.0 m apart once settled
    seg.places[0].poses, seg.places[1].poses = [_at(0.9)], [_at(1.9)]
    seg.map.blocking = {FreeSpaceMap._key(14, iy) for iy in range(-20, 20)}  # a wall at x = 1.4 m
    seg.map.occupied = set(seg.map.blocking)
    seg.traversed = {}  # the robot went round, through a door elsewhere
    seg.finish()
    assert len(seg.places) == 2


def test_near_places_the_robot_drove_between_are_one_though_their_sight_line_runs_along_a_wall(tmp_path):
    # The 4-lap log: two places 0.6 m apart at a doorway, the line between them along the wall's edge
    from datagraph_cli.build.places import FreeSpaceMap, SegmentConfig

    (tmp_path / "nodes").mkdir()
    seg = Segmenter(SegmentConfig(), tmp_path / "nodes")
    for k, x in enumerate([0.0, 0.2, 3.1, 3.0, 2.9, 2.8, 2.7]):
        seg.add(k, _at(x), None)
    assert (0, 1) in seg.traversed
    seg.places[0].poses, seg.places[1].poses = [_at(0.9)], [_at(1.5)]
    seg.map.blocking = {FreeSpaceMap._key(ix, iy) for ix in range(0, 30) for iy in range(-3, 4)}  # the wall's edge
    seg.map.occupied = set(seg.map.blocking)
    seg.finish()
    assert len(seg.places) == 1


def test_a_place_s_cloud_comes_from_its_trusted_visits(tmp_path):
    from datagraph_cli.build.places import SegmentConfig
    from datagraph_cli.io.ply import read_ply

    (tmp_path / "nodes").mkdir()
    seg = Segmenter(SegmentConfig(), tmp_path / "nodes")
    rng = np.random.default_rng(5)
    sharp = _floor_patch(rng)
    smeared = sharp + [0.0, 0.0, 0.4]  # the same floor seen from a misplaced pose: 0.4 m too high
    k = 0
    for x, points, trusted in [
        (0.0, sharp, True),  # the first visit: sound odometry
        (10.0, sharp, False),  # a place only a degraded stretch saw
        (20.0, sharp, True),
        (0.1, smeared, False),  # back at the first place while the odometry is degraded
        (0.2, smeared, False),
    ]:
        seg.add(k, _at(x), points, map_trusted=trusted)
        k += 1
    seg.finish()
    assert len(seg.places) == 3
    first = read_ply(tmp_path / "nodes" / "0.ply")
    assert len(first) and np.allclose(first[:, 2], -1.0, atol=1e-3)  # none of the smeared copy
    assert len(seg.places[0].visits) == 2
    only_degraded = read_ply(tmp_path / "nodes" / "1.ply")
    assert len(only_degraded) > 0  # a place no trusted scan saw keeps what the degraded ones saw
    assert seg.places[1].trusted_cloud is False and seg.places[0].trusted_cloud is True
