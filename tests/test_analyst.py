"""The geometric analyst on synthetic rooms (``scenes``: uniformly sampled surfaces and ray-cast
16/32-beam lidar): floor and ceiling, objects, clearance, the question vocabulary."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scenes import FLOOR, PATH, ROOM_H, box, cylinder, lidar_cloud, obox, room, surface_cloud, voxelize

from datagraph_cli.backends.builtin import VOCABULARY, BuiltinBackend, answer_question
from datagraph_cli.errors import StoreError
from datagraph_cli.geometry.measure import Measurements, measure, summary_text
from datagraph_cli.geometry.objects import split_drum_row
from datagraph_cli.types import Answer, NodeSnapshot

PERSON = box(0.6, -1.6, FLOOR, 2.35, -1.15, FLOOR + 0.30)  # lying, 1.75 x 0.45 x 0.30, centre (1.475, -1.375)
CYLINDER = cylinder(-2.0, 1.6, 0.125, FLOOR, FLOOR + 1.4)
TABLE = [
    box(-1.6, -1.8, FLOOR + 0.71, -0.4, -1.0, FLOOR + 0.75),
    *[box(x, y, FLOOR, x + 0.05, y + 0.05, FLOOR + 0.71) for x in (-1.6, -0.45) for y in (-1.8, -1.05)],
]


def furnished_room():
    return room() + [PERSON, CYLINDER] + TABLE


@pytest.fixture(scope="module")
def furnished_surface() -> Measurements:
    return measure(surface_cloud(furnished_room()), position=(0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def furnished_lidar() -> Measurements:
    # Ouster OS0-like: 32 beams over +-45 deg, so the ceiling of a small room is seen.
    return measure(lidar_cloud(furnished_room(), PATH, beams=32, fov=45.0), position=(0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def furnished_lidar16() -> Measurements:
    return measure(lidar_cloud(furnished_room(), PATH, beams=16, fov=15.0, seed=1), position=(0.0, 0.0, 0.0))


def persons(m: Measurements):
    return [o for o in m.objects if o.person_sized]


def near(o, xy, tol=0.3):
    return abs(o.centre[0] - xy[0]) <= tol and abs(o.centre[1] - xy[1]) <= tol


# --------------------------------------------------------------------------------------------------
# Floor, ceiling, room


@pytest.mark.parametrize("scene", ["furnished_surface", "furnished_lidar"])
def test_floor_and_ceiling_heights(scene, request):
    m = request.getfixturevalue(scene)
    assert m.floor_z == pytest.approx(FLOOR, abs=0.05)
    assert m.ceiling_z == pytest.approx(FLOOR + ROOM_H, abs=0.05)
    assert m.room_height == pytest.approx(ROOM_H, abs=0.05)


def test_16_beam_lidar_never_reports_a_wrong_ceiling(furnished_lidar16):
    m = furnished_lidar16
    assert m.floor_z == pytest.approx(FLOOR, abs=0.05)
    # +-15 deg beams barely reach a 2.1 m-high ceiling in a 6 m room: None is fine, a wrong number is not.
    assert m.ceiling_z is None or m.ceiling_z == pytest.approx(FLOOR + ROOM_H, abs=0.05)


def test_extent_and_floor_area(furnished_surface):
    m = furnished_surface
    assert m.extent.size_x == pytest.approx(6.2, abs=0.25)
    assert m.extent.size_y == pytest.approx(5.2, abs=0.25)
    assert 24 <= m.floor_area_seen_m2 <= 34  # 6 x 5 m inside the walls
    assert m.free_floor_area_m2 < m.floor_area_seen_m2 - 1.0  # the objects take floor


# --------------------------------------------------------------------------------------------------
# Objects


@pytest.mark.parametrize("scene", ["furnished_surface", "furnished_lidar", "furnished_lidar16"])
def test_lying_person_detected_at_its_position(scene, request):
    m = request.getfixturevalue(scene)
    ps = persons(m)
    assert len(ps) == 1, [o.model_dump() for o in m.objects]
    p = ps[0]
    assert p.posture == "lying"
    assert near(p, (1.475, -1.375))
    assert p.height == pytest.approx(0.30, abs=0.06)
    assert 1.4 <= p.length <= 2.1


@pytest.mark.parametrize("scene", ["furnished_surface", "furnished_lidar"])
def test_cylinder_height_and_shape(scene, request):
    m = request.getfixturevalue(scene)
    cyl = [o for o in m.objects if near(o, (-2.0, 1.6))]
    assert len(cyl) == 1, [o.model_dump() for o in m.objects]
    c = cyl[0]
    assert c.height == pytest.approx(1.4, abs=0.06)
    assert c.posture == "standing"
    assert c.shape == "vertical cylinder-like"
    assert c.length <= 0.4
    assert not c.person_sized


def test_table_is_an_object_not_a_person(furnished_surface):
    tables = [o for o in furnished_surface.objects if near(o, (-1.0, -1.4), 0.35)]
    assert len(tables) == 1
    assert tables[0].height == pytest.approx(0.75, abs=0.06)
    assert not tables[0].person_sized
    assert len(furnished_surface.objects) == 3


@pytest.mark.parametrize("sampler", ["surface", "lidar16", "lidar32"])
def test_empty_room_has_no_objects(sampler):
    prims = room()
    if sampler == "surface":
        p = surface_cloud(prims, seed=3)
    else:
        p = lidar_cloud(
            prims, PATH, beams=16 if sampler == "lidar16" else 32, fov=15 if sampler == "lidar16" else 22.5, seed=3
        )
    m = measure(p, position=(0, 0, 0))
    assert m.objects == [], [o.model_dump() for o in m.objects]
    assert m.floor_z == pytest.approx(FLOOR, abs=0.05)
    assert m.passable is True


def test_tilted_floor_is_followed():
    rot = np.deg2rad(1.5)  # odometry drift: the whole scene pitched by 1.5 degrees about y
    R = np.array([[np.cos(rot), 0, np.sin(rot)], [0, 1, 0], [-np.sin(rot), 0, np.cos(rot)]])
    p = surface_cloud(room() + [PERSON], seed=5) @ R.T
    m = measure(p, position=(0, 0, 0))
    assert m.floor_tilt_deg == pytest.approx(1.5, abs=0.4)
    assert len(persons(m)) == 1
    assert m.objects and len(m.objects) == 1


# --------------------------------------------------------------------------------------------------
# Clearance


def corridor(obstacle_width: float | None, length=10.0, width=1.8):
    y0, y1 = -width / 2, width / 2
    prims = [
        box(-length / 2, y0, FLOOR - 0.1, length / 2, y1, FLOOR),
        box(-length / 2, y0, FLOOR + ROOM_H, length / 2, y1, FLOOR + ROOM_H + 0.1),
        box(-length / 2, y0 - 0.1, FLOOR, length / 2, y0, FLOOR + ROOM_H),
        box(-length / 2, y1, FLOOR, length / 2, y1 + 0.1, FLOOR + ROOM_H),
    ]
    if obstacle_width:
        prims.append(box(0.8, y0, FLOOR, 1.3, y0 + obstacle_width, FLOOR + 0.8))  # crate against the wall
    return prims


@pytest.mark.parametrize(
    "obstacle,expected,passable",
    [(None, 1.8, True), (0.9, 0.9, True), (1.4, 0.4, False)],
)
def test_corridor_clearance(obstacle, expected, passable):
    path = [(-2.0 + 0.5 * i, 0.0) for i in range(6)]
    p = lidar_cloud(corridor(obstacle), path, beams=32, fov=22.5, seed=7)
    m = measure(p, position=(0, 0, 0))
    assert m.clearance_m == pytest.approx(expected, abs=0.15)
    assert m.passable is passable
    if obstacle:
        assert 0.6 <= m.clearance_at[0] <= 1.5  # the bottleneck is beside the crate
        assert len(m.objects) == 1 and not m.objects[0].person_sized
    else:
        assert m.objects == []


def test_robot_width_decides_passable():
    path = [(-2.0 + 0.5 * i, 0.0) for i in range(6)]
    p = lidar_cloud(corridor(0.9), path, beams=32, fov=22.5, seed=7)
    assert measure(p, robot_width=0.6).passable is True
    assert measure(p, robot_width=1.2).passable is False


# --------------------------------------------------------------------------------------------------
# Vocabulary


@pytest.mark.parametrize(
    "question,found_full,found_empty",
    [
        ("Is there a person lying on the floor?", True, False),
        ("any casualty here", True, False),
        ("Is a victim standing here?", False, False),
        ("Any obstacles?", True, False),
        ("How many objects?", True, False),
        ("Is there anything taller than 1 m?", True, False),
        ("objects higher than 50 cm", True, False),
        ("anything taller than 2 m", False, False),
        ("Is there a gas cylinder?", True, False),
        ("How high is the ceiling?", True, True),
        ("Is the ceiling lower than 2 m?", False, False),
        ("Is the ceiling higher than 2 m?", True, True),
        ("How big is the room?", True, True),
        ("Can the robot pass?", True, True),
        ("Is the corridor blocked?", False, False),
        ("What colour is the door?", None, None),
        ("Is there a red object?", None, None),
        ("Who owns this building?", None, None),
    ],
)
def test_vocabulary(question, found_full, found_empty, furnished_surface):
    empty = measure(surface_cloud(room(), seed=3), position=(0, 0, 0))
    for m, want in ((furnished_surface, found_full), (empty, found_empty)):
        text, found, details = answer_question(question, m)
        assert found is want, (question, text)
        assert isinstance(text, str) and text
        json.dumps(details)
        if want is None:
            assert "only answer geometric questions" in text


# Twenty questions outside the vocabulary: colours, text, materials, states, and counts or presence of
# classes the analyst cannot tell apart by size and shape. Each is unknown, with the reason, whatever
# the node holds (a furnished room with a person, a cylinder and a table: a count of 3 objects).
OUT_OF_VOCABULARY = [
    "What colour is the door?",
    "Is there a red object?",
    "What does the sign on the wall say?",
    "Is there any text written on the crates?",
    "What material is the floor made of?",
    "Is the table wooden or metal?",
    "Is it hot in here?",
    "Is there a fire?",
    "Is the door open?",
    "Is the person alive?",
    "Are the lights switched on?",
    "How many rooms are there?",
    "How many doors are there?",
    "How many chairs are there?",
    "How many cars are there?",
    "How many tables are in this room?",
    "Is there a car?",
    "Is there a window?",
    "Who owns this building?",
    "Is there a chair taller than 1 m?",
]


@pytest.mark.parametrize("question", OUT_OF_VOCABULARY)
def test_questions_outside_the_vocabulary_are_unknown_with_the_reason(question, furnished_surface):
    assert len(OUT_OF_VOCABULARY) == 20
    text, found, details = answer_question(question, furnished_surface)
    assert found is None, (question, text)
    assert details["topic"] in ("unknown", "unanswerable") and details["reason"], details
    assert text.startswith(f"Unknown: {details['reason']}.") and "only answer geometric questions" in text
    assert "object_ids" not in details  # nothing counted: no detections for query-all to count


def test_counting_what_it_does_not_count_is_unknown_not_a_count(furnished_surface):
    # The room topic measures one area: "how many rooms?" is no count of anything measured.
    for q in ("How many rooms?", "count the rooms", "number of doors"):
        text, found, details = answer_question(q, furnished_surface)
        assert found is None and "it counts only" in details["reason"], (q, text)
    # What it does count stays counted.
    assert answer_question("How many objects?", furnished_surface)[2]["count"] == 3
    assert answer_question("How many people are lying here?", furnished_surface)[1] is True


def test_every_floor_dependent_answer_is_unknown_on_an_unreliable_floor(furnished_surface):
    m = furnished_surface.model_copy(update={"floor_unreliable": "14% of the points lie more than 10 cm below it"})
    for q in ("Is there a person lying on the floor?", "How many objects?", "How high is the ceiling?",
              "How big is the room?", "Are there gas cylinders?", "anything taller than 1 m"):  # fmt: skip
        text, found, details = answer_question(q, m)
        assert found is None and text.startswith("Unknown: the floor estimate is unreliable (14% "), (q, text)
    # clearance says it in its own words (measure sets clearance_unknown with the same reason)
    why = "the floor estimate is unreliable"
    m = m.model_copy(update={"clearance_m": None, "passable": None, "clearance_unknown": why})
    assert answer_question("Is the corridor blocked?", m)[:2] == (f"Clearance unknown: {why}.", None)


def test_objects_seen_too_sparsely_make_a_no_unknown(furnished_surface):
    thin = [o.model_copy(update={"density": 20.0}) for o in furnished_surface.objects]
    m = furnished_surface.model_copy(update={"objects": thin})
    text, found, details = answer_question("Is there a person lying on the floor?", m)
    assert found is None and "too sparsely" in details["reason"] and "20 points per m2" in text
    # the objects are still there to count: their existence does not rest on their shape
    assert answer_question("How many objects?", m)[2]["count"] == 3


def test_a_degraded_node_says_so():
    p = surface_cloud(furnished_room(), seed=9)
    snap = NodeSnapshot(node_id=1, position=np.zeros(3), orientation=np.array([0, 0, 0, 1.0]), points=p)
    plain = BuiltinBackend().answer(snap, "Is there a person lying on the floor?")
    snap.extra["degraded"] = True
    a = BuiltinBackend().answer(snap, "Is there a person lying on the floor?")
    assert a.answer.startswith("Degraded node: ") and a.answer.endswith(plain.answer)
    assert a.details["degraded"] is True and a.found is plain.found is True


@pytest.fixture(scope="module")
def one_cylinder() -> Measurements:
    return measure(lidar_cloud(room() + [CYLINDER], PATH, beams=32, fov=45.0, seed=2), position=(0, 0, 0))


# Limits around what was measured (h: the cylinder's height, w: its footprint length, c: the ceiling's
# height); comparisons are strict, in m, cm or mm, with a decimal point or comma.
@pytest.mark.parametrize(
    "template, found",
    [
        ("Is there anything taller than {h_lo:.2f} m?", True),
        ("Is there anything taller than {h:.3f} m?", False),
        ("Is there anything taller than {h_hi:.2f} m?", False),
        ("anything higher than {h_lo_cm:.0f} cm", True),
        ("anything higher than {h_hi_mm:.0f} mm", False),
        ("anything over {h_lo_comma} m", True),
        ("anything shorter than {h_hi:.2f} m", True),
        ("anything shorter than {h:.3f} m", False),
        ("anything shorter than {h_lo:.2f} m", False),
        ("anything longer than {w_lo:.2f} m", True),  # length: the footprint, not the height
        ("anything longer than {w_hi:.2f} m", False),
        ("anything bigger than {h_lo:.2f} m", True),  # the largest dimension
        ("anything bigger than {h_hi:.2f} m", False),
        ("Is the ceiling lower than {c_hi:.2f} m?", True),
        ("Is the ceiling lower than {c:.3f} m?", False),
        ("Is the ceiling lower than {c_lo:.2f} m?", False),
        ("Is the ceiling higher than {c_lo:.2f} m?", True),
        ("Is the ceiling higher than {c_hi:.2f} m?", False),
    ],
)
def test_size_and_ceiling_comparisons_at_their_limits(template, found, one_cylinder):
    m = one_cylinder
    (o,) = m.objects
    assert o.height == pytest.approx(1.4, abs=0.05) and m.room_height is not None
    h, w, c = o.height, o.length, m.room_height
    question = template.format(
        h=h,
        h_lo=h - 0.05,
        h_hi=h + 0.05,
        h_lo_cm=(h - 0.05) * 100,
        h_hi_mm=(h + 0.05) * 1000,
        h_lo_comma=f"{h - 0.05:.2f}".replace(".", ","),
        w_lo=w - 0.05,
        w_hi=w + 0.05,
        c=c,
        c_lo=c - 0.05,
        c_hi=c + 0.05,
    )
    text, got, details = answer_question(question, m)
    assert got is found, (question, text)
    assert details["topic"] == ("ceiling" if "ceiling" in question else "size")


def test_count_answer_names_the_number(furnished_surface):
    text, found, details = answer_question("count objects", furnished_surface)
    assert found is True and details["count"] == 3 and text.startswith("3 object(s) on the floor: object 0 at (")


def test_vocabulary_table_is_printable():
    assert len(VOCABULARY) >= 7
    for pattern, description in VOCABULARY:
        assert isinstance(pattern, str) and isinstance(description, str) and description


def test_summary_is_short_and_factual(furnished_surface):
    s = summary_text(furnished_surface)
    assert len(s) <= 800
    assert re.search(r"Ceiling 2\.(59|60|61) m above the floor\.", s), s
    assert "3 object(s) on the floor here: " in s and "m high (lying, person-sized)" in s


def test_backend_answers_deterministically():
    p = surface_cloud(furnished_room(), seed=9)
    snap = NodeSnapshot(
        node_id=4, position=np.zeros(3), orientation=np.array([0, 0, 0, 1.0]), points=p, content_hash="abc"
    )
    b = BuiltinBackend()
    assert (b.name, b.model, b.prompt_version) == ("builtin", "geometric-analyst-1", "24")
    a1 = b.answer(snap, "Is there a person lying on the floor?")
    a2 = BuiltinBackend().answer(snap, "Is there a person lying on the floor?")
    assert isinstance(a1, Answer) and a1.found is True
    assert a1.backend == "builtin" and a1.model == "geometric-analyst-1"
    assert a1.answer == a2.answer and a1.details == a2.details
    assert a1.details["measurements"]["objects"]
    json.dumps(a1.details)
    # What it found, with positions: the lying person-sized object it counted, as measured.
    (d,) = a1.detections
    (o,) = [o for o in a1.details["measurements"]["objects"] if o["id"] in a1.details["object_ids"]]
    assert d.label == "person-sized object, lying" and d.position == o["centre"] and d.confidence is None
    assert d.size == [o["length"], o["width"], o["height"]] and a1.detections == a2.detections
    assert BuiltinBackend().answer(snap, "What colour is the door?").detections == []


def test_gas_cylinders_are_cylinders_of_a_gas_cylinder_height():
    prims = room() + [cylinder(1.0, 1.5, 0.12, FLOOR, FLOOR + 1.4), cylinder(-1.5, 1.0, 0.15, FLOOR, FLOOR + 0.9)]
    m = measure(lidar_cloud(prims, PATH, beams=32, fov=22.5, seed=5), position=(0, 0, 0))
    for question, heights in [
        ("Are there gas cylinders?", [1.4]),
        ("any cylinders?", [0.9, 1.4]),
        ("any oxygen bottles?", [1.4]),
    ]:
        text, found, details = answer_question(question, m)
        hits = [o for o in m.objects if o.id in details["object_ids"]]
        assert sorted(round(o.height, 1) for o in hits) == heights, (question, text)


@pytest.mark.parametrize("beams,fov,seed", [(16, 15.0, 0), (32, 22.5, 1)])
def test_a_gas_cylinder_beside_a_wall_is_one_but_a_square_post_is_not(beams, fov, seed):
    # 10 cm in front of the -x wall: its back lies in the wall band, which gives it back (it stands
    # out of the band and stops under the wall's height). Its round arc tells it from a square post
    # of the same size there (a jamb's stub, a pilaster).
    prims = room() + [
        cylinder(-2.78, 0.6, 0.12, FLOOR, FLOOR + 1.4),
        box(-2.9, -1.12, FLOOR, -2.66, -0.88, FLOOR + 1.4),
    ]
    m = measure(lidar_cloud(prims, PATH, beams=beams, fov=fov, seed=seed), position=(0, 0, 0))
    (cyl,) = [o for o in m.objects if near(o, (-2.78, 0.6), 0.15)]
    assert cyl.round and cyl.kind == "gas cylinder" and cyl.diameter == pytest.approx(0.24, abs=0.06)
    assert all(o.kind is None for o in m.objects if near(o, (-2.78, -1.0), 0.3))
    text, found, details = answer_question("how many gas cylinders are there?", m)
    assert found is True and details["object_ids"] == [cyl.id], text


@pytest.mark.parametrize("gap", [0.12, 0.2])
def test_a_barrel_beside_a_crate_is_a_barrel_and_a_crate(gap):
    # Joined across the gap into one component, they are cut apart where the surface recedes; the
    # crate is lower, but it stands on the floor: two objects, not a desk with a monitor on it.
    prims = room() + [
        cylinder(1.0, 1.2, 0.29, FLOOR, FLOOR + 0.88),
        box(1.29 + gap, 0.95, FLOOR, 1.79 + gap, 1.45, FLOOR + 0.45),
    ]
    for seed, (beams, fov) in enumerate([(16, 15.0), (32, 22.5)]):
        m = measure(lidar_cloud(prims, PATH, beams=beams, fov=fov, seed=seed), position=(0, 0, 0))
        assert sorted(str(o.kind) for o in m.objects) == ["barrel", "crate"], [o.model_dump() for o in m.objects]
        assert answer_question("how many barrels are there?", m)[2]["object_ids"] != []


@pytest.mark.parametrize("at,yaw", [((1.8, 1.2), 30), ((-2.4, -1.9), 60), ((2.5, 1.8), 0)])
def test_a_crate_is_a_solid_box_whichever_of_its_faces_lidar_sees(at, yaw):
    # Two passes of a 16-beam lidar see its faces run on at every height its rings reach. Measured
    # along only its rectangle's first axis (the short side, when the long one is across it), or with
    # the heights between two rings counted as gaps, it was no solid box: no crate.
    crate = obox(at[0], at[1], 0.5, 0.45, FLOOR, FLOOR + 0.45, yaw)
    cloud = lidar_cloud(room() + [crate], [(-1.0, 0.0), (0.0, 0.0)], beams=16, fov=15.0, seed=1)
    m = measure(cloud, position=(0, 0, 0))
    (o,) = [o for o in m.objects if near(o, at, 0.4)]
    assert o.kind == "crate" and o.solid >= 0.75, o.model_dump()
    assert answer_question("how many crates are there?", m)[2]["object_ids"] == [o.id]


@pytest.mark.parametrize("gap", [0.15, 0.2])
def test_two_crates_in_a_row_a_hand_apart_are_two_crates(gap):
    # Grouped across the gap (what lies within 0.2 m is one footprint), they were one box 1.2 m long:
    # too long for a crate. No point of theirs lies in the band between them, at any height.
    prims = room() + [
        box(0.5, -2.45, FLOOR, 1.0, -1.95, FLOOR + 0.45),
        box(1.0 + gap, -2.45, FLOOR, 1.5 + gap, -1.95, FLOOR + 0.4),
    ]
    for seed, (beams, fov) in enumerate([(16, 15.0), (32, 22.5)]):
        m = measure(lidar_cloud(prims, PATH, beams=beams, fov=fov, seed=seed), position=(0, 0, 0))
        assert [o.kind for o in m.objects] == ["crate", "crate"], [o.model_dump() for o in m.objects]
        assert len(answer_question("how many crates are there?", m)[2]["object_ids"]) == 2


def test_a_barrel_cut_by_a_ring_gap_is_one_barrel():
    # 3 cm from the wall, seen by 32 beams: a sparse band across its front cut it into two halves,
    # each fitting a 0.55-0.60 m circle (two barrels). Arcs of one circle share its centre.
    prims = room() + [cylinder(-2.68, 0.6, 0.29, FLOOR, FLOOR + 0.88)]
    m = measure(lidar_cloud(prims, PATH, beams=32, fov=22.5, seed=1), position=(0, 0, 0))
    (barrel,) = m.objects
    assert barrel.kind == "barrel" and barrel.diameter == pytest.approx(0.58, abs=0.04)
    assert answer_question("how many barrels are there?", m)[2]["object_ids"] == [barrel.id]


def _front_arc(rng, cx, cy, viewer, n=400, r=0.29, top=0.9):
    """Points on the side of a drum (``r`` m across, ``top`` m high) facing ``viewer``, smeared 3 cm."""
    a = np.arctan2(viewer[1] - cy, viewer[0] - cx) + np.radians(rng.uniform(-100, 100, n))
    rr = r + rng.normal(0, 0.03, n)
    return np.c_[cx + rr * np.cos(a), cy + rr * np.sin(a), rng.uniform(0.05, top, n)]


def _front_face(rng, x0, x1, y, n=400, top=0.9):
    """Points on a box's face from x0 to x1 at y, smeared 3 cm."""
    return np.c_[rng.uniform(x0, x1, n), y + rng.normal(0, 0.03, n), rng.uniform(0.05, top, n)]


def test_a_row_of_drums_is_split_where_a_drum_stands_either_side_of_the_valley():
    # Between two drums the surface facing the sensor recedes behind both their middles; each part must
    # be a round drum's arc, so a recess between two boxes or one drum alone is not cut.
    rng = np.random.default_rng(3)
    viewer = np.array([0.4, -3.0])
    pair = np.r_[_front_arc(rng, 0.0, 0.0, viewer), _front_arc(rng, 0.77, 0.05, viewer)]
    parts = split_drum_row(pair, pair[:, 2], viewer)
    assert parts is not None and sorted(sorted(q.tolist()) for q in parts) == [list(range(400)), list(range(400, 800))]
    drum = _front_arc(rng, 0.0, 0.0, viewer)
    assert split_drum_row(drum, drum[:, 2], viewer) is None
    boxes = np.r_[
        _front_face(rng, -0.3, 0.3, -0.3), _front_face(rng, 0.45, 1.05, -0.3), _front_face(rng, 0.3, 0.45, 0.0, 60)
    ]
    assert split_drum_row(boxes, boxes[:, 2], viewer) is None
    low = np.r_[_front_arc(rng, 0.0, 0.0, viewer, top=0.5), _front_arc(rng, 0.77, 0.05, viewer, top=0.5)]
    assert split_drum_row(low, low[:, 2], viewer) is None  # not drum-high


def in_a_doorway(thing, door):
    """A room whose +y wall has a ``door`` m wide opening at x = 1.0 (y 2.5-2.6), a room beyond it, and
    ``thing`` standing in the opening."""
    beyond = [box(-3.0, 2.6, FLOOR - 0.1, 3.0, 5.6, FLOOR), box(-3.0, 5.6, FLOOR, 3.0, 5.7, FLOOR + ROOM_H)]
    return room(door=(1.0, door)) + beyond + [thing]


def one_pass_and_two(prims):
    """Clouds of ``prims`` seen by 16 and 32 beams, from one pass along ``PATH`` and from two: a node's cloud
    holds passes a little apart (drift between visits)."""
    for seed, (beams, fov) in enumerate([(16, 15.0), (32, 22.5)]):
        first = lidar_cloud(prims, PATH, beams=beams, fov=fov, seed=seed)
        again = lidar_cloud(prims, [(x, y + 0.5) for x, y in PATH], beams=beams, fov=fov, seed=seed + 7)
        yield first
        yield np.concatenate([first, again + np.array([0.04, 0.03, 0.0])])


def wall_line(*spans):
    """5 cm cells along a wall line over (start, end, column height) spans: positions, heights."""
    s = [np.arange(a, b + 1e-9, 0.05) for a, b, _ in spans]
    return np.concatenate(s), np.concatenate([np.full(len(x), hh) for x, (_, _, hh) in zip(s, spans)])


@pytest.mark.parametrize("door", [0.8, 0.9])
def test_a_gas_cylinder_left_in_a_doorway_is_no_wall(door):
    # The cylinder stands in the wall's line, in the door opening: the wall's run bridged the gaps beside
    # it (0.25 m or less), or the wall's line, prolonged past the jamb, took it.
    for cloud in one_pass_and_two(in_a_doorway(cylinder(1.0, 2.55, 0.14, FLOOR, FLOOR + 1.52), door)):
        m = measure(cloud, position=(0, 0, 0))
        found = [o for o in m.objects if o.kind == "gas cylinder"]
        assert [near(o, (1.0, 2.55), 0.15) for o in found] == [True], [o.model_dump() for o in m.objects]
        assert answer_question("how many gas cylinders are there?", m)[2]["object_ids"] == [found[0].id]


def test_a_crate_filling_a_door_opening_is_no_wall():
    # 0.5 m wide in a 0.65 m opening: no gap beside it once a node's passes smear it, and the wall's run
    # went on through it. Lidar sees the wall beside it higher than the crate stands.
    for cloud in one_pass_and_two(in_a_doorway(box(0.75, 2.35, FLOOR, 1.25, 2.75, FLOOR + 0.45), 0.65)):
        m = measure(cloud, position=(0, 0, 0))
        found = [o for o in m.objects if o.kind == "crate"]
        assert [near(o, (1.0, 2.55), 0.15) for o in found] == [True], [o.model_dump() for o in m.objects]
        assert answer_question("how many crates are there?", m)[2]["object_ids"] == [found[0].id]


def test_what_stands_in_a_walls_line_is_told_from_the_wall_by_the_wall_running_on_past_its_gaps():
    from datagraph_cli.geometry.walls import standing_in_line

    wall, door = (0, 1.0, 1.4), (1.2, 1.5, 1.3)
    assert standing_in_line(*wall_line(wall, door, (1.7, 2.7, 1.4))) == [pytest.approx((1.2, 1.5))]
    assert standing_in_line(*wall_line(wall, door, (1.7, 2.0, 1.4))) == []  # the wall ends 0.3 m on
    assert standing_in_line(*wall_line(wall, (1.15, 1.5, 1.3), (1.6, 2.7, 1.4))) == []  # 0.1 m gaps: the wall
    sparse = [(0.3 * k, 0.3 * k + 0.15, 1.4) for k in range(10)]
    assert standing_in_line(*wall_line(*sparse)) == []  # a wall seen sparsely breaks all along
    assert standing_in_line(*wall_line(wall, (1.2, 2.0, 1.3), (2.2, 3.2, 1.4))) == []  # 0.85 m: between doors


def test_what_fills_a_door_opening_to_its_jambs_is_told_from_the_wall_by_standing_lower_than_it():
    from datagraph_cli.geometry.walls import standing_in_line

    wall, beyond = (0, 1.0, 1.4), (1.65, 2.7, 1.5)
    drum = wall_line(wall, (1.05, 1.6, 0.88), beyond)
    assert standing_in_line(*drum) == [pytest.approx((1.05, 1.6), abs=0.06)]  # to a cell
    assert standing_in_line(*wall_line(wall, (1.05, 1.6, 1.2), beyond)) == []  # the wall seen a little lower
    assert standing_in_line(*wall_line(wall, (1.05, 1.6, 0.2), beyond)) == []  # floor smear, no box
    assert standing_in_line(*wall_line(wall, (1.05, 2.0, 0.88), (2.05, 3.0, 1.5))) == []  # 1 m: no box
    assert standing_in_line(*wall_line((0, 1.0, 0.9), (1.05, 1.6, 0.5), (1.65, 2.7, 0.9))) == []  # a wall seen low
    # The jamb's foot, seen lower than the wall and still higher than the crate beside it, is no crate's.
    crate = wall_line(wall, (1.05, 1.15, 0.65), (1.2, 1.6, 0.45), beyond)
    assert standing_in_line(*crate) == [pytest.approx((1.2, 1.6), abs=0.06)]
    # A drum's end slice, its flank seen with the jamb's edge, is the drum's: a drum stands above a jamb's foot.
    drum_by_jamb = wall_line(wall, (1.05, 1.5, 0.88), (1.55, 1.6, 1.07), beyond)
    assert standing_in_line(*drum_by_jamb) == [pytest.approx((1.05, 1.6), abs=0.06)]


def test_too_few_points_is_undecided():
    m = measure(np.zeros((5, 3)))
    assert m.floor_z is None
    text, found, _ = answer_question("any obstacles?", m)
    assert found is None


# --------------------------------------------------------------------------------------------------
# Scenes like the sample building: a corridor with a casualty, a row of gas cylinders, a standing person


@pytest.mark.parametrize("sensor_height", [0.3, 0.5, 0.8])
def test_person_lying_in_a_corridor_seen_by_16_beams(sensor_height):
    F = -sensor_height
    prims = [
        box(-5, -0.9, F - 0.1, 5, 0.9, F),
        box(-5, -1.0, F, 5, -0.9, F + 2.6),
        box(-5, 0.9, F, 5, 1.0, F + 2.6),
        box(-5, -0.9, F + 2.6, 5, 0.9, F + 2.7),
        box(0.5, 0.3, F, 2.25, 0.75, F + 0.3),  # a body along the corridor, beside the wall
    ]
    path = [(-2.0 + 0.5 * i, -0.3) for i in range(6)]
    m = measure(lidar_cloud(prims, path, beams=16, fov=15, seed=11), position=(0, -0.3, 0))
    assert m.floor_z == pytest.approx(F, abs=0.05)
    assert len(m.objects) == 1
    (p,) = persons(m)
    assert p.posture == "lying" and near(p, (1.375, 0.525))
    assert m.clearance_m == pytest.approx(1.2, abs=0.2)  # between the body and the far wall
    assert m.passable is True
    text, found, _ = answer_question("Is there a casualty lying on the floor?", m)
    assert found is True and "person-sized" in text


def test_a_pair_of_gas_cylinders_2_cm_from_a_wall_is_two_gas_cylinders():
    # As the simulator leaves them in a corridor, 8 cm apart: what stood in front of the wall's band
    # was a shallow arc of each (not round), or less.
    prims = room() + [cylinder(x, 2.5 - 0.02 - 0.12, 0.12, FLOOR, FLOOR + 1.52) for x in (0.3, 0.62)]
    for seed, (beams, fov) in enumerate([(16, 15.0), (32, 22.5)]):
        m = measure(lidar_cloud(prims, PATH, beams=beams, fov=fov, seed=seed), position=(0, 0, 0))
        assert sorted(round(o.centre[0], 1) for o in m.objects if o.kind == "gas cylinder") == [0.3, 0.6], [
            o.model_dump() for o in m.objects
        ]
        text, found, details = answer_question("how many gas cylinders are there?", m)
        assert found is True and len(details["object_ids"]) == 2, text


def test_row_of_gas_cylinders_is_counted_as_columns():
    # 3 cm from the wall, their backs lie in its band: given back (they stand out of it), each is a
    # half circle, flanks and all; the row is cut between them, not through a cylinder's middle where
    # the voxel grid leaves a sparse slice with the wall behind it.
    prims = room() + [cylinder(-2.85, 0.3 * k, 0.12, FLOOR, FLOOR + 1.4) for k in range(3)]
    prims.append(cylinder(1.0, 1.5, 0.12, FLOOR, FLOOR + 1.4))
    for seed, (beams, fov) in enumerate([(16, 15.0), (32, 22.5)]):
        m = measure(lidar_cloud(prims, PATH, beams=beams, fov=fov, seed=seed), position=(0, 0, 0))
        cyl = [o for o in m.objects if o.shape == "vertical cylinder-like"]
        assert len(cyl) == 4 == len(m.objects), [o.model_dump() for o in m.objects]
        assert all(1.2 <= o.height <= 1.45 and not o.person_sized for o in cyl)
        for k in range(3):
            assert any(near(o, (-2.85, 0.3 * k), 0.15) for o in cyl)
        text, found, details = answer_question("Are there gas cylinders?", m)
        assert found is True and len(details["object_ids"]) == 4 and "not verifiable" in text
        assert answer_question("Is there a person?", m)[1] is False


def test_a_room_the_robot_stood_in_is_the_places_own_though_its_pose_is_at_the_door():
    # A place whose pose (one scan's) lies in the corridor by the door, but whose scans were taken in the
    # room too: the room's drum was "beyond a door", counted by no place when the room has none of its own.
    corridor = [
        box(-3.0, 2.6, FLOOR - 0.1, 3.0, 4.6, FLOOR),
        box(-3.0, 2.6, FLOOR + ROOM_H, 3.0, 4.6, FLOOR + ROOM_H + 0.1),
        box(-3.0, 4.6, FLOOR, 3.0, 4.7, FLOOR + ROOM_H),
    ]
    prims = room() + corridor + [cylinder(-1.5, -1.0, 0.29, FLOOR, FLOOR + 0.88)]
    into_and_out = [(1.0 - 0.5 * i, 3.6) for i in range(4)] + [(1.0, 3.0), (1.0, 2.0), (1.0, 1.0), (0.5, 0.5)]
    into_and_out += [(0.0, 0.0), (0.5, 0.5), (1.0, 1.5), (1.0, 3.0)]
    cloud = lidar_cloud(prims, into_and_out, beams=16, fov=15.0, seed=1)
    stood = np.repeat(np.array(into_and_out), 3, axis=0)  # three scans at each pose
    (drum,) = [o for o in measure(cloud, position=(1.0, 3.4, 0.0)).objects if o.kind == "barrel"]
    assert not drum.in_node_area  # by its pose alone, the corridor's place
    m = measure(cloud, position=(1.0, 3.4, 0.0), stood_at=stood)
    (drum,) = [o for o in m.objects if o.kind == "barrel"]
    assert drum.in_node_area and near(drum, (-1.5, -1.0))
    assert len(answer_question("How many barrels are there?", m)[2]["object_ids"]) == 1
    # a few scans at the door (fewer than STOOD_MIN) do not make the room the place's
    m = measure(cloud, position=(1.0, 3.4, 0.0), stood_at=np.array([(1.0, 3.6)] * 20 + [(0.0, 0.0)] * 2))
    assert not [o for o in m.objects if o.kind == "barrel"][0].in_node_area


def test_a_drum_in_a_floor_seen_spread_upwards_is_unknown_not_none():
    # A vibrating sensor's rings on the floor come out lifted 10-30 cm a few metres out; over 4 x 2 m they
    # join the drum standing there into one mass 0.87 m high. "No barrel here" was said of it.
    prims = room() + [cylinder(1.5, -1.2, 0.29, FLOOR, FLOOR + 0.88)]
    cloud = lidar_cloud(prims, PATH, beams=32, fov=22.5, seed=3)
    m = measure(cloud, position=(0, 0, 0))
    assert answer_question("How many barrels are there?", m)[1] is True
    rng = np.random.default_rng(0)
    rings = np.c_[rng.uniform(-2.0, 2.0, 6000), rng.uniform(-2.0, 0.0, 6000), FLOOR + rng.uniform(0.1, 0.3, 6000)]
    m = measure(voxelize(np.concatenate([cloud, rings])), position=(0, 0, 0))
    (mass,) = m.objects
    assert mass.length >= 3.5 and mass.width >= 1.5 and mass.kind is None
    for question in ("How many barrels are there?", "Is there a person lying on the floor?", "Any gas cylinders?"):
        text, found, details = answer_question(question, m)
        assert found is None and "one mass" in text and details["reason"].startswith("no "), text


def _person(cx, cy):
    """The simulator's person standing: two legs under a torso 0.45 m across, and a head (1.72 m)."""
    out = [box(cx + dx - 0.07, cy - 0.08, FLOOR, cx + dx + 0.07, cy + 0.08, FLOOR + 0.85) for dx in (-0.11, 0.11)]
    out.append(box(cx - 0.225, cy - 0.13, FLOOR + 0.85, cx + 0.225, cy + 0.13, FLOOR + 1.45))
    out.append(box(cx - 0.1, cy - 0.11, FLOOR + 1.48, cx + 0.1, cy + 0.11, FLOOR + 1.72))
    return out


def test_a_person_is_not_cut_between_the_legs_into_two_columns():
    # Between the legs the surface recedes as between two cylinders, but above them the torso runs on:
    # no cut there. Cut, the person was a column and a gas cylinder (or two columns, neither a person).
    prims = room() + _person(1.0, 1.2)
    for passes in (1, 2):  # one pass, and two: the second 4 cm and 1 degree off (a node's cloud holds both)
        clouds = []
        for k in range(passes):
            p = lidar_cloud(prims, PATH, beams=32, fov=22.5, seed=1 + 7 * k)
            c, s = np.cos(np.deg2rad(k)), np.sin(np.deg2rad(k))
            clouds.append(np.c_[p[:, 0] * c - p[:, 1] * s + 0.04 * k, p[:, 0] * s + p[:, 1] * c + 0.03 * k, p[:, 2]])
        cloud = voxelize(np.concatenate(clouds))
        m = measure(cloud, position=(0, 0, 0))
        near_it = [o for o in m.objects if near(o, (1.0, 1.2), 0.6)]
        assert len(near_it) == 1 and near_it[0].person_sized and near_it[0].posture == "standing", [
            o.model_dump() for o in near_it
        ]
        assert answer_question("How many gas cylinders are there?", m)[1] is False


def test_a_round_thing_held_above_the_floor_is_no_gas_cylinder():
    # A round box on the wall from 0.6 m to 1.7 m up: a gas cylinder's size and shape, but nothing of it
    # stands on the floor (a cylinder 1 m from a lidar 0.6 m up is seen from 0.33 m up).
    held_up = cylinder(-2.7, 0.5, 0.12, FLOOR + 0.6, FLOOR + 1.7)
    prims = room() + [held_up, cylinder(1.5, -1.0, 0.12, FLOOR, FLOOR + 1.5)]
    m = measure(lidar_cloud(prims, PATH, beams=32, fov=22.5, seed=2), position=(0, 0, 0))
    held = [o for o in m.objects if near(o, (-2.7, 0.5), 0.3)]
    assert len(held) == 1 and held[0].round and held[0].bottom > 0.55 and held[0].kind is None, held
    standing = [o for o in m.objects if near(o, (1.5, -1.0), 0.3)]
    assert len(standing) == 1 and standing[0].kind == "gas cylinder" and standing[0].bottom < 0.3, standing


def test_standing_person_sized_column():
    prims = room() + [box(1.0, 1.0, FLOOR, 1.45, 1.25, FLOOR + 1.75)]
    m = measure(lidar_cloud(prims, PATH, beams=32, fov=45.0, seed=4), position=(0, 0, 0))
    (p,) = persons(m)
    assert p.posture == "standing" and near(p, (1.225, 1.125))
    assert answer_question("Is someone standing here?", m)[1] is True
    assert answer_question("Is there a person lying on the floor?", m)[1] is False


def test_real_kitti_scan_measures_the_road(shared_real):
    """Real HDL-64E geometry (outdoors): the ground is found ~1.73 m below the sensor, no ceiling."""
    raw = np.fromfile(shared_real / "kitti00" / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    p = raw[:, :3].astype(np.float64)
    p = voxelize(p[np.abs(p[:, :2]).max(axis=1) < 6])
    m = measure(p, position=(0, 0, 0))
    assert m.floor_z == pytest.approx(-1.73, abs=0.1)
    assert m.ceiling_z is None
    assert m.objects  # parked cars, posts
    assert len(summary_text(m)) <= 800


def test_objects_through_a_door_belong_to_the_other_room():
    """Two rooms joined by a 0.9 m door: the node in the empty one does not count the other's body,
    but it sees it: "is there ...?" is yes, with where it is; "how many ...?" counts none here."""
    a = room(sx=5.0, sy=4.0, door=(0.0, 0.9))  # door in the +y wall (y = 2)
    b = [
        box(-2.5, 2.1, FLOOR - 0.1, 2.5, 6.1, FLOOR),
        box(-2.6, 2.1, FLOOR, -2.5, 6.1, FLOOR + ROOM_H),
        box(2.5, 2.1, FLOOR, 2.6, 6.1, FLOOR + ROOM_H),
        box(-2.5, 6.1, FLOOR, 2.5, 6.2, FLOOR + ROOM_H),
    ]
    body = box(-0.9, 4.3, FLOOR, 0.85, 4.8, FLOOR + 0.3)
    prims = a + b + [body]
    p = lidar_cloud(prims, [(-0.4 + 0.2 * i, 0.8) for i in range(5)] + [(0.0, 1.6)], beams=32, fov=22.5, seed=5)
    m = measure(p, position=(0.0, 0.0, 0.0))
    bodies = [o for o in m.objects if o.person_sized]
    assert len(bodies) == 1 and bodies[0].in_node_area is False
    text, found, details = answer_question("Is there a person lying on the floor?", m)
    assert found is True and details["beyond_ids"] == details["object_ids"] == [bodies[0].id]
    assert "door opening" in text and "own area" in text
    text, found, details = answer_question("How many people are lying here?", m)
    assert found is False and details["object_ids"] == [] and details["beyond_ids"] == [bodies[0].id]
    assert answer_question("any obstacles?", m)[1] is False
    # The same cloud seen from a node in the other room counts it.
    m2 = measure(p, position=(0.0, 3.5, 0.0))
    assert answer_question("Is there a person lying on the floor?", m2)[1] is True


# --------------------------------------------------------------------------------------------------
# A body seen in part here and measured whole from a nearby place


def _places(
    crops: list[float], degraded: bool = False, prims: list | None = None, step: float = 1.5
) -> list[NodeSnapshot]:
    """Places 1..n in a row along the robot's path, ``step`` m apart from x = 0 back, each the next
    one's neighbour: place 1 sees the furnished room (or ``prims``) whole, place k + 1 the same cloud cut
    at ``crops[k]`` (a snapshot's radius ending across the body, which lies from x 0.6 to 2.35).
    ``degraded``: place 1 was mapped from degraded scans."""
    cloud = lidar_cloud(furnished_room() if prims is None else prims, PATH, beams=32, fov=45.0)
    clouds = [cloud] + [cloud[cloud[:, 0] <= x] for x in crops]
    ids = list(range(1, len(clouds) + 1))
    pos = {nid: [-step * (nid - 1), 0.0, 0.0] for nid in ids}
    edges = {nid: [m for m in (nid - 1, nid + 1) if m in pos] for nid in ids}
    snaps: dict[int, NodeSnapshot] = {}
    for nid, pts in zip(ids, clouds):
        snaps[nid] = NodeSnapshot(
            node_id=nid,
            position=np.array(pos[nid]),
            orientation=np.array([0, 0, 0, 1.0]),
            points=pts,
            extra={
                "neighbours": edges[nid],
                "nearby_nodes": {m: pos[m] for m in ids if m != nid},
                "nearby_edges": {m: edges[m] for m in ids if m != nid},
                "nearby_degraded": [1] if degraded and nid != 1 else [],
                "nearby_snapshot": lambda n: snaps[n],
                "nearby_digest": lambda n: f"digest of {n}",
                "degraded": degraded and nid == 1,
            },
        )
    return [snaps[nid] for nid in ids]


def _two_places(crop_x: float, degraded: bool = False, prims: list | None = None) -> tuple[NodeSnapshot, NodeSnapshot]:
    """Place 1 sees the room whole, place 2 (1.5 m back) the cloud cut at ``crop_x`` (``_places``)."""
    whole, part = _places([crop_x], degraded, prims)
    return whole, part


def test_a_body_seen_in_part_is_found_where_a_nearby_place_measures_it_whole():
    whole, part = _two_places(crop_x=1.2)
    backend = BuiltinBackend()
    assert not [o for o in backend.measure(part).objects if o.person_sized]  # 0.6 m of it: not a person's size
    a = backend.answer(part, "Is there a person lying on the floor?")
    assert a.found is True and "measured at node 1" in a.answer, a.answer
    assert a.details["carried"][0]["node"] == 1 and a.details["carried"][0]["points"] >= 20
    (d,) = a.detections
    assert d.label == "person-sized object, lying" and "at node 1" in d.evidence
    assert d.position[0] < 1.2 and abs(d.position[1] - (-1.375)) < 0.3  # where this place's cloud holds it
    assert d.size is not None and d.size[0] > 1.3  # the size the nearby place measures
    assert backend.answer(part, "Is there anyone here?").found is True  # a person question of either posture


def test_a_body_is_carried_from_a_place_three_edges_away():
    # Along a corridor a place can see a body through a door that only a place three edges on (in the
    # room, past the corridor's places beside the door) measures whole; the places between see none of it.
    whole, beside, _, part = _places([0.3, 0.3, 1.2], step=0.5)
    backend = BuiltinBackend()
    assert backend.answer(beside, "Is there a person lying on the floor?").found is not True
    a = backend.answer(part, "Is there a person lying on the floor?")
    assert a.found is True and a.details["carried"][0]["node"] == 1, a.answer


def test_a_carried_body_is_not_counted_nor_taken_for_a_standing_person_nor_from_a_degraded_place():
    whole, part = _two_places(crop_x=1.2)
    backend = BuiltinBackend()
    counted = backend.answer(part, "How many people are lying on the floor?")
    assert counted.found is not True and counted.detections == []  # the place that measures it counts it
    assert len(backend.answer(whole, "How many people are lying on the floor?").detections) == 1
    assert backend.answer(part, "Is someone standing here?").found is not True
    _, part_of_degraded = _two_places(crop_x=1.2, degraded=True)
    assert backend.answer(part_of_degraded, "Is there a person lying on the floor?").found is not True
    _, beside = _two_places(crop_x=0.3)  # none of the body in this place's cloud
    assert backend.answer(beside, "Is there a person lying on the floor?").found is not True


def test_a_standing_person_seen_in_part_is_found_where_a_nearby_place_measures_them_whole():
    # Through a door opening or past a shelf a place sees a slice of a standing person, too thin for one;
    # the place whose room they stand in measures them whole (free-standing: no jamb or shelf's end).
    _, part = _two_places(crop_x=1.15, prims=room() + [box(1.0, 1.0, FLOOR, 1.45, 1.25, FLOOR + 1.75)])
    backend = BuiltinBackend()
    assert not [o for o in backend.measure(part).objects if o.person_sized]
    a = backend.answer(part, "Is someone standing here?")
    assert a.found is True and "measured at node 1" in a.answer, a.answer
    (d,) = a.detections
    assert d.label == "person-sized object, standing" and d.position[0] < 1.15
    assert backend.answer(part, "Is there a person lying on the floor?").found is not True
    assert backend.answer(part, "How many people are standing here?").detections == []


def test_the_answer_cache_keys_the_nearby_places_clouds():
    """A carried body rests on a nearby place's cloud: when that cloud changes, the cached answer must not
    be taken (before, the key was this node's PLY alone)."""
    _, part = _two_places(crop_x=1.2)
    part.content_hash = "own"
    backend = BuiltinBackend()
    before = backend.answer_content(part)
    part.extra["nearby_digest"] = lambda n: "another digest"
    assert backend.answer_content(part) != before
    alone = NodeSnapshot(node_id=3, position=np.zeros(3), orientation=np.array([0, 0, 0, 1.0]), points=part.points)
    alone.content_hash = "own"
    assert backend.answer_content(alone) == "own"  # no nearby places: the node's own content key


def test_floor_seen_spread_upwards_is_not_a_body():
    """A patch of floor a vibrating sensor (or passes registered a little apart) spreads over 0.4 m of height
    has a lying body's footprint and height, but the floor is seen all through it: a body hides the floor
    under it. Before, it was person-sized (and a nearby place carried it as a body)."""
    rng = np.random.default_rng(3)
    n = 900
    patch = np.c_[rng.uniform(0.5, 2.25, n), rng.uniform(-1.6, -1.0, n), FLOOR + rng.uniform(-0.1, 0.33, n)]
    m = measure(np.r_[surface_cloud(room(), seed=4), patch], position=(0.0, 0.0, 0.0))
    (o,) = m.objects
    assert o.posture == "lying" and 1.3 <= o.length <= 2.2 and o.height < 0.65  # a body's size and posture
    assert not o.person_sized
    assert answer_question("Is there a person lying on the floor?", m)[1] is False
    body = measure(surface_cloud(room() + [PERSON], seed=4), position=(0.0, 0.0, 0.0))
    assert [o.posture for o in persons(body)] == ["lying"]  # a body on the same floor still is one


def test_a_nearby_place_that_cannot_be_read_carries_nothing_and_the_node_still_answers():
    whole, part = _two_places(crop_x=1.2)

    def unreadable(n: int) -> NodeSnapshot:
        raise StoreError(f"node {n}: its cloud n.ply is missing; rebuild the store")

    part.content_hash = "own"
    part.extra["nearby_snapshot"] = unreadable
    part.extra["nearby_digest"] = unreadable
    backend = BuiltinBackend()
    assert backend.answer_content(part) != "own"  # keyed, not raised
    a = backend.answer(part, "Is there a person lying on the floor?")
    assert a.found is not True and "carried" not in a.details
