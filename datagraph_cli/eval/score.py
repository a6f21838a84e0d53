"""The metrics of eval: pure functions of the answers and the ground truth (``eval.truth``).

Answers are judged by what the node can see, as a model shown that node's snapshot is; ownership
(one object, one node) serves counting only.

* **found, node by node** (``NodeScore``): a yes at a node that sees such an object is a true
  positive, a yes at a node that sees none a false positive; a no or an unknown where it sees one is
  a miss. Nodes that only glimpse one (truth None) are left out. ``unknown`` is the share of answers
  with ``found`` null. Beside it, the same score over the nodes that see such an object whole
  (``node_seen_whole``): how much of what is missed no snapshot shows whole.
* **near with stop-on-found** (``NearScore``): a hit when the node the query stopped at sees such an
  object and, when its answer gives detections, one of them lies within ``MATCH_RADIUS_M`` of it; the
  nodes asked and the calls against the best possible (the first node in the query's order that sees
  one: what a perfect model stops at), the travel distance to the stop against the travel to it.
* **path** (``PathScore``): a route's verdict is right when it says found exactly where a node on the
  route sees such an object; unknown is never right.
* **count** (``CountScore``, from a query-all aggregate): the absolute and relative count error
  against the objects the datagraph covers (seen by a node, each once), the duplicates (merged
  detections matched to an object already matched), and the position error of the matched detections.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from datagraph_cli.eval.truth import Truth

MATCH_RADIUS_M = 1.0
"""A merged detection further than this (horizontally) from every object of its label matches none."""


def _ratio(a: float, b: float) -> float | None:
    return a / b if b else None


@dataclass
class NodeScore:
    """found against what each node sees, summed over the nodes asked."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0
    unknown: int = 0  # answers with found null (among every node asked, excused ones included)
    excused: int = 0  # nodes whose truth is None (they only glimpse such an object)
    asked: int = 0

    @property
    def precision(self) -> float | None:
        return _ratio(self.tp, self.tp + self.fp)

    @property
    def recall(self) -> float | None:
        return _ratio(self.tp, self.tp + self.fn)

    @property
    def f1(self) -> float | None:
        """2 TP / (2 TP + FP + FN): 0 when something was to be found or was said and none of it
        matched; None only when nothing was to be found and nothing was said."""
        return _ratio(2 * self.tp, 2 * self.tp + self.fp + self.fn)

    @property
    def unknown_rate(self) -> float | None:
        return _ratio(self.unknown, self.asked)

    def __add__(self, other: NodeScore) -> NodeScore:
        return NodeScore(*(getattr(self, f) + getattr(other, f) for f in _NODE_FIELDS))

    def to_json(self) -> dict[str, Any]:
        return {f: getattr(self, f) for f in _NODE_FIELDS} | {
            "precision": _round(self.precision),
            "recall": _round(self.recall),
            "f1": _round(self.f1),
            "unknown_rate": _round(self.unknown_rate),
        }


_NODE_FIELDS = ("tp", "fp", "fn", "tn", "unknown", "excused", "asked")


def _round(v: float | None, nd: int = 4) -> float | None:
    return None if v is None else round(float(v), nd)


def score_nodes(
    answers: Iterable[tuple[int, bool | None]], truth: Truth, labels: Sequence[str], whole: bool = False
) -> NodeScore:
    """(node, found) pairs, each node once, scored against what each node sees of ``labels``. With
    ``whole``, a node that sees such objects only in part (``Truth.seen_in_part``) is excused too."""
    s = NodeScore()
    for node, found in answers:
        s.asked += 1
        if found is None:
            s.unknown += 1
        want = truth.node_truth(node, labels)
        if want and whole and truth.seen_in_part(node, labels):
            want = None
        if want is None:
            s.excused += 1
        elif want:
            if found is True:
                s.tp += 1
            else:
                s.fn += 1
        elif found is True:
            s.fp += 1
        else:
            s.tn += 1  # a no, or an unknown where there is nothing: not a false alarm
    return s


@dataclass
class NearScore:
    """One stop-on-found run from ``start``."""

    start: int
    stopped_at: int | None  # the node that said yes (None: no node did)
    hit: bool | None  # None: there is nothing to find and the query found nothing (a correct no)
    asked: int
    nodes_total: int
    calls: int
    travel_m: float | None  # travel distance to where it stopped
    nearest_node: int | None  # the first node in the query's order that sees such an object
    nearest_m: float | None  # its travel distance
    best_asked: int | None = None  # nodes a perfect model asks: up to and with the nearest node

    @property
    def false_alarm(self) -> bool:
        return self.nearest_node is None and self.stopped_at is not None

    def to_json(self) -> dict[str, Any]:
        return {
            "start": self.start,
            "stopped_at": self.stopped_at,
            "hit": self.hit,
            "false_alarm": self.false_alarm,
            "asked": self.asked,
            "nodes_total": self.nodes_total,
            "asked_fraction": _round(_ratio(self.asked, self.nodes_total)),
            "calls": self.calls,
            "calls_fraction": _round(_ratio(self.calls, self.nodes_total)),
            "best_asked": self.best_asked,
            "calls_ratio": _round(None if self.best_asked is None else _ratio(self.calls, self.best_asked), 3),
            "travel_m": _round(self.travel_m, 3),
            "nearest_node": self.nearest_node,
            "nearest_m": _round(self.nearest_m, 3),
            "travel_ratio": _round(
                None if self.travel_m is None or self.nearest_m is None else _ratio(self.travel_m, self.nearest_m), 3
            ),
        }


def score_near(
    start: int,
    stopped: tuple[int, float] | None,
    distances: dict[int, float],
    asked: int,
    nodes_total: int,
    calls: int,
    truth: Truth,
    labels: Sequence[str],
    detections: Sequence[Sequence[float]] = (),
) -> NearScore:
    """``stopped``: (node, travel m) of the yes the run stopped at; ``distances``: travel distance from
    the start of every node the run could reach, in the order the query asks them; ``detections``:
    the positions (odometry frame) the stopping answer gave, if any."""
    order = list(distances)
    seers = truth.seers(labels)
    best = next((k for k, n in enumerate(order) if n in seers), None)
    nearest = None if best is None else order[best]
    hit: bool | None
    if stopped is None:
        hit = False if nearest is not None else None
    else:
        node = stopped[0]
        seen = truth.seen_by(node, labels)
        hit = bool(seen)
        if seen and len(detections):
            where = truth.to_truth_frame(np.asarray(detections, dtype=float)[:, :3], node)
            centres = np.array([o.center for o in seen])
            gaps = np.hypot(*(where[:, None, :2] - centres[None, :, :2]).transpose(2, 0, 1))
            hit = bool((gaps <= MATCH_RADIUS_M).any())  # it said where: the responder must find it there
    return NearScore(
        start=start,
        stopped_at=None if stopped is None else stopped[0],
        hit=hit,
        asked=asked,
        nodes_total=nodes_total,
        calls=calls,
        travel_m=None if stopped is None else stopped[1],
        nearest_node=nearest,
        nearest_m=None if nearest is None else distances[nearest],
        best_asked=None if best is None else best + 1,
    )


@dataclass
class PathScore:
    """Verdicts along routes: (route, verdict, the true verdict) each."""

    routes: list[dict[str, Any]]

    @property
    def correct(self) -> int:
        return sum(1 for r in self.routes if r["verdict"] == r["truth"])

    @property
    def accuracy(self) -> float | None:
        return _ratio(self.correct, len(self.routes))

    def to_json(self) -> dict[str, Any]:
        return {"routes": self.routes, "correct": self.correct, "accuracy": _round(self.accuracy)}


def score_path(verdicts: list[dict[str, Any]], truth: Truth, labels: Sequence[str]) -> PathScore:
    """``verdicts``: ``ask.queries.route_verdicts`` output; each route's truth: found when a node on it
    sees such an object."""
    owners, seers = truth.owners(labels), truth.seers(labels)
    rows = []
    for v in verdicts:
        on_route = sorted(set(v["nodes"]) & seers)
        rows.append(
            {
                "route": v["route"],
                "nodes": v["nodes"],
                "verdict": v["verdict"],
                "truth": "found" if on_route else "not found",
                "found_at": v["found_at"],
                "seen_on_route": on_route,
                "owners_on_route": sorted(set(v["nodes"]) & owners),
            }
        )
    return PathScore(rows)


@dataclass
class CountScore:
    """A building-wide count (a query-all aggregate) against the objects the datagraph covers."""

    counted: int
    true_count: int  # objects of the labels some node sees (each once)
    in_scene: int  # every object of the labels, also those no node sees
    at_least: bool  # some node answered unknown: the count is a lower bound
    matched: int  # true objects matched by a merged detection
    duplicates: int  # merged detections matched to an object already matched
    unmatched: int  # merged detections near no object of their label
    position_error_m: float | None  # mean horizontal distance of the first match of each object
    calls: int | None = None
    cached: int | None = None

    @property
    def count_error(self) -> int:
        """How far the count is from the truth, either way (a count of 1 for 3 is off by 2, not -2)."""
        return abs(self.counted - self.true_count)

    @property
    def relative_error(self) -> float | None:
        return _ratio(self.count_error, self.true_count)

    def to_json(self) -> dict[str, Any]:
        return {
            "counted": self.counted,
            "true_count": self.true_count,
            "in_scene": self.in_scene,
            "at_least": self.at_least,
            "count_error": self.count_error,
            "relative_error": _round(self.relative_error),
            "matched": self.matched,
            "duplicates": self.duplicates,
            "duplicates_per_object": _round(_ratio(self.duplicates, self.matched)),
            "unmatched": self.unmatched,
            "position_error_m": _round(self.position_error_m, 3),
            "calls": self.calls,
            "cached": self.cached,
        }


@dataclass
class ObjectMatch:
    """Detections paired with true objects: ``pairs`` (detection, object, horizontal distance m),
    ``duplicates`` (detections left over within the radius of a true object: it was matched by
    another), ``unmatched`` (detections farther than the radius from every true object)."""

    pairs: list[tuple[int, int, float]]
    duplicates: int
    unmatched: int


def match_objects(found_xy: np.ndarray, true_xy: np.ndarray, radius: float) -> ObjectMatch:
    """The counting rule of eval and bench/bench_count.py: found objects (N,2) and true ones (M,2),
    horizontal positions in one frame, paired one to one with the least total distance
    (``scipy.optimize.linear_sum_assignment``), a pair only within ``radius``. A found object left
    unpaired within ``radius`` of a true one is a duplicate (with the least total distance that true
    one is paired: had it been free, the left-over one would have taken it), farther than ``radius``
    from all of them unmatched."""
    from scipy.optimize import linear_sum_assignment

    found = np.asarray(found_xy, dtype=float).reshape(-1, 2)
    true = np.asarray(true_xy, dtype=float).reshape(-1, 2)
    if not len(found) or not len(true):
        return ObjectMatch([], 0, len(found))
    d = np.hypot(*(found[:, None, :] - true[None, :, :]).transpose(2, 0, 1))
    # Pairs beyond the radius cost more than any set of pairs within it: they are never preferred.
    far = 1.0 + radius * (len(found) + len(true))
    rows, cols = linear_sum_assignment(np.where(d <= radius, d, far))
    pairs = [(int(i), int(j), float(d[i, j])) for i, j in zip(rows, cols) if d[i, j] <= radius]
    paired = {i for i, _, _ in pairs}
    left = [i for i in range(len(found)) if i not in paired]
    duplicates = sum(1 for i in left if d[i].min() <= radius)
    return ObjectMatch(pairs, duplicates, len(left) - duplicates)


def _first_node(detection: dict[str, Any]) -> int | None:
    """The first node that saw a merged detection (its position is in that node's cloud)."""
    nodes = detection.get("nodes")
    first = nodes[0] if isinstance(nodes, list) and nodes else None
    return first if isinstance(first, int) and not isinstance(first, bool) else None


def score_count(aggregate: dict[str, Any], truth: Truth, labels: Sequence[str]) -> CountScore:
    """Score a query-all aggregate (``{"count", "objects": [{"label", "position", ...}], "unknown_nodes",
    ...}``, positions in the odometry frame, taken into the truth through the local transform of the
    first node that saw each). Detections are matched to true objects by ``match_objects`` within
    ``MATCH_RADIUS_M``. The detection's label is not trusted to be a scene label (a model names things its own
    way): every detection the aggregate returns for the question is matched against the question's
    objects."""
    objs = truth.matching(labels)
    owned = [o for o in objs if truth.owner[o.index] is not None]
    dets = [d for d in aggregate.get("objects") or [] if isinstance(d, dict) and d.get("position") is not None]
    pos = np.array(
        [truth.to_truth_frame(np.asarray(d["position"], dtype=float)[:3], _first_node(d)) for d in dets]
    ).reshape(-1, 3)
    centres = np.array([o.center for o in objs], dtype=float).reshape(-1, 3)
    m = match_objects(pos[:, :2], centres[:, :2], MATCH_RADIUS_M)
    count = aggregate.get("count")
    counted = int(count) if isinstance(count, (int, float)) and not isinstance(count, bool) else len(dets)
    return CountScore(
        counted=counted,
        true_count=len(owned),
        in_scene=len(objs),
        at_least=bool(aggregate.get("unknown_nodes")),
        matched=len(m.pairs),
        duplicates=m.duplicates,
        unmatched=m.unmatched,
        position_error_m=float(np.mean([d for _, _, d in m.pairs])) if m.pairs else None,
        calls=aggregate.get("calls"),
        cached=aggregate.get("cached"),
    )
