"""The builtin analyst on the REAL built sample store (KISS-ICP nodes of sample_logs/building.mcap),
scored against the labelled scene (sample_logs/building_scene.json)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagraph_cli import load_store
from datagraph_cli.backends.builtin import BuiltinBackend
from datagraph_cli.geometry.clearance import MIN_OBSERVED
from datagraph_cli.geometry.measure import measure

pytestmark = pytest.mark.slow  # the sample store's build

SAMPLE_LOG = Path(__file__).parent.parent / "sample_logs" / "building.mcap"
SCENE = json.loads(SAMPLE_LOG.with_name("building_scene.json").read_text())
# Measured on this log: 15 of 17 in-area detections match a label (0.88); bound leaves a little room.
PRECISION_BOUND = 0.8
TIE_M = 0.25  # m: two nodes this near equally far from the person are a tie


@pytest.fixture(scope="module")
def nodes(sample_store):
    """Each node's own objects, as the analyst decides who owns them: with the nearby places' measurements."""
    store = load_store(sample_store)
    backend = BuiltinBackend()
    res = {}
    for nid, rec in store.nodes.items():
        m = backend.measure(store.snapshot(nid))
        res[nid] = (np.array(rec.position), [o for o in m.objects if o.in_node_area])
    return res


def _inside(pos, room):
    return bool(((pos[:2] > np.array(room["min"][:2])) & (pos[:2] < np.array(room["max"][:2]))).all())


def test_empty_room_node_has_no_objects(nodes):
    room = next(r for r in SCENE["rooms"] if r["empty"] and r["visited"])
    inside = [n for n, (pos, _) in nodes.items() if _inside(pos, room)]
    assert inside
    for n in inside:
        assert nodes[n][1] == [], [o.model_dump() for o in nodes[n][1]]


def test_person_found_only_at_its_nearest_node(nodes):
    """One node counts the person: the nearest to it, or one as near within ``TIE_M`` (the body lies
    about midway between nodes 4 and 6, and the labelled box holds the head, which the places measure
    apart from the body: which of two places so near a tie counts it is decided from the measurements)."""
    person = next(o for o in SCENE["objects"] if o["label"] == "person_lying")
    c = np.array(person["center"][:2])
    away = {n: float(np.hypot(*(pos[:2] - c))) for n, (pos, _) in nodes.items()}
    with_person = [n for n, (_, objs) in nodes.items() if any(o.person_sized and o.posture == "lying" for o in objs)]
    assert len(with_person) == 1
    (target,) = with_person
    assert away[target] <= min(away.values()) + TIE_M, away
    hit = next(o for o in nodes[target][1] if o.person_sized)
    assert np.hypot(*(np.array(hit.centre[:2]) - c)) < 0.5


def test_every_node_that_measures_the_person_says_so_and_one_counts_it(sample_store):
    """A question "is there ...?" is about what a node sees: every node whose cloud measures the person answers
    yes with a detection on it (the handed-over ones used to say no, and stop-on-found passed them), and
    so does a node that holds part of it where a nearby node measures it whole (carried); "how many ...?"
    counts it at one node only, and no node says yes where there is no person."""
    store = load_store(sample_store)
    backend = BuiltinBackend()
    person = next(o for o in SCENE["objects"] if o["label"] == "person_lying")
    c = np.array(person["center"][:2])
    seeing, counting, sources = [], [], []
    for nid in store.nodes:
        snap = store.snapshot(nid)
        m = backend.measure(snap)
        measured = [o for o in m.objects if o.person_sized and o.posture == "lying"]
        assert all(np.hypot(*(np.array(o.centre[:2]) - c)) < 0.5 for o in measured), nid
        yes = backend.answer(snap, "Is there a person lying on the floor?")
        carried = yes.details.get("carried") or []
        assert yes.found is bool(measured or carried), (nid, yes.answer)
        assert not (measured and carried)  # a node that measures it does not carry it
        assert len(yes.detections) == len(measured) + len(carried)
        # A carried body is placed where this node holds it: the part it sees, up to half a body off its centre.
        assert all(np.hypot(*(np.array(d.position[:2]) - c)) < (1.0 if carried else 0.5) for d in yes.detections)
        sources += [k["node"] for k in carried]
        seeing += [nid] if measured else []
        n = backend.answer(snap, "How many people are lying on the floor?")
        counting += [nid] * len(n.detections)
    assert len(seeing) >= 2  # the sample's person is measured from more than its own node
    assert set(sources) <= set(seeing)  # carried from a node that measures it
    assert len(counting) == 1 and counting[0] in seeing


def test_gas_cylinders_are_standing_columns(nodes):
    room = next(r for r in SCENE["rooms"] if r["gas_cylinders"])
    n = next(n for n, (pos, _) in nodes.items() if _inside(pos, room))
    cyl = [np.array(o["center"][:2]) for o in SCENE["objects"] if o["label"] == "gas_cylinder"]
    hits = [
        o
        for o in nodes[n][1]
        if o.shape == "vertical cylinder-like"
        and 1.2 <= o.height <= 1.7
        and min(np.hypot(*(np.array(o.centre[:2]) - c)) for c in cyl) < 0.4
    ]
    assert len(hits) >= 2, [o.model_dump() for o in nodes[n][1]]


def test_precision_of_in_area_objects(nodes):
    labels = [o for o in SCENE["objects"] if o["label"] != "light_fixture"]
    C = np.array([o["center"][:2] for o in labels])
    tp = fp = 0
    for _, objs in nodes.values():
        for o in objs:
            d = np.hypot(*(C - np.array(o.centre[:2])).T)
            ok = d.min() < 0.5 or any(
                np.all(np.abs(np.array(o.centre[:2]) - C[j]) <= np.abs(lab["size"][:2]) / 2 + 0.15)
                for j, lab in enumerate(labels)
            )
            tp, fp = tp + ok, fp + (not ok)
    assert tp + fp > 0 and tp / (tp + fp) >= PRECISION_BOUND, (tp, fp)


def test_every_node_measures_its_clearance(sample_store):
    """Rooms and corridors are seen around the robot (the far side of walls hidden, not unseen): no
    node's clearance is unknown, and the corridor's nodes offer the robot a way through."""
    store = load_store(sample_store)
    for nid, rec in store.nodes.items():
        pts, _ = store.load_points(nid)
        m = measure(pts, rec.position, other_nodes=store.nearby_nodes(nid))
        assert m.observed_near is not None and m.observed_near >= MIN_OBSERVED, (nid, m.observed_near)
        assert m.clearance_unknown is None and m.clearance_m is not None, (nid, m.notes)
        if nid in (1, 3, 4, 6):  # along the corridor
            assert m.passable is True, (nid, m.clearance_m)


def test_a_node_snapshot_reads_its_nearby_places_for_the_analyst(sample_store):
    """The builtin analyst carries a body from a nearby place: a node's snapshot gives it those places'
    snapshots and PLY digests (the answer cache keys them)."""
    store = load_store(sample_store)
    nid = min(store.nodes)
    snap = store.snapshot(nid)
    near = sorted(snap.extra["nearby_nodes"])
    assert near
    assert snap.extra["nearby_digest"](near[0]) == store.snapshot(near[0]).content_hash
    assert snap.extra["nearby_snapshot"](near[0]).node_id == near[0]
    key = BuiltinBackend().answer_content(snap)
    assert key != snap.content_key() and key == BuiltinBackend().answer_content(store.snapshot(nid))
