"""Every classification threshold of ``geometry.measure`` with a near miss on both sides, on clouds a
32-beam lidar would see (``scenes.lidar_cloud``: ray-cast, noisy, voxelised like the build).

Lidar sees an object's sensor-facing side, so a measured footprint comes out a few centimetres larger
than the box (one grid cell, the voxel spread); each case names the box and, where it is close, what
is measured. The object stands in ``room()``: a 6 x 5 m room with a 2.6 m ceiling, robot path along
y = 0. Answers are checked as a user sees them, through ``answer_question``.
"""

from __future__ import annotations

import pytest
from scenes import FLOOR, PATH, ROOM_H, box, cylinder, lidar_cloud, obox, room

from datagraph_cli.backends.builtin import answer_question
from datagraph_cli.geometry.measure import Measurements, measure

WALL = -3.0  # the room's -x wall (inner face)


def measured(*objects, **options) -> Measurements:
    return measure(lidar_cloud(room() + list(objects), PATH, beams=32, fov=45.0, seed=4), position=(0, 0, 0), **options)


def on_floor(length, width, height, at=(1.4, -1.35)):
    """A box ``length`` x ``width`` x ``height`` standing free on the floor (long side along x)."""
    return obox(at[0], at[1], length, width, FLOOR, FLOOR + height)


def upright(length, width, height):
    return on_floor(length, width, height, at=(1.2, 1.1))


def against_wall(depth, width, height, gap=0.0):
    """A box on the floor ``gap`` m from the -x wall, ``depth`` m out from it."""
    return box(WALL + gap, 1.0, FLOOR, WALL + gap + depth, 1.0 + width, FLOOR + height)


def only(m: Measurements):
    assert len(m.objects) == 1, [o.model_dump() for o in m.objects]
    return m.objects[0]


# --------------------------------------------------------------------------------------------------
# Person-sized: lying 1.3-2.2 x 0.25-0.9 x 0.12-0.5 m (its top surface); standing 1.5-2.05 m high, 0.3-0.85 x >= 0.2 m


LYING = "Is there a person lying on the floor?"


@pytest.mark.parametrize(
    "dims, person",
    [
        ((1.75, 0.45, 0.30), True),  # a body
        ((1.8, 0.6, 0.7), False),  # a crate: above the height bound
        ((1.8, 0.6, 0.58), False),  # a fallen cabinet, a mattress: its top surface above a body's
        ((1.8, 0.6, 0.45), True),  # a body on its side
        ((1.8, 0.6, 0.2), True),
        ((1.15, 0.45, 0.3), False),  # too short: measured 1.23 m
        ((1.4, 0.45, 0.3), True),
        ((2.1, 0.45, 0.3), True),  # measured 2.14 m
        ((2.3, 0.45, 0.3), False),  # too long
        ((1.9, 0.12, 0.3), False),  # too narrow (a beam): measured 0.18 m
        ((1.9, 0.3, 0.3), True),
        ((1.9, 0.75, 0.3), True),  # measured 0.81 m
        ((1.9, 0.95, 0.3), False),  # too wide: measured 1.01 m
    ],
)
def test_person_lying_bounds(dims, person):
    m = measured(on_floor(*dims))
    o = only(m)
    assert o.posture == "lying" and o.person_sized is person
    assert answer_question(LYING, m)[1] is person


def test_a_few_points_above_a_body_do_not_make_it_taller_than_a_person():
    # On the mixed 8-room building a corridor body measured 0.78 m high from a handful of points a
    # return pass left above it, and no longer answered as a person.
    import numpy as np

    cloud = lidar_cloud(room() + [on_floor(1.75, 0.45, 0.30)], PATH, beams=32, fov=45.0, seed=4)
    rng = np.random.default_rng(1)
    stray = np.c_[rng.uniform(1.0, 1.8, 8), rng.uniform(-1.45, -1.25, 8), FLOOR + rng.uniform(0.6, 0.8, 8)]
    m = measure(np.vstack([cloud, stray]), position=(0, 0, 0))
    o = only(m)
    assert o.height >= 0.6  # the points are there, and measured
    assert o.posture == "lying" and o.person_sized and answer_question(LYING, m)[1] is True


def test_part_of_a_body_whose_far_end_runs_into_unseen_floor_is_unknown_not_no():
    # In the mixed buildings' wards a body lies between two beds, seen from the door: its far half lies in
    # its own shadow, and the place measures 0.86-0.97 m of it. Where the floor past an end of such a low,
    # body-wide object was not seen it may go on: the answer is unknown, with the reason.
    import numpy as np

    cloud = lidar_cloud(room() + [on_floor(0.9, 0.5, 0.30)], PATH, beams=32, fov=45.0, seed=4)
    seen = measure(cloud, position=(0, 0, 0))
    assert answer_question(LYING, seen)[1] is False  # the floor around it seen: a low box, no body
    beyond = (cloud[:, 0] > 1.88) & (cloud[:, 0] < 2.6) & (np.abs(cloud[:, 1] + 1.3) < 0.55)  # its shadow
    hidden = measure(cloud[~(beyond & (cloud[:, 2] < FLOOR + 0.1))], position=(0, 0, 0))
    (o,) = [o for o in hidden.objects if o.end_unseen]
    text, found, details = answer_question(LYING, hidden)
    assert found is None and "seen in part" in details["reason"], text
    assert answer_question("Are there any barrels?", hidden)[1] is False  # other questions are unchanged


def test_part_of_a_body_whose_legs_hide_the_floor_only_in_line_with_it_is_unknown():
    # Seen from the door, a ward's body shows its torso; its legs, narrower and lower, lie in its shadow, and
    # the floor beside them is seen. Past the torso's end only the strip in line with its middle is hidden.
    import numpy as np

    cloud = lidar_cloud(room() + [on_floor(0.9, 0.5, 0.30)], PATH, beams=32, fov=45.0, seed=4)
    (torso,) = measure(cloud, position=(0, 0, 0)).objects
    a = np.radians(torso.yaw_deg)
    rel = cloud[:, :2] - torso.centre[:2]
    along, across = rel @ [np.cos(a), np.sin(a)], rel @ [-np.sin(a), np.cos(a)]
    legs = (np.abs(along) > torso.length / 2) & (np.abs(along) < torso.length / 2 + 0.7) & (np.abs(across) < 0.18)
    m = measure(cloud[~(legs & (cloud[:, 2] < FLOOR + 0.1))], position=(0, 0, 0))
    assert 0.18 < torso.width / 2  # the floor beside the legs is seen, within the torso's width
    (o,) = [o for o in m.objects if o.end_unseen]
    assert answer_question(LYING, m)[1] is None


def test_what_is_lower_than_an_object_is_floor():
    # 10 cm (a mat, a doorstep) is below the objects' 12 cm minimum; the same footprint 20 cm high is a body.
    m = measured(on_floor(1.8, 0.6, 0.10))
    assert m.objects == []
    assert answer_question(LYING, m)[1] is False


STANDING = "Is someone standing here?"


@pytest.mark.parametrize(
    "dims, person",
    [
        ((0.45, 0.3, 1.75), True),
        ((0.45, 0.3, 1.4), False),  # a gas cylinder's height: too low
        ((0.45, 0.3, 1.6), True),
        ((0.45, 0.3, 2.0), True),
        ((0.45, 0.3, 2.09), False),  # too tall: measured 2.08 m (and below the 2.1 m of wall-high columns)
        ((0.65, 0.4, 1.75), True),  # measured 0.77 m long
        ((0.85, 0.4, 1.75), False),  # footprint too long: measured 0.95 m
        ((0.15, 0.15, 1.75), False),  # footprint too short (a pole): measured 0.24 m
        ((0.3, 0.25, 1.75), True),  # measured 0.42 x 0.35 m
        ((0.5, 0.12, 1.75), False),  # too thin (a board): measured 0.17 m
        ((0.5, 0.3, 1.75), True),
    ],
)
def test_person_standing_bounds(dims, person):
    m = measured(upright(*dims))
    o = only(m)
    assert o.posture == "standing" and o.person_sized is person
    assert answer_question(STANDING, m)[1] is person


def test_a_standing_person_sized_box_against_a_wall_is_not_a_person():
    # Door jambs, pilasters and pipes on walls have a person's size; free-standing, the box is one.
    o = only(measured(against_wall(0.7, 0.45, 1.75)))
    assert o.posture == "standing" and not o.person_sized
    assert only(measured(upright(0.6, 0.45, 1.75))).person_sized


# --------------------------------------------------------------------------------------------------
# Posture (standing: height >= 1.5 x length; lying: length >= 2 x height) and shape words


@pytest.mark.parametrize(
    "prim, posture",
    [
        (upright(0.5, 0.3, 0.75), "block"),  # height 1.2 x its measured length (0.6 m)
        (upright(0.5, 0.3, 1.05), "standing"),  # 1.7 x
        (on_floor(1.2, 0.5, 0.55), "lying"),  # measured length 2.4 x the height
        (on_floor(1.2, 0.5, 0.7), "block"),  # 1.9 x
    ],
)
def test_posture_bounds(prim, posture):
    assert only(measured(prim)).posture == posture


CYLINDERS = "Are there gas cylinders here?"


@pytest.mark.parametrize(
    "prim, shape",
    [
        (cylinder(1.2, 1.1, 0.125, FLOOR, FLOOR + 1.4), "vertical cylinder-like"),  # a 1.4 m gas cylinder
        (cylinder(1.2, 1.1, 0.25, FLOOR, FLOOR + 1.4), "vertical cylinder-like"),  # measured 0.55 m across
        (cylinder(1.2, 1.1, 0.35, FLOOR, FLOOR + 1.4), "tall box-like"),  # wider than 0.6 m: a tank, a column
        (upright(0.5, 0.2, 1.4), "vertical cylinder-like"),  # measured 0.25 deep: >= 0.35 x its length
        (upright(0.5, 0.12, 1.4), "thin vertical panel-like"),  # measured 0.17 deep
        (on_floor(1.9, 0.75, 0.3), "low elongated box-like"),  # at least twice as long as wide
        (on_floor(1.9, 0.95, 0.3), "low flat box-like"),
    ],
)
def test_shape_bounds(prim, shape):
    assert only(measured(prim)).shape == shape


# Classes by size and shape: round (a circle fits the cross-section better than a box's faces) and
# 0.16-0.40 m across, 1.0-2.0 m high: a gas cylinder; round, 0.45-0.75 m, 0.6-1.15 m: a barrel; a solid
# square-ish box 0.25-0.8 m, 0.2-0.8 m high: a crate.
@pytest.mark.parametrize(
    "prim, kind",
    [
        (cylinder(1.2, 1.1, 0.12, FLOOR, FLOOR + 1.4), "gas cylinder"),
        (cylinder(1.2, 1.1, 0.12, FLOOR, FLOOR + 0.9), None),  # too low: a bin, a pot
        (cylinder(1.2, 1.1, 0.25, FLOOR, FLOOR + 1.4), None),  # 0.5 m across and 1.4 m high: neither
        (upright(0.25, 0.25, 1.4), None),  # a square post of a gas cylinder's size: its faces are flat
        (upright(0.5, 0.2, 1.4), None),  # a board on edge ("vertical cylinder-like" in shape words)
        (cylinder(1.2, 1.1, 0.29, FLOOR, FLOOR + 0.88), "barrel"),  # a 200-litre drum
        (cylinder(1.2, 1.1, 0.29, FLOOR, FLOOR + 1.4), None),  # too high for a drum
        (on_floor(0.5, 0.45, 0.45), "crate"),
        (on_floor(0.6, 0.6, 0.6), "crate"),
        (on_floor(0.55, 0.55, 0.95), None),  # too high: a cabinet
        (on_floor(1.2, 0.45, 0.45), None),  # too long: a bench
    ],
)
def test_class_bounds(prim, kind):
    m = measured(prim)
    o = only(m)
    assert o.kind == kind, o.model_dump()
    assert answer_question(CYLINDERS, m)[1] is (kind == "gas cylinder")
    assert answer_question("Are there any barrels?", m)[1] is (kind == "barrel")
    assert answer_question("Are there boxes or crates?", m)[1] is (kind == "crate")


def test_a_chair_is_no_crate():
    # seat 0.5 x 0.5 m at 0.45 m on a central stem, a back up to 0.95 m: too high; without its back, legs
    # under a seat are not a solid box
    seat = obox(1.4, -1.35, 0.5, 0.5, FLOOR + 0.42, FLOOR + 0.47)
    stem = obox(1.4, -1.35, 0.06, 0.06, FLOOR, FLOOR + 0.42)
    m = measured(seat, stem)
    (o,) = m.objects
    assert o.kind is None and o.solid < 0.75, o.model_dump()


# --------------------------------------------------------------------------------------------------
# Structure: what is wall, not an object


@pytest.mark.parametrize(
    "prim, is_object",
    [
        (on_floor(1.2, 0.15, 1.3, at=(0.8, 1.3)), False),  # a 0.15 m panel: a wall segment between doors
        (on_floor(1.2, 0.4, 1.3, at=(0.8, 1.3)), True),  # thicker than 0.3 m: a cabinet
        (on_floor(0.8, 0.15, 1.3, at=(0.8, 1.3)), True),  # shorter than 0.9 m (a screen): measured 0.86 m
        (on_floor(0.95, 0.15, 1.3, at=(0.8, 1.3)), False),  # measured 1.0 m
        (on_floor(1.2, 0.15, 0.8, at=(0.8, 1.3)), True),  # lower than 1 m: a bench back
        (on_floor(1.2, 0.15, 1.15, at=(0.8, 1.3)), False),
    ],
)
def test_thin_panels_are_wall_segments(prim, is_object):
    m = measured(prim)
    assert len(m.objects) == int(is_object), [o.model_dump() for o in m.objects]
    assert answer_question("Are there any obstacles?", m)[1] is is_object


@pytest.mark.parametrize(
    "prim, is_object",
    [
        (against_wall(0.5, 0.5, 1.95), False),  # 1.9 m or higher beside a wall: part of it
        (against_wall(0.5, 0.5, 1.8), True),
        (against_wall(0.15, 0.35, 1.85, gap=0.12), False),  # a thin fragment 1.8 m or higher beside it
        (against_wall(0.15, 0.35, 1.7, gap=0.12), True),
        (against_wall(0.4, 0.35, 1.85, gap=0.22), True),  # thicker than 0.25 m
        (against_wall(0.15, 0.35, 1.85, gap=0.22), True),  # 22 cm clear of the wall: standing there, whole
    ],
)
def test_remnants_beside_walls_are_wall(prim, is_object):
    assert len(measured(prim).objects) == int(is_object)


@pytest.mark.parametrize(
    "prim, is_object",
    [
        (against_wall(0.8, 0.05, 1.2), False),  # an open door leaf, at right angles to its wall
        (against_wall(0.8, 0.05, 0.8), True),  # lower than 0.9 m: a low partition
        (against_wall(0.4, 0.05, 1.2), True),  # shorter than 0.5 m out of the wall
        (obox(WALL + 0.3, 1.3, 0.8, 0.05, FLOOR, FLOOR + 1.2, 45.0), True),  # at 45 degrees: not a leaf
    ],
)
def test_door_leaves_are_wall(prim, is_object):
    assert bool(measured(prim).objects) is is_object


def test_a_row_of_cylinders_along_a_wall_is_no_door_leaf():
    # Seen as their front arcs, three cylinders side by side 3 cm from the wall are one thin run
    # 0.8 m long: the size of an open door leaf, but along the wall, not out of it.
    m = measured(*[cylinder(WALL + 0.15, 0.3 * k, 0.12, FLOOR, FLOOR + 1.4) for k in range(3)])
    assert len(m.objects) == 3, [o.model_dump() for o in m.objects]
    assert sorted(round(o.centre[1] / 0.3) for o in m.objects) == [0, 1, 2]
    assert all(1.2 <= o.height <= 1.45 for o in m.objects)


@pytest.mark.parametrize(
    "prim, is_object",
    [
        (upright(0.6, 0.6, 2.2), False),  # a column reaching 2.1 m (and 0.3 m short of the ceiling): structure
        (upright(0.6, 0.6, 2.0), True),
        (on_floor(2.6, 0.4, 0.45, at=(0.0, -1.4)), False),  # a straight run of 2.4 m or more: a wall
        (on_floor(2.2, 0.4, 0.45, at=(0.0, -1.4)), True),  # a bench (a lying person is at most 2.2 m)
    ],
)
def test_wall_high_columns_and_long_runs_are_structure(prim, is_object):
    assert bool(measured(prim).objects) is is_object


# --------------------------------------------------------------------------------------------------
# Clearance: obstacles are points FLOOR_BAND (0.08 m) to robot_height above the floor; passable if the
# gap is at least the robot's width


def corridor_cloud(*extra):
    width = 1.8
    prims = [
        box(-5, -width / 2, FLOOR - 0.1, 5, width / 2, FLOOR),
        box(-5, -width / 2, FLOOR + ROOM_H, 5, width / 2, FLOOR + ROOM_H + 0.1),
        box(-5, -width / 2 - 0.1, FLOOR, 5, -width / 2, FLOOR + ROOM_H),
        box(-5, width / 2, FLOOR, 5, width / 2 + 0.1, FLOOR + ROOM_H),
        *extra,
    ]
    return lidar_cloud(prims, [(-2.0 + 0.5 * i, 0.0) for i in range(6)], beams=32, fov=22.5, seed=7)


def across(z0, z1):
    """A bar across the whole corridor, z0 to z1 m above the floor, 0.1-0.3 m deep."""
    return box(0.8, -0.9, FLOOR + z0, 0.8 + (0.3 if z0 == 0 else 0.1), 0.9, FLOOR + z1)


@pytest.mark.parametrize(
    "extra, robot_height, passable",
    [
        ((), 1.2, True),
        ((across(0.0, 0.04),), 1.2, True),  # a 4 cm cable cover: floor
        ((across(0.0, 0.15),), 1.2, False),  # a 15 cm beam: an obstacle
        ((across(1.0, 1.1),), 1.2, False),  # a bar at 1 m blocks a 1.2 m robot ...
        ((across(1.3, 1.4),), 1.2, True),  # ... one at 1.3 m does not
        ((across(1.3, 1.4),), 1.5, False),  # ... unless the robot is taller
    ],
)
def test_what_blocks_the_way_lies_between_the_floor_band_and_the_robot_height(extra, robot_height, passable):
    m = measure(corridor_cloud(*extra), position=(0, 0, 0), robot_height=robot_height)
    assert m.passable is passable
    assert answer_question("Is the corridor blocked?", m)[1] is (not passable)
    assert answer_question("Can the robot get through?", m)[1] is passable


def test_a_robot_exactly_as_wide_as_the_gap_passes():
    p = corridor_cloud(box(0.8, -0.9, FLOOR, 1.3, 0.0, FLOOR + 0.8))  # a crate half across
    gap = measure(p).clearance_m
    assert gap == pytest.approx(0.9, abs=0.15)
    assert measure(p, robot_width=gap).passable is True
    assert measure(p, robot_width=gap + 0.05).passable is False
