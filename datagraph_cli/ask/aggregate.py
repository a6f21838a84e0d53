"""One question's answers over many nodes, summed up: every node's detections merged into objects in
the odometry frame, so a thing seen from two neighbouring places is counted once.

Rules (``query-all``, ``query_all``):

* **Modes.** ``count`` (how many objects), ``list`` (every object with its position), ``any``
  (found anywhere: the query stops at the first node whose answer is yes). ``default_mode`` picks
  ``count`` when the question asks how many / count / number of, else ``list``.
* **What counts.** The detections of the answers that say yes (``found`` true). A node whose answer is
  undecided (``found`` null), that could not be asked (an error), or that says yes without saying
  where (no detections) cannot be counted: it is listed in ``unknown_nodes``, and the count is then a
  lower bound ("at least N"), as it is when some nodes were not asked (an early stop). When every
  node asked is unknown and nothing was found, the count is ``unknown`` (not "at least 0": nothing
  was counted at all, e.g. a question outside the analyst's vocabulary).
* **Merging.** Detections of one label (compared without case, spacing and plural s) are one object
  when their footprints overlap (both sizes known: discs of the mean of length and width across), or,
  where a size is missing, when their centres are within ``merge_radius`` (0.75 m) of each other, in
  the horizontal plane. Nodes are taken in the order of their most telling detection (sized before
  unsized, then by confidence, then the larger footprint: the most complete view), and a node's
  detections are matched at once: each to the nearest object of its label when they match (not a
  farther one: in a row of cylinders that is the next cylinder), the nearer detection winning when
  two want one object; the others are new objects. So two detections of one node are never one
  object (a node lists what it sees once). An object keeps its first detection's position and size,
  the highest confidence of its detections and every node that saw it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

from datagraph_cli.errors import InputError

if TYPE_CHECKING:  # the CLI reads MERGE_RADIUS at start, before numpy (which types imports) is needed
    from datagraph_cli.types import Detection

AggregateMode = Literal["count", "list", "any"]
MODES: tuple[str, ...] = ("count", "list", "any")
MERGE_RADIUS = 0.75  # m: two unsized detections of one label nearer than this are one object
_COUNTING = re.compile(r"\b(how many|count|counts|counting|number of)\b", re.IGNORECASE)


def default_mode(question: str) -> AggregateMode:
    """``count`` when the question asks how many / count / number of, else ``list``."""
    return "count" if _COUNTING.search(question) else "list"


def check_mode(mode: str | None, question: str) -> AggregateMode:
    """``mode`` checked (None: ``default_mode``)."""
    if mode is None:
        return default_mode(question)
    if mode not in MODES:
        raise InputError(f"`aggregate` must be one of {', '.join(MODES)}, got {mode!r}", param="aggregate")
    return mode  # type: ignore[return-value]  # one of MODES


def check_merge_radius(merge_radius: float) -> float:
    if not (isinstance(merge_radius, (int, float)) and math.isfinite(merge_radius) and merge_radius >= 0):
        raise InputError(f"`merge_radius` must be a distance of 0 m or more, got {merge_radius}", param="merge_radius")
    return float(merge_radius)


def label_key(label: str) -> str:
    """A label as merging compares it: lower case, single spaces, words without a plural s."""
    words = label.lower().split()
    return " ".join(w[:-1] if len(w) > 3 and w.endswith("s") and not w.endswith("ss") else w for w in words)


@dataclass
class MergedObject:
    """One object of the building: the detections of several nodes merged (see the module's rules)."""

    label: str
    position: list[float]
    size: list[float] | None
    nodes: list[int]
    confidence: float | None
    detections: list[tuple[int, Detection]] = field(default_factory=list, repr=False)

    def to_json(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "position": [round(float(c), 3) for c in self.position],
            "size": None if self.size is None else [round(float(c), 3) for c in self.size],
            "nodes": self.nodes,
            "confidence": None if self.confidence is None else round(float(self.confidence), 3),
        }


def _radius(d: Detection) -> float:
    assert d.size is not None
    return (abs(d.size[0]) + abs(d.size[1])) / 4.0


def _same(a: Detection, b: Detection, merge_radius: float) -> tuple[bool, float]:
    """Whether ``a`` and ``b`` (one label) are one object, and their horizontal distance."""
    dist = math.hypot(a.position[0] - b.position[0], a.position[1] - b.position[1])
    if a.size is not None and b.size is not None:
        return dist < _radius(a) + _radius(b), dist
    return dist <= merge_radius, dist


def _rank(d: Detection) -> tuple:
    """How telling a detection is, most first: sized, then confident, then the larger footprint."""
    area = 0.0 if d.size is None else abs(d.size[0] * d.size[1])
    return (d.size is None, -(d.confidence if d.confidence is not None else 0.0), -area)


def merge_detections(found: Iterable[tuple[int, Detection]], merge_radius: float = MERGE_RADIUS) -> list[MergedObject]:
    """(node, detection) pairs merged into objects (see the module's rules), in the order of their
    first detection by node id."""
    merge_radius = check_merge_radius(merge_radius)
    by_node: dict[int, list[Detection]] = {}
    for node, d in found:
        by_node.setdefault(node, []).append(d)
    objects: list[MergedObject] = []
    keys: list[str] = []
    # Nodes in the order of their most telling detection; one node's detections are matched at once.
    for node in sorted(by_node, key=lambda n: (min(_rank(d) for d in by_node[n]), n)):
        dets = sorted(by_node[node], key=_rank)
        wants: dict[int, tuple[float, int]] = {}  # object -> (distance, detection) of its nearest claimant
        for i, d in enumerate(dets):
            key = label_key(d.label)
            # Its nearest object of its label, when they match: not a farther one (in a row of
            # cylinders 0.3 m apart, that is the next cylinder).
            near = [(_same(d, o.detections[0][1], merge_radius), k) for k, o in enumerate(objects) if keys[k] == key]
            if near:
                (same, dist), k = min(near, key=lambda t: t[0][1])
                if same and (k not in wants or dist < wants[k][0]):
                    wants[k] = (dist, i)
        joined = {i: k for k, (_, i) in wants.items()}
        for i, d in enumerate(dets):
            if i not in joined:
                objects.append(MergedObject(d.label, list(d.position), d.size, [node], d.confidence, [(node, d)]))
                keys.append(label_key(d.label))
                continue
            obj = objects[joined[i]]
            obj.detections.append((node, d))
            obj.nodes = sorted({*obj.nodes, node})
            if d.confidence is not None and (obj.confidence is None or d.confidence > obj.confidence):
                obj.confidence = d.confidence
    objects.sort(key=lambda o: (min(n for n, _ in o.detections), o.position[0], o.position[1]))
    return objects


@dataclass
class Aggregate:
    """The building-wide answer of one question (``to_json``: the ``aggregate`` JSON object)."""

    question: str
    mode: AggregateMode
    objects: list[MergedObject]
    nodes_asked: int
    nodes_total: int
    unknown_nodes: list[int]
    calls: int
    cached: int
    stopped: str | None = None  # why the run ended early: "found", "interrupted", "error"; None: it did not

    @property
    def count(self) -> int:
        return len(self.objects)

    @property
    def at_least(self) -> bool:
        """The count is a lower bound: some node could not be counted, or was not asked."""
        return bool(self.unknown_nodes) or self.nodes_asked < self.nodes_total

    @property
    def count_unknown(self) -> bool:
        """Nothing was counted: no object, and every node asked answered unknown (or failed)."""
        return not self.objects and self.nodes_asked > 0 and len(self.unknown_nodes) >= self.nodes_asked

    @property
    def count_text(self) -> str:
        """``3``, ``at least 3`` when the count is a lower bound, ``unknown`` when nothing was counted
        (``..., interrupted`` when Ctrl-C ended the run)."""
        if self.count_unknown:
            text = "unknown"
        else:
            text = f"at least {self.count}" if self.at_least else str(self.count)
        return f"{text}, interrupted" if self.stopped == "interrupted" else text

    @property
    def found(self) -> bool | None:
        """Found anywhere: True with an object or a yes; False when every node was asked and none
        found it and none was unknown; else None."""
        if self.objects:
            return True
        return None if self.at_least else False

    def to_json(self) -> dict[str, Any]:
        return {
            "question": self.question,
            "mode": self.mode,
            "count": self.count,
            "objects": [o.to_json() for o in self.objects],
            "nodes_asked": self.nodes_asked,
            "nodes_total": self.nodes_total,
            "unknown_nodes": self.unknown_nodes,
            "calls": self.calls,
            "cached": self.cached,
            "stopped": self.stopped,
            "count_unknown": self.count_unknown,
        }


def aggregate_answers(
    question: str,
    mode: AggregateMode,
    answers: Sequence[Any],
    *,
    nodes_total: int,
    calls: int,
    cached: int,
    merge_radius: float = MERGE_RADIUS,
    stopped: str | None = None,
) -> Aggregate:
    """The aggregate of per-node results (``QueryResult``: ``node``, ``found``, ``error``,
    ``detections``; a node asked twice counts once), by the module's rules."""
    seen: dict[int, Any] = {}
    for r in answers:
        seen.setdefault(r.node, r)
    unknown = sorted(
        n for n, r in seen.items() if r.error is not None or r.found is None or (r.found is True and not r.detections)
    )
    found = [(n, d) for n, r in seen.items() if r.error is None and r.found is True for d in r.detections]
    return Aggregate(
        question=question,
        mode=mode,
        objects=merge_detections(found, merge_radius),
        nodes_asked=len(seen),
        nodes_total=nodes_total,
        unknown_nodes=unknown,
        calls=calls,
        cached=cached,
        stopped=stopped,
    )
