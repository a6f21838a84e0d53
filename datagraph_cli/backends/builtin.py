"""The offline ``builtin`` backend: a geometric analyst that answers from measurements of a node's cloud.

It never guesses semantics: ``datagraph_cli.geometry.measure`` measures the cloud (floor, ceiling,
extent, free floor, objects, clearance) and this module answers a small vocabulary of geometric
questions from those numbers (``VOCABULARY``). Colour, text, material and object identity are out of
reach (``CANNOT_ANSWER``); such questions get ``found=None`` and the measurement summary.
"""

from __future__ import annotations

import re
from typing import Any

from datagraph_cli.geometry.measure import Measurements, ObjectInfo, measure, summary_text
from datagraph_cli.types import Answer, Detection, NodeSnapshot

# --------------------------------------------------------------------------------------------------
# Question vocabulary

_NUM = r"(\d+(?:[.,]\d+)?)\s*(mm|cm|m|metres?|meters?)\b"
_UNITS = {"mm": 0.001, "cm": 0.01}

# (pattern, description): matched in this order, case-insensitive; the README prints this table.
VOCABULARY: list[tuple[str, str]] = [
    (
        r"\b(colou?rs?|red|green|blue|yellow|orange|white|black|text|signs?|labels?|read|writ\w*|materials?|"
        r"made of|temperature|hot|cold|smell\w*|sounds?|brand|open|closed|damaged?|leak\w*|fire|smoke|lights?)\b",
        "not answerable from geometry (colour, text, material, state): found=None and the measurements",
    ),
    (
        r"\b(person|persons|people|human|body|bodies|casualt\w*|victims?|someone|somebody|injured|man|woman)\b",
        "person-sized objects: lying (length 1.3-2.2 m, width 0.25-0.9 m, height 0.12-0.65 m) or standing "
        "(height 1.5-2.05 m, footprint 0.3-0.85 x >= 0.2 m, free-standing); 'lying'/'floor' or 'standing' narrows it",
    ),
    (
        r"\bceilings?\b",
        "ceiling height above the floor; 'ceiling lower/higher than X m' compares (found=None if no ceiling seen)",
    ),
    (
        r"(taller|higher|bigger|larger|wider|longer|shorter|lower|smaller|narrower|over|above|under|below|"
        r"more than|less than|exceed\w*)\s+(than\s+)?" + _NUM,
        "objects compared by size: taller/higher (height), wider/longer (footprint length), "
        "bigger/larger (largest dimension); shorter/lower/smaller/narrower for the reverse",
    ),
    (
        r"\bpassable|\bpass\b|get through|drive through|go through|traversable|blocked|block|obstruct|clearance|"
        r"gap|narrow|fit through|wide enough",
        "narrowest gap on the widest path through the area and whether a robot of the configured width passes",
    ),
    (
        r"\b(cylinder|column|pole|pillar|post|pipe|tank|bottle|barrel|box|boxes|crate|cube)s?\b",
        "objects of that SHAPE (vertical cylinder-like, box-like); 'gas' (or oxygen, propane, acetylene, welding) "
        "narrows cylinders to a gas cylinder's height (1.0-2.0 m); identity (gas cylinder vs pipe) is not verifiable",
    ),
    (
        r"\b(obstacles?|objects?|things?|items?|clutter|debris|anything|something|stuff|how many|count|furniture)\b",
        "objects standing on the floor (not walls): whether there are any and how many, with sizes",
    ),
    (
        r"\b(rooms?|floor area|area|space|size|how big|how large|dimensions?|extent|floor)\b",
        "size of the area seen (x/y extent), floor area seen and free, ceiling height",
    ),
]

CANNOT_ANSWER = (
    "colour, text and signs, material, temperature, open/closed or damaged states, and object identity "
    "(it can say 'vertical cylinder-like object 1.40 m high, 0.25 m across' but not whether it is a gas "
    "cylinder or a pipe); objects merge when they touch, and lidar sees only the sensor-facing side"
)

_COMPILED = [re.compile(p, re.IGNORECASE) for p, _ in VOCABULARY]

GAS_CYLINDER_HEIGHT = (1.0, 2.0)  # m: an industrial gas cylinder stands 1.0-2.0 m (a chair, a bin: lower)
_GAS = re.compile(r"\b(gas|oxygen|propane|acetylene|welding)\b", re.IGNORECASE)


def _metres(value: str, unit: str) -> float:
    return float(value.replace(",", ".")) * _UNITS.get(unit.lower(), 1.0)


def _obj_line(o: ObjectInfo) -> str:
    x, y, _ = o.centre
    return (
        f"object {o.id} at ({x:.1f}, {y:.1f}): {o.shape}, {o.length:.2f} x {o.width:.2f} m footprint, "
        f"{o.height:.2f} m high, {o.posture}{', person-sized' if o.person_sized else ''}"
    )


def _listing(hits: list[ObjectInfo], what: str, after: str, none: str, most: int | None = None) -> str:
    """'N <what>: <one line per object> (+K more)<after>' for the hits (the first ``most`` of them
    listed), else ``none``."""
    if not hits:
        return none
    shown = hits if most is None else hits[:most]
    more = f" (+{len(hits) - len(shown)} more)" if len(shown) < len(hits) else ""
    return f"{len(hits)} {what}: " + "; ".join(_obj_line(o) for o in shown) + more + after


def answer_question(question: str, m: Measurements) -> tuple[str, bool | None, dict[str, Any]]:
    """Answer ``question`` from the measurements: (text, found, details). See ``VOCABULARY``."""
    q = question.strip()
    summary = summary_text(m)
    if m.floor_z is None:
        return f"Cannot measure this node: {summary}", None, {"topic": "unmeasurable"}
    hit = next((i for i, rx in enumerate(_COMPILED) if rx.search(q)), None)
    topic = (
        [
            "unanswerable",
            "person",
            "ceiling",
            "size",
            "clearance",
            "shape",
            "objects",
            "room",
        ][hit]
        if hit is not None
        else None
    )

    if topic in (None, "unanswerable"):
        why = "that is not measurable from geometry" if topic else "the question is outside its vocabulary"
        return (
            f"The builtin analyst can only answer geometric questions ({why}). Measurements: {summary}",
            None,
            {"topic": topic or "unknown"},
        )

    objs = [o for o in m.objects if o.in_node_area]  # beyond walls / through doors: another node's
    beyond = [o for o in m.objects if not o.in_node_area]
    if topic == "person":
        ql = q.lower()
        want = (
            "lying"
            if re.search(r"lying|lie|floor|ground|down|fallen", ql)
            else ("standing" if re.search(r"standing|stand|upright", ql) else None)
        )
        hits = [o for o in objs if o.person_sized and (want is None or o.posture == want)]
        ids = [o.id for o in hits]
        text = _listing(
            hits,
            "person-sized object(s)",
            ". Geometry only: it has the size and posture of a person, identity is not verifiable.",
            f"No person-sized object{' ' + want if want else ''} measured among {len(objs)} object(s) here.",
        )
        far = [o for o in beyond if o.person_sized and (want is None or o.posture == want)]
        if far:
            text += (
                " Seen nearby but counted elsewhere: "
                + "; ".join(
                    _obj_line(o)
                    + (
                        f" (nearer node {o.nearer_node})"
                        if o.nearer_node is not None
                        else " (beyond a wall or door opening)"
                    )
                    for o in far
                )
                + "."
            )
        return text, bool(hits), {"topic": topic, "posture": want, "object_ids": ids, "beyond_ids": [o.id for o in far]}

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
        mt = _COMPILED[3].search(q)
        assert mt is not None  # the topic is "size" because this pattern matched
        word = mt.group(1).lower()
        limit = _metres(mt.group(3), mt.group(4))
        smaller = word in ("shorter", "lower", "smaller", "narrower", "under", "below", "less than")
        if word in ("taller", "higher", "shorter", "lower", "over", "above", "under", "below"):
            dim = "height"
        elif word in ("wider", "longer", "narrower"):
            dim = "length"
        else:
            dim = "largest dimension"

        def value(o: ObjectInfo) -> float:
            return o.height if dim == "height" else o.length if dim == "length" else max(o.height, o.length)

        hits = [o for o in objs if (value(o) < limit if smaller else value(o) > limit)]
        rel = "smaller" if smaller else "larger"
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

    if topic == "shape":
        ql = q.lower()
        if re.search(r"box|crate|cube", ql):
            hits = [o for o in objs if "box" in o.shape]
            kind = "box-like"
        else:
            hits = [o for o in objs if o.shape == "vertical cylinder-like"]
            kind = "vertical cylinder-like"
            if _GAS.search(ql):
                lo, hi = GAS_CYLINDER_HEIGHT
                hits = [o for o in hits if lo <= o.height <= hi]
                kind = f"vertical cylinder-like, {lo:.1f}-{hi:.1f} m high (a gas cylinder's size)"
        text = _listing(
            hits,
            f"{kind} object(s)",
            ". Shape only: what the objects are (e.g. gas cylinder or pipe) is not verifiable from geometry.",
            f"No {kind} object measured among {len(objs)} object(s).",
        )
        return text, bool(hits), {"topic": topic, "shape": kind, "object_ids": [o.id for o in hits]}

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

_FINDS = ("person", "size", "shape", "objects")  # the topics whose answer is a set of measured objects


def detections(details: dict[str, Any], m: Measurements) -> list[Detection]:
    """The measured objects an answer counted (``details["object_ids"]`` of the topics that count
    objects), as detections: the analyst's own words for what each is (its shape, or person-sized and
    its posture), its measured centre and size. The analyst gives no confidence (None): it measures."""
    if details.get("topic") not in _FINDS:
        return []
    by_id = {o.id: o for o in m.objects}
    out = []
    for oid in details.get("object_ids") or []:
        o = by_id.get(oid)
        if o is None:
            continue
        label = f"person-sized object, {o.posture}" if details["topic"] == "person" else f"{o.shape} object"
        evidence = f"measured: {o.shape}, {o.length:.2f} x {o.width:.2f} m footprint, {o.height:.2f} m high"
        out.append(Detection(label, list(o.centre), [o.length, o.width, o.height], None, evidence))
    return out


# --------------------------------------------------------------------------------------------------
# Backend


class BuiltinBackend:
    """Offline backend: answers each node from ``measure`` + ``answer_question``. Deterministic."""

    name = "builtin"
    model = "geometric-analyst-1"
    prompt_version = "3"  # the analyst's rules: a change makes cached builtin answers miss

    def __init__(self, model: str = "geometric-analyst-1", robot_width: float = 0.6, robot_height: float = 1.2):
        self.model = model
        self.robot_width = float(robot_width)
        self.robot_height = float(robot_height)
        self._cache: dict[str, Measurements] = {}

    def measure(self, snapshot: NodeSnapshot) -> Measurements:
        key = snapshot.content_hash
        if key and key in self._cache:
            return self._cache[key]
        m = measure(
            snapshot.points,
            snapshot.position,
            robot_width=self.robot_width,
            robot_height=self.robot_height,
            other_nodes=snapshot.extra.get("nearby_nodes"),
        )
        if key:
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = m
        return m

    def answer(self, snapshot: NodeSnapshot, question: str) -> Answer:
        m = self.measure(snapshot)
        text, found, details = answer_question(question, m)
        return Answer(
            answer=text,
            found=found,
            backend=self.name,
            model=self.model,
            details={**details, "measurements": m.model_dump()},
            detections=detections(details, m),
        )
