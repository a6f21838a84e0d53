"""Reading an answers file: the ``--json`` output of query-near / query-path / query-all (JSON lines),
which ``datagraph render --answers`` draws on the map.

Rules:

* a node row (one with ``node``) is ``error`` when it carries an error, else found / not_found by its
  ``found`` (``unknown`` when that is null or missing);
* a node asked more than once (on several routes) keeps its most telling status:
  found > error > not_found > unknown, so a node found on one route is drawn found;
* the start is the node at hop 0 of a near query, else the first node of the first route;
* routes are the path rows (those with ``step``) grouped by ``route`` (missing: 0), in step order;
* the things found: the objects of the file's ``aggregate`` line (query-all: already merged), else
  the detections of the node rows that say yes, merged as query-all merges them (``ask.aggregate``);
  a detection that is not one (no label, no three finite coordinates) is left out;
* route summaries (``route_summary``) and blank lines are skipped; any other line (not JSON, not an
  object, an object that is neither a node row, a route summary nor an aggregate, a node row whose
  ids are not integers) is an ``InputError`` naming the file and line, and so is a file without a
  node row;
* a line's ``store_id`` (the store it was asked of) must be the given store's: answers of another
  store are refused (lines without one, from stores built before ids were recorded, are taken).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple, TypeVar

from pydantic import ValidationError

from datagraph_cli import jsonio
from datagraph_cli.ask.aggregate import merge_detections
from datagraph_cli.errors import InputError
from datagraph_cli.formats.answers import AggregateLine, DetectionRecord, Line, NodeRow
from datagraph_cli.types import Detection

L = TypeVar("L", bound=Line)

RANK = {"found": 3, "error": 2, "not_found": 1, "unknown": 0}
"""How telling a status is: a node asked more than once keeps its highest."""


class Found(NamedTuple):
    """One thing the answers found, where the map draws it (``z``: its mid-height; ``size``: length,
    width, height when the answer gave one)."""

    label: str
    x: float
    y: float
    nodes: tuple[int, ...]
    z: float = 0.0
    size: tuple[float, float, float] | None = None


class Answers(NamedTuple):
    """What an answers file says, as the map draws it."""

    status: dict[int, str]  # node -> found / not_found / unknown / error
    start: int | None
    routes: list[list[int]]
    found: tuple[Found, ...] = ()  # the things found (merged), with their positions
    question: str | None = None  # the question, where the file says it (query-all's aggregate line)


def read_answers(path: str | Path, store_id: str | None = None) -> Answers:
    """Read the ``--json`` output of query-near / query-path (see the module's rules); ``store_id``: the
    store the answers are drawn on (None: not checked)."""
    status: dict[int, str] = {}
    start = None
    steps: dict[int, list[tuple[int, int]]] = {}
    detections: list[tuple[int, Detection]] = []
    merged: list[Found] | None = None  # the aggregate line's objects
    question = None
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else "not UTF-8 text"
        raise InputError(
            f"cannot read answers file {path}: {reason}; give the JSON-lines answers of query-near/query-path"
        ) from None
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = jsonio.loads(line)
        except (ValueError, RecursionError) as exc:
            why = f" ({exc})" if isinstance(exc, jsonio.NonFiniteNumber) else ""
            raise InputError(
                f"{path} line {i} is not JSON{why}; give the JSON-lines answers of query-near/query-path"
            ) from None
        if not isinstance(row, dict) or not ({"node", "route_summary", "aggregate"} & row.keys()):
            raise InputError(
                f"{path} line {i} is not a query answer (a JSON object with a node); give the JSON-lines "
                "answers of query-near/query-path"
            )
        theirs = row.get("store_id")
        if store_id is not None and theirs is not None and theirs != store_id:
            raise InputError(
                f"{path} line {i} is an answer about store {theirs}, not this store ({store_id}): draw it on "
                "the store it was asked of",
                param="answers",
            )
        if "node" not in row:
            if isinstance(row.get("aggregate"), dict):
                agg = _line(AggregateLine, row, path, i)
                merged = _aggregate_objects(agg)
                if agg.aggregate.question is not None:
                    question = agg.aggregate.question
            continue  # a route summary, or the aggregate
        r = _line(NodeRow, row, path, i)
        node, step, route = r.node, r.step, r.route or 0
        s = r.status
        if s == "found" and node not in {n for n, _ in detections}:
            detections += [(node, d) for d in map(_detection, r.detections) if d is not None]
        if RANK[s] >= RANK[status.get(node, "unknown")]:
            status[node] = s
        if step is None:
            if r.hop == 0:
                start = node
        else:
            steps.setdefault(route, []).append((step, node))
    if not status:
        raise InputError(f"{path} holds no answers; give the JSON-lines answers of query-near/query-path")
    routes = [[n for _, n in sorted(v)] for _, v in sorted(steps.items())]
    if routes and start is None:
        start = routes[0][0]
    if merged is None:
        objects = merge_detections(detections)  # a node asked twice: its detections once
        merged = [_found(o.label, o.position, o.size, o.nodes) for o in objects]
    return Answers(status, start, routes, tuple(merged), question)


def _line(model: type[L], row: dict, path: str | Path, i: int) -> L:
    """Line ``i`` of the file as a ``model``, or an InputError naming the file, the line and the field."""
    try:
        return model.model_validate(row)
    except ValidationError as exc:
        loc = [str(x) for x in exc.errors()[0]["loc"]]
        if loc and loc[0] in ("node", "step", "route"):
            reason = "its node, step and route must be integers"
        else:
            reason = f"{'.'.join(loc)}: {exc.errors()[0]['msg']}"
        raise InputError(f"{path} line {i} is not a query answer: {reason}") from None


def _detection(d: DetectionRecord) -> Detection | None:
    return Detection.from_json(d.to_json())


def _aggregate_objects(line: AggregateLine) -> list[Found]:
    """The objects of an ``aggregate`` line (those with a label and a position)."""
    out = []
    for o in line.aggregate.objects:
        size = [float(v) for v in o.size] if o.size is not None and min(o.size) > 0 else None
        out.append(_found(o.label, [float(v) for v in o.position], size, list(o.nodes)))
    return out


def _found(label: str, position: list[float], size: list[float] | None, nodes: list[int]) -> Found:
    return Found(
        label,
        position[0],
        position[1],
        tuple(nodes),
        position[2],
        None if size is None else (size[0], size[1], size[2]),
    )
