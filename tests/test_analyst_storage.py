"""The builtin analyst on node clouds as ``datagraph build`` wrote them: a storage room seen by the
realistic sensor (a vibrating Ouster-like 32 x 512 lidar, KISS-ICP), whose shelf, drums and crate the
smeared cloud joins into one footprint; a ward's door seen by a VLP-16, with a bedside cabinet; an
office's doorway seen by a VLP-16, a gas cylinder left standing in it; a storage room's doorway, a drum
filling it; two drums side by side, seen through a storage room's door; a crate left in a doorway.
``tests/data/README.md`` says how each cloud was made and where the objects stand."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagraph_cli.backends.builtin import answer_question
from datagraph_cli.geometry.measure import Measurements, measure
from datagraph_cli.io.ply import read_ply

DATA = Path(__file__).resolve().parent / "data"


def measured(cloud: str, position) -> Measurements:
    """The measurements of a node's cloud in ``tests/data``, taken at the node's ``position``."""
    return measure(read_ply(DATA / cloud), position=position)


def near(objects, xy, radius: float) -> list:
    """The objects whose centre lies within ``radius`` m of ``xy`` (x, y)."""
    return [o for o in objects if np.hypot(o.centre[0] - xy[0], o.centre[1] - xy[1]) < radius]


CLOUD = "storage_room_os32.ply"
POSITION = (1.7942, 1.8919, -0.062)
BARRELS = [(0.75, 5.70), (2.45, 5.73), (0.78, 4.36)]
CRATE = (1.63, 5.73)


def test_drums_and_a_crate_joined_to_a_shelf_by_a_vibrating_sensor_are_measured_apart():
    # The shelf along the west wall reaches the drum by its end and the drum the crate: one footprint
    # 5 m long and as high as the shelf, touching the wall, which was taken for the wall whole. Cut by
    # column height, the shelf stays the wall's and the drums and the crate are measured on their own.
    m = measured(CLOUD, POSITION)
    barrels = [o for o in m.objects if o.kind == "barrel"]
    crates = [o for o in m.objects if o.kind == "crate"]
    for x, y in BARRELS:
        assert len(near(barrels, (x, y), 0.35)) == 1, [o.model_dump() for o in m.objects]
    assert len(barrels) == 3
    assert len(crates) == 1 and near(crates, CRATE, 0.35) == crates
    text, found, details = answer_question("How many barrels are there?", m)
    assert found is True and len(details["object_ids"]) == 3, text


WARD = "ward_cabinet_vlp16.ply"
WARD_POSITION = (25.7342, -2.2797, 0.5463)
CABINET = (24.06, -1.30)


def test_a_bedside_cabinet_seen_from_its_corner_is_no_barrel():
    # Smeared by the passes the node holds, the cabinet's two faces fit a 0.58 m circle better than a
    # rectangle (a barrel). Their distance from that circle follows the angle round it (the corner
    # stands out, the faces' middles fall inside), where a drum's scatters about it.
    m = measured(WARD, WARD_POSITION)
    (cabinet,) = near(m.objects, CABINET, 0.4)
    assert not cabinet.round and cabinet.kind != "barrel", cabinet.model_dump()
    text, found, details = answer_question("How many barrels are there?", m)
    assert details["object_ids"] == [], text


DOORWAY = "doorway_cylinder_vlp16.ply"
DOORWAY_POSITION = (4.0463, 0.0079, 0.012)
CYLINDER = (2.34, 0.92)


def test_a_gas_cylinder_left_in_a_doorway_is_no_wall():
    # The cylinder stands in the wall's line, 0.15-0.2 m from each jamb in this cloud (two passes a little
    # apart): the wall's run went on through it, and every one of its cells was wall. The wall runs on
    # unbroken on both sides of the gaps; what lies between them stands in the opening.
    m = measured(DOORWAY, DOORWAY_POSITION)
    (cylinder,) = near(m.objects, CYLINDER, 0.3)
    assert cylinder.kind == "gas cylinder" and cylinder.in_node_area, cylinder.model_dump()
    assert cylinder.diameter is not None and abs(cylinder.diameter - 0.24) <= 0.05
    text, found, details = answer_question("How many gas cylinders are there?", m)
    assert found is True and details["object_ids"] == [cylinder.id], text


DRUM_DOORWAY = "doorway_barrel_vlp16.ply"
DRUM_DOORWAY_POSITION = (144.9938, 1.0707, 4.4366)
DRUM = (145.14, -0.5)


def test_a_drum_filling_a_doorway_is_no_wall():
    # 0.58 m across in a 1.1 m opening, smeared to its jambs: no gap parts it from the wall, whose run went on
    # through it. The wall beside it is seen 1.2-1.4 m high, the drum 0.9 m.
    m = measured(DRUM_DOORWAY, DRUM_DOORWAY_POSITION)
    (drum,) = near(m.objects, DRUM, 0.4)
    assert drum.kind == "barrel" and drum.in_node_area, drum.model_dump()
    text, found, details = answer_question("How many barrels are there?", m)
    assert found is True and details["object_ids"] == [drum.id], text


DRUM_PAIR = "drum_pair_vlp16.ply"
DRUM_PAIR_POSITION = (149.5791, -2.0348, 4.6615)
PAIR = [(149.93, -5.20), (150.70, -5.15)]


def test_two_drums_side_by_side_seen_through_a_door_are_two_drums():
    # 0.19 m apart against the back wall, seen from the corridor through the door over two passes: one
    # footprint 1.4 m long. Each drum's arc comes back to the front only at its middle, 0.35-0.45 m from
    # the valley between them: the cut between thin columns (a front within 0.15 m) was never made.
    m = measured(DRUM_PAIR, DRUM_PAIR_POSITION)
    barrels = [o for o in m.objects if o.kind == "barrel"]
    for x, y in PAIR:
        assert len(near(barrels, (x, y), 0.35)) == 1, [o.model_dump() for o in m.objects if o.centre[1] < -4.0]
    text, found, details = answer_question("How many barrels are there?", m)
    assert found is True and len(details["object_ids"]) == 2, text


CRATE_DOORWAY = "doorway_crate_vlp16.ply"
CRATE_DOORWAY_POSITION = (157.4075, 1.1529, 5.0361)
DOORWAY_CRATE = (157.17, 2.12)


def test_a_crate_in_a_doorway_is_measured_without_the_foot_of_the_jamb_beside_it():
    # 0.45 m high in the 1.1 m opening, beside the jamb's foot, which lidar sees 0.6-0.7 m high: lower than
    # the wall, so it went with the crate into one box 0.76 m long and 0.73 m high, too long for a crate.
    m = measured(CRATE_DOORWAY, CRATE_DOORWAY_POSITION)
    (crate,) = near(m.objects, DOORWAY_CRATE, 0.3)
    assert crate.kind == "crate" and crate.height < 0.55, crate.model_dump()
    text, found, details = answer_question("How many crates are there?", m)
    assert found is True and crate.id in details["object_ids"], text
