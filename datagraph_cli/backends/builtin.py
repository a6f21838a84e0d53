"""The offline ``builtin`` backend: a geometric analyst that answers from measurements of a node's cloud.

It never guesses semantics: ``datagraph_cli.geometry.measure`` measures the cloud (floor, ceiling,
extent, free floor, objects, clearance) and this module answers the topics of ``TOPICS`` from those
numbers. Every other question is unknown (``found=None``) with the reason: colour, text, material and
the identity of what it does not measure by size and shape (``CANNOT_ANSWER``), counts of what it cannot
tell apart (rooms, doors, chairs), answers resting on an unreliable floor or on objects seen too sparsely.

A node answers from its own cloud, with one exception: a lying body that a nearby place measures whole
and that this node's cloud holds part of is a yes here too (``BuiltinBackend.carried``), because a body
is long and a place often sees only its end.
"""

from __future__ import annotations

import hashlib
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from datagraph_cli.errors import DatagraphError
from datagraph_cli.geometry.floor import FLOOR_BAND
from datagraph_cli.geometry.measure import Measurements, ObjectInfo, hand_over, measure, summary_text
from datagraph_cli.geometry.objects import GAS_CYLINDER
from datagraph_cli.types import Answer, Detection, NodeSnapshot

# --------------------------------------------------------------------------------------------------
# Question vocabulary


@dataclass(frozen=True)
class Topic:
    """One thing the analyst answers: the questions that select it (``pattern``), what it measures to
    answer, and where that measurement is known to fail. docs/backends.md prints this table."""

    name: str
    pattern: str  # matched case-insensitively, in the order of TOPICS: the first match decides
    measures: str
    fails: str


_NUM = r"(\d+(?:[.,]\d+)?)\s*(mm|cm|m|metres?|meters?)\b"
_UNITS = {"mm": 0.001, "cm": 0.01}
_GENERIC = r"\b(anything|something|objects?|obstacles?|things?|items?|stuff|clutter|debris)\b"
_GAS_WORDS = r"gas|oxygen|propane|acetylene|welding|nitrogen|argon|co2|lpg|butane|hydrogen|helium"

TOPICS: list[Topic] = [
    Topic(
        "unanswerable",
        r"\b(colou?rs?|red|green|blue|yellow|orange|white|black|grey|gray|text|written|writing|signs?|labels?|"
        r"read|materials?|made of|wood(en)?|metal(lic)?|plastic|glass|concrete|steel|temperature|hot|cold|warm|"
        r"smell\w*|sounds?|noise|brand|open|closed|locked|switched|damaged?|broken|leak\w*|fire|smoke|lights?|"
        r"alive|breathing|conscious|moving|hazard\w*|danger\w*|toxic|explosive)\b",
        "nothing: colour, text, material, temperature, states (open, switched on, damaged, alive) and hazards "
        "are not in a point cloud's geometry",
        "-",
    ),
    Topic(
        "person",
        r"\b(person|persons|people|human|humans|body|bodies|casualt\w*|victims?|someone|somebody|anyone|"
        r"anybody|injured|man|woman|men|women|child)\b",
        "person-sized objects: lying (1.3-2.2 x 0.25-0.9 m, its top surface 0.12-0.5 m high, on the floor "
        "along at least half its length) or standing (1.5-2.05 m high on 0.3-0.85 x 0.2-0.85 m, free-standing); "
        "'lying', 'floor', 'down' or 'standing', 'upright' narrow it; a body lying seen from here but "
        "counted by another place is a yes too (a count counts its own), and so is part of a person that a "
        "nearby place measures whole (carried from it); an object of a body's width and height, shorter than "
        "one, that runs into floor not seen is unknown (a body seen in part)",
        "a person curled up (shorter than 1.3 m) or half hidden behind furniture, a bed end or a door jamb "
        "(seen shorter than 1.3 m) is missed; a low bag, a rolled mat or a coat on the floor of a person's "
        "size passes as one; a person lying on a mattress on the floor or on low debris (top over 0.5 m) is "
        "missed; a person within ~0.15 m of a wall or of furniture is one object with it; in a "
        "node whose cloud is doubled by a poorly registered revisit the body is wider and may merge; a false "
        "body a nearby place measures is carried with it",
    ),
    Topic(
        "gas cylinders",
        rf"(?=.*\b({_GAS_WORDS})\b).*\b(cylinders?|bottles?|tanks?|canisters?)\b",
        "objects standing on the floor with a round cross-section (a circle fitted to the middle of their "
        "height) 0.16-0.40 m across and 1.0-2.0 m high, free-standing or beside a wall",
        "cylinders standing within ~0.2 m of a wall are mostly taken into the wall, and in a doorway under "
        "the lintel; in a cloud of several passes a 0.24 m cylinder's arc is too noisy to be round (missed); "
        "touching cylinders that cannot be split are one object; a round post, pipe or rolled carpet of that "
        "size passes as one",
    ),
    Topic(
        "barrels",
        r"\b(barrels?|drums?|kegs?)\b",
        "objects standing on the floor with a round cross-section 0.45-0.75 m across and 0.6-1.15 m high, "
        "free-standing or against a wall; cut from a lower crate or box standing beside it",
        "a round bin, pot or table base of that size passes as one; barrels touching each other or a shelf "
        "are one object that is not round to it",
    ),
    Topic(
        "crates",
        r"\b(crates?|box|boxes|cartons?|cubes?|packing cases?)\b",
        "solid box-shaped objects: footprint sides 0.25-0.8 m within 0.55 of each other, 0.2-0.8 m high, "
        "seen filled from the floor to their top",
        "a stool, a low cabinet, a pile of bags or a debris block of that size passes as one; crates "
        "stacked higher than 0.8 m or pushed together are one larger object",
    ),
    Topic(
        "cylinders",
        r"\b(cylinders?|columns?|poles?|pillars?|posts?|cylindrical)\b",
        "free-standing objects with a round cross-section at least as tall as they are wide",
        "what a round object is (a gas cylinder, a post, a bin) is not verifiable; round objects against "
        "walls are not found",
    ),
    Topic(
        "ceiling",
        r"\bceilings?\b",
        "the ceiling's height above the floor; 'lower / higher than X m' compares",
        "no ceiling is seen by a narrow-field lidar in a high room, or outdoors (then unknown)",
    ),
    Topic(
        "size",
        rf"(?=.*{_GENERIC}).*(taller|higher|bigger|larger|wider|longer|shorter|lower|smaller|narrower|over|"
        r"above|under|below|more than|less than|exceed\w*)\s+(than\s+)?" + _NUM,
        "objects on the floor compared by height (taller, higher, shorter, lower, over, under), footprint "
        "length (wider, longer, narrower) or largest dimension (bigger, larger, more / less than)",
        "lidar sees the sensor-facing side: sizes are lower bounds; touching objects are one",
    ),
    Topic(
        "clearance",
        r"\bpassable|\bpass\b|get through|drive through|go through|traversable|blocked|block|obstruct|"
        r"clearance|gap|narrow|fit through|wide enough",
        "the narrowest gap on the widest path through the node's own room or corridor (not through door "
        "openings into other rooms) and whether a robot of the configured width passes",
        "a furnished room whose free floor is narrower than the robot reads as blocked; overhangs above "
        "the robot's height are ignored; unknown where the floor around the robot was not seen",
    ),
    Topic(
        "objects",
        _GENERIC,
        "objects standing on the floor (not walls): whether there are any, how many, their sizes",
        "objects that touch are one; objects flush with a wall are taken as wall",
    ),
    Topic(
        "room",
        r"\b(rooms?|floor area|area|space|size|how big|how large|dimensions?|extent|floor)\b",
        "the size of the area seen from the node, the floor seen and free of objects, the ceiling height",
        "the area seen, not the room's walls: a room seen through its door is larger than what is seen",
    ),
]
"""The analyst's vocabulary, in matching order. A question matching none is unknown."""

VOCABULARY: list[tuple[str, str]] = [(t.pattern, t.measures) for t in TOPICS]
_COMPILED = {t.name: re.compile(t.pattern, re.IGNORECASE) for t in TOPICS}
_COUNTING = re.compile(r"\b(how many|count|counts|counting|number of)\b", re.IGNORECASE)
_COUNTS = ("person", "gas cylinders", "barrels", "crates", "cylinders", "size", "objects")  # topics that count
MEASURABLE = (
    "people lying or standing, gas cylinders, barrels and crates (by size and shape), round columns, "
    "objects on the floor and their sizes, the ceiling height, the clearance for the robot and the area seen"
)

CANNOT_ANSWER = (
    "colour, text and signs, material, temperature, open/closed or damaged states, hazards, and the "
    "identity of anything it does not measure by size and shape (rooms, doors, chairs, tables, cars ...): "
    "it can say 'a round object 0.24 m across, 1.40 m high: a gas cylinder's size and shape' but not "
    "whether it holds gas; objects merge when they touch, and lidar sees only the sensor-facing side"
)

GAS_CYLINDER_HEIGHT = GAS_CYLINDER["height"]  # m: an industrial gas cylinder stands 1.0-2.0 m
MIN_DENSITY = 60.0  # points per m2 on an object: sparser, its size and shape cannot be told (a far
# object on a few lidar rings), so a class answer that would rest on it is unknown
_CLASSES = {"gas cylinders": "gas cylinder", "barrels": "barrel", "crates": "crate"}


def topic_of(question: str) -> str | None:
    """The name of the topic a question selects (``TOPICS`` in order), None when none matches."""
    return next((t.name for t in TOPICS if _COMPILED[t.name].search(question)), None)


def _metres(value: str, unit: str) -> float:
    return float(value.replace(",", ".")) * _UNITS.get(unit.lower(), 1.0)


def _obj_line(o: ObjectInfo) -> str:
    x, y, _ = o.centre
    what = o.shape + (f", round {o.diameter:.2f} m across" if o.round and o.diameter is not None else "")
    tags = (", person-sized" if o.person_sized else "") + (f", {o.kind}-sized" if o.kind else "")
    return (
        f"object {o.id} at ({x:.1f}, {y:.1f}): {what}, {o.length:.2f} x {o.width:.2f} m footprint, "
        f"{o.height:.2f} m high, {o.posture}{tags}"
    )


def _listing(hits: list[ObjectInfo], what: str, after: str, none: str, most: int | None = None) -> str:
    """'N <what>: <one line per object> (+K more)<after>' for the hits (the first ``most`` of them
    listed), else ``none``."""
    if not hits:
        return none
    shown = hits if most is None else hits[:most]
    more = f" (+{len(hits) - len(shown)} more)" if len(shown) < len(hits) else ""
    return f"{len(hits)} {what}: " + "; ".join(_obj_line(o) for o in shown) + more + after


def _elsewhere(far: list[ObjectInfo]) -> str:
    if not far:
        return ""
    return (
        " Seen from here in another place's area (that place counts it): "
        + "; ".join(
            _obj_line(o)
            + (f" (nearer node {o.nearer_node})" if o.nearer_node is not None else " (beyond a wall or door opening)")
            for o in far
        )
        + "."
    )


def _seen_answer(
    text: str, hits: list[ObjectInfo], far: list[ObjectInfo], counting: bool, details: dict[str, Any]
) -> tuple[str, bool, dict[str, Any]]:
    """The answer of a topic that finds objects. A count counts the node's own (``hits``): an object
    seen from several places is counted once, by the place it belongs to. "Is there ...?" is about what
    the node sees: the objects it measures beyond a door or nearer another place make it a yes too,
    and are its detections (``query-all`` merges them with the other places' into one object)."""
    shown = hits if counting else hits + far
    return (
        text,
        bool(shown),
        {**details, "object_ids": [o.id for o in shown], "beyond_ids": [o.id for o in far]},
    )


def _unknown(reason: str, summary: str, topic: str = "unknown") -> tuple[str, None, dict[str, Any]]:
    return (
        f"Unknown: {reason}. The builtin analyst can only answer geometric questions: it measures {MEASURABLE}. "
        f"Measurements: {summary}",
        None,
        {"topic": topic, "reason": reason},
    )


def _sparse_reason(sparse: list[ObjectInfo], what: str) -> str:
    d = max(o.density for o in sparse)
    return (
        f"no {what} measured, and {len(sparse)} object(s) here are seen too sparsely to tell their size and "
        f"shape (at most {d:.0f} points per m2 on the object, {MIN_DENSITY:.0f} needed)"
    )


MASS_FOOTPRINT = (3.5, 1.5)  # m: a footprint this long and wide under MASS_HEIGHT is a mass, not an object
MASS_HEIGHT = 1.3  # m (no furniture, body or drum is so long and wide and low: a bed is 2.0 x 0.95 m)


def _masses(objs: list[ObjectInfo]) -> list[ObjectInfo]:
    """The node's own "objects" that are a mass: the floor seen spread upwards by a vibrating or drifting
    sensor (its rings lifted 10-30 cm) joining what stands on it, or a pile. What stands in it cannot be
    told apart, so "none here" cannot be said."""
    long_side, short_side = MASS_FOOTPRINT
    return [o for o in objs if o.length >= long_side and o.width >= short_side and o.height < MASS_HEIGHT]


def _mass_reason(masses: list[ObjectInfo], what: str) -> str:
    o = max(masses, key=lambda o: o.length * o.width)
    return (
        f"no {what} measured, but {o.length:.1f} x {o.width:.1f} m of what stands up to {o.height:.2f} m here is one "
        "mass (the floor seen spread upwards, or a pile): what stands in it cannot be told apart"
    )


def _partial_reason(partial: list[ObjectInfo], what: str) -> str:
    o = partial[0]
    return (
        f"no {what} measured, but {len(partial)} object(s) here have a lying body's width and height and run "
        f"into floor not seen from here, so they may go on: seen in part, they may be a person "
        f"({_obj_line(o)}, its top surface at {o.top_surface:.2f} m)"
    )


def _posture_asked(question: str) -> str | None:
    """The posture a person question narrows to: "lying", "standing", or None (either)."""
    ql = question.lower()
    if re.search(r"lying|lie|floor|ground|down|fallen", ql):
        return "lying"
    return "standing" if re.search(r"standing|stand|upright", ql) else None


def answer_question(question: str, m: Measurements) -> tuple[str, bool | None, dict[str, Any]]:
    """Answer ``question`` from the measurements: (text, found, details). See ``TOPICS``."""
    q = question.strip()
    summary = summary_text(m)
    topic = topic_of(q)
    if topic == "unanswerable":
        return _unknown("that is not measurable from geometry (colour, text, material, state)", summary, topic)
    if _COUNTING.search(q) and topic not in _COUNTS:
        # rooms, doors, chairs: what it cannot tell apart is not counted as "objects"
        return _unknown(
            "it counts only people, gas cylinders, barrels, crates, round columns and objects, not what the "
            "question counts",
            summary,
        )
    if topic is None:
        return _unknown("the question is outside its vocabulary", summary)
    if m.floor_z is None:
        return f"Cannot measure this node: {summary}", None, {"topic": "unmeasurable"}
    if m.floor_unreliable is not None and topic != "clearance":  # (clearance says it in its own words)
        return (
            f"Unknown: the floor estimate is unreliable ({m.floor_unreliable}), and every height, size and gap "
            "is measured from it.",
            None,
            {"topic": topic, "reason": f"the floor estimate is unreliable ({m.floor_unreliable})"},
        )

    counting = bool(_COUNTING.search(q))
    objs = [o for o in m.objects if o.in_node_area]  # beyond walls / through doors: another node's
    beyond = [o for o in m.objects if not o.in_node_area]
    dense = [o for o in objs if o.density >= MIN_DENSITY]
    masses = _masses(objs)

    def sparse_like(lo_h: float, hi_h: float, max_len: float, min_len: float = 0.0) -> list[ObjectInfo]:
        """The objects seen too sparsely whose rough size could be what is asked (heights lo-hi, length)."""
        return [
            o for o in objs if o.density < MIN_DENSITY and lo_h <= o.height <= hi_h and min_len <= o.length <= max_len
        ]

    sparse = sparse_like(0.0, 9.0, 99.0)

    if topic == "person":
        want = _posture_asked(q)

        def match(o: ObjectInfo) -> bool:
            return o.person_sized and (want is None or o.posture == want)

        hits = [o for o in dense if match(o)]
        what = f"person-sized object{' ' + want if want else ''}"
        sparse = (sparse_like(0.1, 0.9, 2.8, 0.9) if want != "standing" else []) + (
            sparse_like(1.2, 2.3, 1.1) if want != "lying" else []
        )
        # Seen from here but another place's (nearer another place, or through a door opening): a body
        # lying on the floor. A standing person-sized column outside the node's own area is as often a
        # jamb, a shelf's end, a cabinet's edge or a lamp, which walls unseen from here would explain.
        far = [o for o in beyond if match(o) and o.density >= MIN_DENSITY and o.posture == "lying"]
        # A body's width and height, shorter than a body, running into floor not seen: a body seen in part.
        partial = [o for o in dense if o.end_unseen] if want != "standing" else []
        if not hits and not (far and not counting):
            if sparse:
                return _unknown(_sparse_reason(sparse, what), summary, topic)
            if partial:
                return _unknown(_partial_reason(partial, what), summary, topic)
            if masses:
                return _unknown(_mass_reason(masses, what), summary, topic)
        text = _listing(
            hits,
            "person-sized object(s)",
            ". Geometry only: it has the size and posture of a person, identity is not verifiable.",
            f"No {what} measured among {len(objs)} object(s) in this node's own area.",
        )
        text += _elsewhere(far)
        return _seen_answer(text, hits, far, counting, {"topic": topic, "posture": want})

    if topic in _CLASSES:
        kind = _CLASSES[topic]
        hits = [o for o in dense if o.kind == kind]
        sparse = {
            "gas cylinder": lambda: sparse_like(0.8, 2.3, 0.6),
            "barrel": lambda: sparse_like(0.5, 1.3, 0.9),
            "crate": lambda: sparse_like(0.15, 1.0, 1.0),
        }[kind]()
        far = [o for o in beyond if o.kind == kind and o.density >= MIN_DENSITY and o.nearer_node is not None]
        if not hits and not (far and not counting) and sparse:
            return _unknown(_sparse_reason(sparse, kind), summary, topic)
        if not hits and not (far and not counting) and masses:
            return _unknown(_mass_reason(masses, kind), summary, topic)
        text = _listing(
            hits,
            f"object(s) of a {kind}'s size and shape",
            f". Size and shape only: that they are {topic} is not verifiable from geometry.",
            f"No object of a {kind}'s size and shape measured among {len(objs)} object(s) in this node's own area.",
        )
        text += _elsewhere(far)
        return _seen_answer(text, hits, far, counting, {"topic": topic, "kind": kind})

    if topic == "cylinders":
        hits = [o for o in dense if o.round and not o.touches_structure and o.height >= (o.diameter or 0.0)]
        sparse = sparse_like(0.3, 9.0, 0.8)
        if not hits and sparse:
            return _unknown(_sparse_reason(sparse, "round object"), summary, topic)
        if not hits and masses:
            return _unknown(_mass_reason(masses, "round object"), summary, topic)
        text = _listing(
            hits,
            "free-standing round object(s)",
            ". Shape only: what the objects are (e.g. gas cylinder or post) is not verifiable from geometry.",
            f"No free-standing round object measured among {len(objs)} object(s).",
        )
        return text, bool(hits), {"topic": topic, "shape": "round", "object_ids": [o.id for o in hits]}

    if topic == "ceiling":
        cmp = re.search(r"(lower|less|below|under|smaller|higher|more|above|over|greater)\s+(than\s+)?" + _NUM, q, re.I)
        if m.room_height is None:
            return "No ceiling was seen in this node's points, so its height is unknown.", None, {"topic": topic}
        if cmp:
            limit = _metres(cmp.group(3), cmp.group(4))
            lower = cmp.group(1).lower() in ("lower", "less", "below", "under", "smaller")
            res = m.room_height < limit if lower else m.room_height > limit
            return (
                f"The ceiling is {m.room_height:.2f} m above the floor: {'yes' if res else 'no'}, "
                f"it is {'' if res else 'not '}{'lower' if lower else 'higher'} than {limit:.2f} m.",
                bool(res),
                {"topic": topic, "room_height": m.room_height, "limit_m": limit},
            )
        return (
            f"The ceiling is {m.room_height:.2f} m above the floor.",
            True,
            {"topic": topic, "room_height": m.room_height},
        )

    if topic == "size":
        mt = _COMPILED["size"].search(q)
        assert mt is not None  # the topic is "size" because this pattern matched
        word = mt.group(2).lower()
        limit = _metres(mt.group(4), mt.group(5))
        smaller = word in ("shorter", "lower", "smaller", "narrower", "under", "below", "less than")
        if word in ("taller", "higher", "shorter", "lower", "over", "above", "under", "below"):
            dim = "height"
        elif word in ("wider", "longer", "narrower"):
            dim = "length"
        else:
            dim = "largest dimension"

        def value(o: ObjectInfo) -> float:
            return o.height if dim == "height" else o.length if dim == "length" else max(o.height, o.length)

        hits = [o for o in dense if (value(o) < limit if smaller else value(o) > limit)]
        rel = "smaller" if smaller else "larger"
        if not hits and sparse:
            return _unknown(_sparse_reason(sparse, f"object with {dim} {rel} than {limit:.2f} m"), summary, topic)
        text = _listing(
            hits,
            f"object(s) with {dim} {rel} than {limit:.2f} m",
            ".",
            f"No object with {dim} {rel} than {limit:.2f} m among {len(objs)} object(s).",
        )
        return (
            text,
            bool(hits),
            {"topic": topic, "dimension": dim, "limit_m": limit, "object_ids": [o.id for o in hits]},
        )

    if topic == "clearance":
        if m.clearance_m is None:
            why = m.clearance_unknown or "too little floor was seen to measure a gap"
            return f"Clearance unknown: {why}.", None, {"topic": topic, "clearance_m": None, "passable": None}
        asks_blocked = bool(re.search(r"block|obstruct", q, re.I))
        asks_gap = bool(re.search(r"gap|narrow|clearance", q, re.I)) and not re.search(
            r"pass|fit|through|enough", q, re.I
        )
        at = f" at ({m.clearance_at[0]:.1f}, {m.clearance_at[1]:.1f})" if m.clearance_at else ""
        text = (
            f"The narrowest gap on the widest path through the area is {m.clearance_m:.2f} m{at}; a robot "
            f"{m.robot_width_m:.2f} m wide {'can' if m.passable else 'cannot'} pass."
        )
        found = True if asks_gap else (not m.passable if asks_blocked else m.passable)
        return text, bool(found), {"topic": topic, "clearance_m": m.clearance_m, "passable": m.passable}

    if topic == "objects":
        text = _listing(objs, "object(s) on the floor", ".", "No objects on the floor here (walls excluded).", most=8)
        if beyond:
            text += f" {len(beyond)} more seen beyond walls or door openings, or nearer another place (not counted)."
        return (
            text,
            bool(objs),
            {
                "topic": topic,
                "count": len(objs),
                "object_ids": [o.id for o in objs],
                "beyond_ids": [o.id for o in beyond],
            },
        )

    # room
    e = m.extent
    assert e is not None  # measured before the floor: set whenever floor_z is
    text = (
        f"The area seen is {e.size_x:.1f} x {e.size_y:.1f} m; floor seen {m.floor_area_seen_m2:.1f} m2 "
        f"({m.free_floor_area_m2:.1f} m2 free); "
        + (f"ceiling {m.room_height:.2f} m high." if m.room_height is not None else "no ceiling seen.")
    )
    return text, True, {"topic": "room", "size_x": e.size_x, "size_y": e.size_y, "floor_area_m2": m.floor_area_seen_m2}


# --------------------------------------------------------------------------------------------------
# Detections

_FINDS = ("person", "gas cylinders", "barrels", "crates", "cylinders", "size", "objects")
"""The topics whose answer is a set of measured objects."""


def _label(topic: str, o: ObjectInfo) -> str:
    if topic == "person":
        return f"person-sized object, {o.posture}"
    if topic in _CLASSES:
        return f"{_CLASSES[topic]}-sized object"
    if topic == "cylinders":
        return "round object"
    return f"{o.shape} object"


def detections(details: dict[str, Any], m: Measurements) -> list[Detection]:
    """The measured objects an answer counted (``details["object_ids"]`` of the topics that count
    objects), as detections: the analyst's own words for what each is (person-sized and its posture, a
    class's size and shape, or its shape), its measured centre and size. The analyst gives no
    confidence (None): it measures."""
    topic = details.get("topic")
    if topic not in _FINDS:
        return []
    by_id = {o.id: o for o in m.objects}
    return [_detection(str(topic), by_id[oid]) for oid in details.get("object_ids") or [] if oid in by_id]


def _detection(topic: str, o: ObjectInfo, where: str = "") -> Detection:
    round_ = f", round {o.diameter:.2f} m across" if o.round and o.diameter is not None else ""
    evidence = f"measured{where}: {o.shape}{round_}, {o.length:.2f} x {o.width:.2f} m footprint, {o.height:.2f} m high"
    return Detection(_label(topic, o), list(o.centre), [o.length, o.width, o.height], None, evidence)


# --------------------------------------------------------------------------------------------------
# A body seen in part here and measured whole from a nearby place

CARRY_MIN_POINTS = 20
"""A person that a nearby place measures whole is a yes here too when at least this many of this
node's points lie in their box: a body is long, and a place that sees only its end (past a bed, through a
door opening, cut by the corridor's edge) measures a piece too short for a person, as it does a slice of
someone standing beyond a door jamb; those points are the
evidence a model shown this snapshot has (eval's truth counts a node that holds 20 as seeing it)."""
CARRY_MARGIN = 0.05  # m: the body's box is grown by this much around its footprint and above its top (range
# noise and the 5 cm voxel; the box is what the other place measured the body to be)
CARRY_HOPS = 3
"""A body is carried from the places at most this many edges away (and within the nearby radius): a body
past a bed or through a door is measured whole from the next place, the one after, or, seen from a room
across the corridor, from the room beyond the corridor's two places at the door."""


@dataclass(frozen=True)
class Carried:
    """A lying body measured at a nearby place (``node``: its id and ``obj``: its measurement there),
    ``points`` of this node's cloud in its box, whose centroid is ``centre`` (this node's cloud: a node
    mapped at another time may hold the body a little off, by the drift between the two)."""

    node: int
    obj: ObjectInfo
    points: int
    centre: list[float]


def in_box(points: np.ndarray, o: ObjectInfo, margin: float = CARRY_MARGIN) -> np.ndarray:
    """Which of ``points`` (N,3, odometry frame) lie in the object's box: its footprint rectangle (along
    ``yaw_deg``) grown by ``margin``, from ``FLOOR_BAND`` above its floor (the floor is not the object) to
    ``margin`` above its top."""
    a = np.radians(o.yaw_deg)
    along, across = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    d = points[:, :2] - np.asarray(o.centre[:2])
    bottom = o.centre[2] - o.height / 2  # its floor: the centre is at mid-height above it
    inside = (np.abs(d @ along) <= o.length / 2 + margin) & (np.abs(d @ across) <= o.width / 2 + margin)
    inside &= (points[:, 2] >= bottom + FLOOR_BAND) & (points[:, 2] <= bottom + o.height + margin)
    return inside


# --------------------------------------------------------------------------------------------------
# Backend


DEGRADED = (
    "Degraded node: it was mapped from scans where the odometry was degraded, so its cloud may be "
    "smeared or doubled and what follows may be wrong."
)
NO_IMAGES = (
    "(The builtin analyst measures the lidar cloud only; it does not read this node's {n} camera "
    "keyframe(s): ask an image model with --lmm openai for what they show.)"
)


class BuiltinBackend:
    """Offline backend: answers each node from ``measure`` + ``answer_question``. Deterministic."""

    name = "builtin"
    model = "geometric-analyst-1"
    prompt_version = "24"  # the analyst's rules: a change makes cached builtin answers miss

    def __init__(self, model: str = "geometric-analyst-1", robot_width: float = 0.6, robot_height: float = 1.2):
        self.model = model
        self.robot_width = float(robot_width)
        self.robot_height = float(robot_height)
        self._cache: dict[str, Measurements] = {}
        self._lock = threading.Lock()
        self._measuring: dict[str, threading.Lock] = {}  # one lock per node being measured

    def measure(self, snapshot: NodeSnapshot) -> Measurements:
        """The node's measurements, its objects' owners decided with the nearby places that measure them
        too (``hand_over``); without its nearby places' snapshots, each place judges alone."""
        extra = snapshot.extra
        load: Callable[[int], NodeSnapshot] | None = extra.get("nearby_snapshot")
        digest: Callable[[int], str] | None = extra.get("nearby_digest")
        if load is None or digest is None:
            return self._alone(snapshot)

        def measured_at(node: int) -> Measurements | None:
            try:
                return self._measured(node, digest, load)
            except DatagraphError:
                return None  # a place that cannot be read measures nothing: this one keeps its objects

        places = extra.get("nearby_nodes") or {}
        return self._cached("owned", snapshot, lambda: hand_over(self._alone(snapshot), places, measured_at))

    def _alone(self, snapshot: NodeSnapshot) -> Measurements:
        return self._cached("alone", snapshot, lambda: self._measure(snapshot))

    def _cached(self, kind: str, snapshot: NodeSnapshot, compute: Callable[[], Measurements]) -> Measurements:
        """``compute()`` kept by the node's PLY digest: threads asking for one node (itself, or as another's
        nearby place) measure it once."""
        if not snapshot.content_hash:
            return compute()
        key = _cache_key(kind, snapshot.content_hash)
        with self._lock:
            if key in self._cache:
                return self._cache[key]
            busy = self._measuring.setdefault(key, threading.Lock())
        with busy:
            with self._lock:
                if key in self._cache:
                    return self._cache[key]
            m = compute()
            with self._lock:
                if len(self._cache) > 512:
                    self._cache.clear()
                self._cache[key] = m
                self._measuring.pop(key, None)
        return m

    def _measure(self, snapshot: NodeSnapshot) -> Measurements:
        return measure(
            snapshot.points,
            snapshot.position,
            robot_width=self.robot_width,
            robot_height=self.robot_height,
            other_nodes=snapshot.extra.get("nearby_nodes"),
            stood_at=snapshot.extra.get("stood_at"),
        )

    def _measured(self, node: int, digest: Callable[[int], str], load: Callable[[int], NodeSnapshot]) -> Measurements:
        """A nearby place's own measurements (not handed over): from the cache by its PLY's digest, else
        loaded and measured."""
        with self._lock:
            m = self._cache.get(_cache_key("alone", digest(node)))
        return m if m is not None else self._alone(load(node))

    def answer_content(self, snapshot: NodeSnapshot) -> str:
        """The answer cache's key of the node's data: its answer says how many keyframes it did not read,
        and a body may be carried from a nearby place (``carried``), so their PLYs key it too."""
        digest: Callable[[int], str] | None = snapshot.extra.get("nearby_digest")
        near = sorted(snapshot.extra.get("nearby_nodes") or {})
        if digest is None or not near or not snapshot.content_hash:
            return snapshot.content_key()
        parts = [snapshot.content_key(), *(f"{n}:{_digest_or_why(digest, n)}" for n in near)]
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()

    def carried(self, snapshot: NodeSnapshot, question: str) -> list[Carried]:
        """The persons that the places within ``CARRY_HOPS`` edges answer ``question`` with (their own
        measurements, not what they carry in turn) and that this node's cloud holds at least
        ``CARRY_MIN_POINTS`` points of. A degraded place (its cloud may be doubled) or one that cannot be
        read carries nothing."""
        extra = snapshot.extra
        load: Callable[[int], NodeSnapshot] | None = extra.get("nearby_snapshot")
        digest: Callable[[int], str] | None = extra.get("nearby_digest")
        near, edges = extra.get("nearby_nodes") or {}, extra.get("nearby_edges") or {}
        if load is None or digest is None:
            return []
        places: set[int] = set()
        ring = {n for n in extra.get("neighbours") or [] if n in near}
        for _hop in range(CARRY_HOPS):  # the places within CARRY_HOPS edges (and the nearby radius)
            places |= ring
            ring = {n for p in ring for n in edges.get(p, []) if n in near and n not in places}
        places -= set(extra.get("nearby_degraded") or [])
        here = np.asarray(snapshot.position, dtype=float)[:2]
        out: list[Carried] = []
        for nid in sorted(places, key=lambda n: (float(np.hypot(*(np.asarray(near[n][:2]) - here))), n)):
            try:
                m = self._measured(nid, digest, load)
            except DatagraphError:
                continue  # a place that cannot be read carries nothing
            _text, found, details = answer_question(question, m)
            if not found:
                continue
            ids = set(details.get("object_ids") or [])
            for o in m.objects:
                if o.id not in ids or any(_same_body(o, c.obj) for c in out):
                    continue
                inside = in_box(snapshot.points, o)
                if inside.sum() >= CARRY_MIN_POINTS:
                    x, y = snapshot.points[inside, :2].mean(axis=0)
                    centre = [round(float(x), 3), round(float(y), 3), o.centre[2]]
                    out.append(Carried(nid, o, int(inside.sum()), centre))
        return out

    def answer(self, snapshot: NodeSnapshot, question: str) -> Answer:
        m = self.measure(snapshot)
        text, found, details = answer_question(question, m)
        carried: list[Carried] = []
        if found is not True and _may_carry(question, m, details):
            carried = self.carried(snapshot, question)
        if carried:
            text, found = _carried_text(carried), True
            details = {
                **details,
                "carried": [{"node": c.node, "object_id": c.obj.id, "points": c.points} for c in carried],
            }
        if snapshot.extra.get("degraded"):
            # The odometry was degraded while this place was mapped: its cloud may be smeared or doubled.
            text = f"{DEGRADED} {text}"
            details = {**details, "degraded": True}
        if snapshot.images:
            # Said, so that nobody takes its answer for one that looked at the photographs.
            text = f"{text} {NO_IMAGES.format(n=len(snapshot.images))}"
            details = {**details, "camera_keyframes_read": 0}
        return Answer(
            answer=text,
            found=found,
            backend=self.name,
            model=self.model,
            details={**details, "measurements": m.model_dump()},
            detections=detections(details, m) + [_carried_detection(c) for c in carried],
        )


def _cache_key(kind: str, content_hash: str) -> str:
    """The measurement cache's key: a node's own measurements ("alone") or with owners decided ("owned")."""
    return f"{kind}:{content_hash}"


def _digest_or_why(digest: Callable[[int], str], node: int) -> str:
    """A nearby place's PLY digest, or why it cannot be read (it then carries nothing; this node still answers)."""
    try:
        return digest(node)
    except DatagraphError as exc:
        return f"unreadable: {exc}"


def _may_carry(question: str, m: Measurements, details: dict[str, Any]) -> bool:
    """Whether a person may be carried into this answer: "is there a person?" on a measurable floor;
    never a count (the place that measures a person counts it)."""
    return (
        details.get("topic") == "person"
        and not _COUNTING.search(question)
        and m.floor_z is not None
        and m.floor_unreliable is None
    )


def _carried_detection(c: Carried) -> Detection:
    """A carried body where this node's cloud holds it, with the size the nearby place measures."""
    d = _detection("person", c.obj, f" at node {c.node}")
    return replace(d, position=list(c.centre), evidence=f"{d.evidence}; {c.points} of this node's points in its box")


def _same_body(a: ObjectInfo, b: ObjectInfo) -> bool:
    """Two places' measurements of one body: centres closer than half the longer one's length."""
    return float(np.hypot(a.centre[0] - b.centre[0], a.centre[1] - b.centre[1])) < max(a.length, b.length) / 2


def _carried_text(carried: list[Carried]) -> str:
    parts = "; ".join(
        f"{_obj_line(c.obj)}, measured at node {c.node} ({c.points} of this node's points in its box, centred "
        f"at ({c.centre[0]:.1f}, {c.centre[1]:.1f}))"
        for c in carried
    )
    return (
        f"{len(carried)} person-sized object(s) seen in part from here and measured whole from a nearby "
        f"place (that place counts it): {parts}. Geometry only: it has the size and posture of a person, "
        "identity is not verifiable."
    )
