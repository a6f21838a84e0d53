"""The datagraph as tools an agent calls: its places, routes and per-place answers, as plain JSON.

``Tools`` serves one or more loaded stores, each with the ``Asking`` (backend, cache) the queries
use, and answers ``call(name, arguments)`` with a ``ToolOutput``: a JSON object and, for
``node_views``, PNG images. ``serve.mcp`` puts these tools on the wire; nothing here knows MCP.

The tools (arguments in ``ARGS``; names and JSON schemas in docs/mcp.md):

* ``stores``, ``info``: what is served, and one store's summary (``Store.info``).
* ``nodes_near`` (nodes by straight distance from a position or a node), ``nodes_in_time`` (nodes
  the robot was at during a window of the mission), ``node`` (one place: pose, visits, neighbours,
  what the analyst measured), ``node_views`` (its rendered views as PNG), ``route`` (the K shortest
  routes between two nodes or positions).
* ``ask_near``, ``ask_path``, ``ask_all``: ``query_near``, ``query_path`` and ``query_all`` with the
  store's backend and cache.

Rules:

* **Bounded.** A list (nodes, routes, answers) comes in pages of at most ``limit`` items and
  ``max_chars`` characters of JSON; a page that stops short says ``truncated`` and gives a
  ``next_cursor``: the same tool called with ``cursor`` returns the next page of the same result
  (kept in memory: nothing is asked again). An answer's text is cut at ``MAX_ANSWER_CHARS``, a node's
  object list at ``MAX_OBJECTS``, and the views of ``node_views`` are made smaller until they fit
  their byte budget.
* **Errors.** Every failure is a ``ToolFailure`` with a one-line message that names the argument
  at fault (the library's ``DatagraphError`` with its parameters in the tools' argument names). A
  failure of the backend part-way through a query says how many answers came before it: those are
  in the cache, so asking again resumes.
* **Untrusted text is data.** Answers, labels and evidence (from a model or the log) are JSON string
  values, never part of a message or a description.
* **Cancellation, progress.** ``call(..., Call(cancel, progress))``: a query tells ``progress`` and
  checks ``cancel`` after each answer, and stops when it is set (``QueryRun.close``: pending work
  cancelled, every answer already received cached whole).
"""

from __future__ import annotations

import json
import math
import re
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from datagraph_cli.ask.aggregate import MERGE_RADIUS
from datagraph_cli.errors import DatagraphError

if TYPE_CHECKING:
    from datagraph_cli.ask.queries import Asking
    from datagraph_cli.graph.store import Store

# The query engine, the graph search (networkx) and the analyst (scipy) are imported by the first call
# that needs them, and a store's Asking made then: the tool list waits on none of them.

MAX_ANSWER_CHARS = 4000
"""Characters of one answer's text in a result (the rest is cut and ``answer_truncated`` set)."""
MAX_OBJECTS = 60
"""Measured objects listed by ``node`` (the nearest the node first)."""
MAX_DETECTIONS = 50
"""Detections listed with one answer."""
LIMIT = 50
"""Items on a page unless the call asks for fewer (at most ``MAX_LIMIT``)."""
MAX_LIMIT = 500
MAX_CHARS = 40_000
"""Characters of JSON on a page unless the call asks for fewer: about 10k tokens of an agent's context."""
VIEW_BYTES = 1_500_000
"""PNG bytes of ``node_views`` unless the call asks for fewer."""
KEPT_RESULTS = 64
"""Results whose further pages are kept for their cursors (the oldest forgotten first)."""

# The library's parameter -> the tools' argument of that meaning (in error messages).
ARG_NAMES = {"near": "position", "source": "from_node", "target": "to_node", "routes": "k"}


class ToolFailure(Exception):
    """A tool call that failed; ``str()`` is one line saying what to change."""


class Cancelled(Exception):
    """The caller gave up on the call (a client that disconnected)."""


@dataclass
class Served:
    """One store the tools serve: the name tools call it by, the store, and ``open_asking()``, which
    makes the ``Asking`` it is asked with (called once, on the first call that needs it)."""

    name: str
    store: Store
    open_asking: Callable[[], Asking]


@dataclass
class Call:
    """One call's links to its caller: ``cancel`` (set when the caller gives up) and ``progress(done,
    total)``, told after each answer of a query (from the call's thread)."""

    cancel: threading.Event = field(default_factory=threading.Event)
    progress: Callable[[int, int], None] | None = None


@dataclass
class ToolOutput:
    """A tool's result: ``data`` (a JSON object) and PNG ``images`` as (name, bytes)."""

    data: dict[str, Any]
    images: list[tuple[str, bytes]] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------
# Arguments: one pydantic model a tool; their JSON schemas are the tools' input schemas.

Position = Annotated[
    list[float], Field(min_length=2, max_length=3, description="x, y[, z] in the store's odometry frame, m")
]
NodeId = Annotated[int, Field(ge=0, description="a node id (see nodes_near, info)")]
Limit = Annotated[int | None, Field(ge=1, le=MAX_LIMIT, description=f"items on a page (default {LIMIT})")]
Chars = Annotated[
    int | None, Field(ge=1000, le=1_000_000, description=f"characters of JSON on a page (default {MAX_CHARS})")
]
Cursor = Annotated[
    str | None,
    Field(description="next_cursor of an earlier call of this tool: its next page (the other arguments are ignored)"),
]
StoreName = Annotated[str | None, Field(description="the store's name (see stores); may be left out with one store")]
Question = Annotated[str, Field(min_length=1, max_length=2000, description="the question put to every node asked")]
Stop = Annotated[bool, Field(description="stop at the first node whose answer satisfies the question")]
MaxNodes = Annotated[
    int | None, Field(ge=1, description="ask at most this many nodes (at most one LMM call each; none when cached)")
]


class _Args(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StoresArgs(_Args):
    pass


class InfoArgs(_Args):
    store: StoreName = None


class NodesNearArgs(_Args):
    store: StoreName = None
    position: Position | None = None
    node: NodeId | None = None
    radius: Annotated[float, Field(gt=0, description="straight-line distance from the position, m")] = 10.0
    k: Annotated[int, Field(ge=1, le=MAX_LIMIT, description="at most this many nodes, nearest first")] = 10
    cursor: Cursor = None


class NodesInTimeArgs(_Args):
    store: StoreName = None
    start_s: Annotated[float, Field(description="window start, s (from the mission start unless absolute)")]
    end_s: Annotated[float, Field(description="window end, s")]
    absolute: Annotated[bool, Field(description="start_s and end_s are log times, not seconds from the start")] = False
    limit: Limit = None
    cursor: Cursor = None


class NodeArgs(_Args):
    store: StoreName = None
    node: NodeId


class NodeViewsArgs(_Args):
    store: StoreName = None
    node: NodeId
    size: Annotated[int, Field(ge=64, le=2048, description="pixels of each view's long side")] = 512
    max_bytes: Annotated[
        int, Field(ge=20_000, le=20_000_000, description="PNG bytes of all views together; views shrink to fit")
    ] = VIEW_BYTES


class RouteArgs(_Args):
    store: StoreName = None
    from_node: NodeId | None = None
    from_position: Position | None = None
    to_node: NodeId | None = None
    to_position: Position | None = None
    k: Annotated[int, Field(ge=1, description="the K shortest distinct routes (at most 20)")] = 1
    limit: Limit = None
    cursor: Cursor = None


class _AskArgs(_Args):
    store: StoreName = None
    question: Question
    stop_on_found: Stop = False
    max_nodes: MaxNodes = None
    limit: Limit = None
    max_chars: Chars = None


class AskNearArgs(_AskArgs):
    node: NodeId | None = None
    position: Position | None = None
    order: Annotated[
        Literal["hops", "metric"],
        Field(description="hops: breadth-first (ties by distance); metric: travel distance along edges"),
    ] = "hops"
    max_hops: Annotated[int | None, Field(ge=0, description="ask nodes at most this many edges away")] = None
    radius: Annotated[float | None, Field(gt=0, description="ask nodes within this travel distance, m")] = None
    cursor: Cursor = None


class AskPathArgs(_AskArgs):
    path: Annotated[list[int] | None, Field(description="node ids along the route (each pair an edge)")] = None
    from_node: NodeId | None = None
    from_position: Position | None = None
    to_node: NodeId | None = None
    to_position: Position | None = None
    k: Annotated[int | None, Field(ge=1, description="compare the K shortest routes (at most 20), a verdict each")] = (
        None
    )
    cursor: Cursor = None


class AskAllArgs(_AskArgs):
    nodes: Annotated[list[int] | None, Field(description="ask only these node ids")] = None
    position: Position | None = None
    radius: Annotated[float | None, Field(gt=0, description="only nodes within this straight distance, m")] = None
    aggregate: Annotated[
        Literal["count", "list", "any"] | None,
        Field(description="count (default for how many...), list, or any (stop at the first yes)"),
    ] = None
    merge_radius: Annotated[
        float, Field(ge=0, description="unsized detections of one label nearer than this are one object, m")
    ] = MERGE_RADIUS
    cursor: Cursor = None


# ---------------------------------------------------------------------------------------------
# Pages


class _Pages:
    """The items of recent results, for their cursors (thread-safe; the oldest forgotten first)."""

    def __init__(self, keep: int = KEPT_RESULTS) -> None:
        self._kept: OrderedDict[str, tuple[str, str, dict[str, Any], list[dict[str, Any]], int, int]] = OrderedDict()
        self._keep = keep
        self._lock = threading.Lock()

    def first(
        self, tool: str, key: str, head: dict[str, Any], items: list[dict[str, Any]], limit: int, chars: int
    ) -> dict[str, Any]:
        rid = uuid.uuid4().hex[:12]
        with self._lock:
            self._kept[rid] = (tool, key, head, items, limit, chars)
            while len(self._kept) > self._keep:
                self._kept.popitem(last=False)
        return self._page(tool, rid, 0)

    def next(self, tool: str, cursor: str) -> dict[str, Any]:
        m = re.fullmatch(r"(\w+):([0-9a-f]{12}):(\d+)", cursor)
        if m is None or m.group(1) != tool:
            raise ToolFailure(f"`cursor` {cursor!r} is not a cursor of {tool}: give the next_cursor {tool} returned")
        with self._lock:
            known = m.group(2) in self._kept
        if not known:
            raise ToolFailure(
                f"`cursor` {cursor}: that result is no longer kept (the server keeps the last {self._keep}); "
                f"call {tool} again without cursor"
            )
        return self._page(tool, m.group(2), int(m.group(3)))

    def _page(self, tool: str, rid: str, start: int) -> dict[str, Any]:
        with self._lock:
            _, key, head, items, limit, chars = self._kept[rid]
        page: list[dict[str, Any]] = []
        used = len(json.dumps(head))
        for item in items[start : start + limit]:
            size = len(json.dumps(item)) + 2
            if page and used + size > chars:
                break
            page.append(item)
            used += size
        end = start + len(page)
        more = end < len(items)
        out = {**head, key: page, "offset": start, "returned": len(page), "total": len(items), "truncated": more}
        out["next_cursor"] = f"{tool}:{rid}:{end}" if more else None
        if more:
            out["note"] = f"truncated: {len(items) - end} more; call {tool} with cursor={out['next_cursor']!r}"
        return out


# ---------------------------------------------------------------------------------------------
# Messages


_NAMED = re.compile(r"`(\w+)`")


def failure_message(exc: DatagraphError) -> str:
    """A library error in the tools' argument names, on one line."""
    message = str(exc)
    if exc.param and f"`{exc.param}`" not in message:
        message = f"`{exc.param}`: {message}"
    message = _NAMED.sub(lambda m: f"`{ARG_NAMES.get(m.group(1), m.group(1))}`", message)
    return " ".join(message.split())


def validation_failure(exc: ValidationError, tool: str) -> str:
    """The first problem of the arguments, naming the argument (and how many others there are)."""
    errors = exc.errors()
    e = errors[0]
    where = ".".join(str(p) for p in e["loc"]) or "arguments"
    if e["type"] == "extra_forbidden":
        text = f"{tool} has no argument `{where}`"
    elif e["type"] == "missing":
        text = f"{tool} needs the argument `{where}`"
    else:
        text = f"argument `{where}` of {tool}: {e['msg']}"
    more = f" (and {len(errors) - 1} more problem(s))" if len(errors) > 1 else ""
    return " ".join((text + more).split())


# ---------------------------------------------------------------------------------------------
# The tools


def _r3(values: Sequence[float] | None) -> list[float] | None:
    return None if values is None else [round(float(v), 3) for v in values]


def _yaw_deg(q: Sequence[float]) -> float:
    qx, qy, qz, qw = (float(v) for v in q)
    return round(math.degrees(math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))), 2)


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):  # numpy arrays and scalars
        return o.tolist()
    if isinstance(o, BaseModel):
        return o.model_dump()
    return str(o)  # paths


def jsonable(value: Any) -> Any:
    """``value`` with numpy arrays and scalars, tuples, models and paths as JSON types."""
    return json.loads(json.dumps(value, default=_json_default))


@dataclass
class _Spec:
    name: str
    description: str
    args: type[_Args]
    run: Callable[[Any, Call], ToolOutput]
    read_only: bool = True


class Tools:
    """The tools over ``served`` stores (their names unique). ``call`` is thread-safe."""

    def __init__(self, served: Sequence[Served]) -> None:
        if not served:
            raise ValueError("serve at least one store")
        self.served = {s.name: s for s in served}
        if len(self.served) != len(served):
            raise ValueError("store names must be unique")
        self._pages = _Pages()
        self._analyst: Any = None
        self._askings: dict[str, Asking] = {}
        self._lock = threading.Lock()
        self.specs = {s.name: s for s in self._specs()}

    # -- the registry ----------------------------------------------------------------------------
    def _specs(self) -> list[_Spec]:
        return [
            _Spec(
                "stores",
                "The stores served: name, path, nodes, edges, time span, backend and model.",
                StoresArgs,
                self._stores,
            ),
            _Spec(
                "info",
                "One store's summary: nodes, edges, extent, path length, scans, time span, loop closure, "
                "odometry health (degraded nodes).",
                InfoArgs,
                self._info,
            ),
            _Spec(
                "nodes_near",
                "Nodes within `radius` m (straight line) of a `position` [x, y(, z)] or a `node`, "
                "nearest first, at most `k`: id, position, distance, degraded, time, neighbours.",
                NodesNearArgs,
                self._nodes_near,
            ),
            _Spec(
                "nodes_in_time",
                "Nodes the robot was at during a time window of the mission (seconds from its "
                "start, or log times with absolute): each with the visits that overlap the window.",
                NodesInTimeArgs,
                self._nodes_in_time,
            ),
            _Spec(
                "node",
                "One node: pose, time range and visits, degraded, scans and points, neighbours, and what "
                "the offline analyst measured there (floor, ceiling, clearance, objects with sizes).",
                NodeArgs,
                self._node,
            ),
            _Spec(
                "node_views",
                "A node's rendered views (top-down and oblique PNG images of its lidar snapshot, "
                "coloured by height) within a byte budget.",
                NodeViewsArgs,
                self._node_views,
            ),
            _Spec(
                "route",
                "The K shortest distinct routes between two nodes or positions (nearest node), along "
                "traversable edges: node ids and length.",
                RouteArgs,
                self._route,
            ),
            _Spec(
                "ask_near",
                "Algorithm 1: ask `question` of every node outward from a `node` or `position`, "
                "nearest first (stop_on_found, max_nodes, max_hops, radius). Each result: node, position, "
                "answer, found, detections. Answers are cached.",
                AskNearArgs,
                self._ask_near,
                read_only=False,
            ),
            _Spec(
                "ask_path",
                "Algorithm 2: ask `question` of every node along a route (`path`, or from/to nodes or "
                "positions; `k` routes with a verdict each), in order.",
                AskPathArgs,
                self._ask_path,
                read_only=False,
            ),
            _Spec(
                "ask_all",
                "Ask `question` of every node (or `nodes`, or those within `radius` of `position`), then "
                "the aggregate: detections merged across nodes, counted once (aggregate count, list or any).",
                AskAllArgs,
                self._ask_all,
                read_only=False,
            ),
        ]

    def schema(self, name: str) -> dict[str, Any]:
        """The JSON schema of a tool's arguments: each property with its description at its top (an
        optional argument's is inside its anyOf otherwise), without pydantic's titles."""
        schema = self.specs[name].args.model_json_schema()
        schema.pop("title", None)
        for prop in schema.get("properties", {}).values():
            prop.pop("title", None)
            for branch in prop.get("anyOf", []):
                if "description" in branch and "description" not in prop:
                    prop["description"] = branch.pop("description")
        return schema

    def call(self, name: str, arguments: dict[str, Any] | None, call: Call | None = None) -> ToolOutput:
        """Run a tool. Raises ToolFailure (one line) for anything the caller can change, Cancelled when
        ``call.cancel`` was set during a query."""
        spec = self.specs.get(name)
        if spec is None:
            raise ToolFailure(f"no tool {name!r}: the tools are {', '.join(self.specs)}")
        cursor = (arguments or {}).get("cursor")
        if cursor is not None and "cursor" in spec.args.model_fields:
            if not isinstance(cursor, str):
                raise ToolFailure(f"`cursor` of {name} is the next_cursor string a page of {name} gave")
            return ToolOutput(self._pages.next(name, cursor))  # the other arguments are the first call's
        try:
            args = spec.args.model_validate(arguments or {})
        except ValidationError as exc:
            raise ToolFailure(validation_failure(exc, name)) from None
        try:
            return spec.run(args, call or Call())
        except DatagraphError as exc:
            raise ToolFailure(failure_message(exc)) from None

    # -- helpers ---------------------------------------------------------------------------------
    def _served(self, name: str | None) -> Served:
        if name is None:
            if len(self.served) == 1:
                return next(iter(self.served.values()))
            raise ToolFailure(f"several stores are served: give `store`, one of {', '.join(self.served)}")
        s = self.served.get(name)
        if s is None:
            raise ToolFailure(f"no store {name!r} is served: give `store` as one of {', '.join(self.served)}")
        return s

    def _asking(self, s: Served) -> Asking:
        with self._lock:
            if s.name not in self._askings:
                self._askings[s.name] = s.open_asking()
            return self._askings[s.name]

    @staticmethod
    def _node_id(store: Store, node: int) -> int:
        from datagraph_cli.graph.traverse import check_node

        return check_node(store.graph, node)

    @staticmethod
    def _endpoint(store: Store, node: int | None, position: list[float] | None, what: str) -> dict[str, Any]:
        """``{"node": id}`` of ``{what}_node`` or the node nearest ``{what}_position`` (with its distance)."""
        from datagraph_cli.graph.traverse import check_node, nearest_node

        if (node is None) == (position is None):
            raise ToolFailure(f"give exactly one of `{what}_node` or `{what}_position`")
        if node is not None:
            return {"node": check_node(store.graph, node, param=f"{what}_node")}
        nid, dist = nearest_node(store.graph, position or [])
        return {"node": nid, "distance_m": round(dist, 3)}

    def _time_zero(self, store: Store) -> float:
        span = store.meta.get("time_span")
        if span:
            return float(span[0])
        return min((n.time_range[0] for n in store.nodes.values()), default=0.0)

    def _node_item(self, store: Store, nid: int, distance: float | None = None) -> dict[str, Any]:
        rec = store.nodes[nid]
        t0 = self._time_zero(store)
        item: dict[str, Any] = {"node": nid, "position": _r3(rec.position)}
        if distance is not None:
            item["distance_m"] = round(distance, 3)
        item.update(
            degraded=rec.degraded,
            time_from_start_s=[round(rec.time_range[0] - t0, 3), round(rec.time_range[1] - t0, 3)],
            visits=len(rec.visits) or 1,
            neighbours=sorted(store.neighbours[nid]),
        )
        return item

    # -- stores, info ----------------------------------------------------------------------------
    def _stores(self, args: StoresArgs, call: Call) -> ToolOutput:
        rows = []
        for s in self.served.values():
            asking = self._asking(s)
            b = asking.backend
            rows.append(
                {
                    "name": s.name,
                    "path": str(s.store.root),
                    "store_id": s.store.store_id,
                    "nodes": len(s.store.nodes),
                    "edges": len(s.store.data.edges),
                    "duration_s": s.store.meta.get("duration_s"),
                    "degraded_nodes": len(s.store.degraded_nodes()),
                    "backend": b.name,
                    "model": b.model,
                    "cache": asking.cache is not None,
                }
            )
        return ToolOutput({"stores": rows})

    def _info(self, args: InfoArgs, call: Call) -> ToolOutput:
        s = self._served(args.store)
        return ToolOutput(jsonable({"name": s.name, **s.store.info()}))

    # -- places ----------------------------------------------------------------------------------
    def _nodes_near(self, args: NodesNearArgs, call: Call) -> ToolOutput:
        from datagraph_cli.graph.traverse import plan_all

        s = self._served(args.store)
        if (args.node is None) == (args.position is None):
            raise ToolFailure("give exactly one of `node` (an id) or `position` ([x, y] or [x, y, z])")
        if args.node is not None:
            centre = list(s.store.nodes[self._node_id(s.store, args.node)].position)
        else:
            centre = list(args.position or [])
        visits = plan_all(s.store.graph, near=centre, radius=args.radius)[: args.k]
        items = [self._node_item(s.store, v.node, v.distance_m) for v in visits]
        head = {"store": s.name, "centre": _r3(centre), "radius_m": args.radius}
        return ToolOutput(self._pages.first("nodes_near", "nodes", head, items, args.k, MAX_CHARS))

    def _nodes_in_time(self, args: NodesInTimeArgs, call: Call) -> ToolOutput:
        s = self._served(args.store)
        if not (math.isfinite(args.start_s) and math.isfinite(args.end_s)) or args.end_s < args.start_s:
            raise ToolFailure(f"`end_s` ({args.end_s}) must be a time at or after `start_s` ({args.start_s})")
        t0 = 0.0 if args.absolute else self._time_zero(s.store)
        lo, hi = args.start_s + t0, args.end_s + t0
        hits: list[tuple[float, dict[str, Any]]] = []
        for nid, rec in s.store.nodes.items():
            spans = [tuple(v) for v in rec.visits] or [tuple(rec.time_range)]
            overlap = [(a, b) for a, b in spans if a <= hi and b >= lo]
            if overlap:
                item = self._node_item(s.store, nid)
                item["visits_in_window_s"] = [[round(a - t0, 3), round(b - t0, 3)] for a, b in overlap]
                hits.append((min(a for a, _ in overlap), item))
        hits.sort(key=lambda h: (h[0], h[1]["node"]))
        head = {"store": s.name, "window_s": [args.start_s, args.end_s], "absolute": args.absolute}
        items = [item for _, item in hits]
        return ToolOutput(self._pages.first("nodes_in_time", "nodes", head, items, args.limit or LIMIT, MAX_CHARS))

    def _measure(self, s: Served, nid: int) -> Any:
        from datagraph_cli.backends.builtin import BuiltinBackend

        backend = self._asking(s).backend
        if not isinstance(backend, BuiltinBackend):
            if self._analyst is None:
                self._analyst = BuiltinBackend()
            backend = self._analyst
        return backend.measure(s.store.snapshot(nid))

    def _node(self, args: NodeArgs, call: Call) -> ToolOutput:
        s = self._served(args.store)
        nid = self._node_id(s.store, args.node)
        rec = s.store.nodes[nid]
        t0 = self._time_zero(s.store)
        g = s.store.graph
        neighbours = [
            {"node": v, "distance_m": round(float(g.edges[nid, v]["distance_m"]), 3), "kind": g.edges[nid, v]["kind"]}
            for v in sorted(g.neighbors(nid))
        ]
        m = self._measure(s, nid)
        at = rec.position[:2]
        objects = sorted(m.objects, key=lambda o: math.dist(o.centre[:2], at))
        measured = {
            k: jsonable(getattr(m, k))
            for k in (
                "floor_z",
                "ceiling_z",
                "room_height",
                "floor_tilt_deg",
                "extent",
                "floor_area_seen_m2",
                "free_floor_area_m2",
                "clearance_m",
                "clearance_at",
                "passable",
                "clearance_unknown",
                "observed_near",
                "notes",
            )
        }
        data = {
            "store": s.name,
            "node": nid,
            "position": _r3(rec.position),
            "orientation": _r3(rec.orientation),
            "yaw_deg": _yaw_deg(rec.orientation),
            "time_from_start_s": [round(rec.time_range[0] - t0, 3), round(rec.time_range[1] - t0, 3)],
            "visits_from_start_s": [[round(a - t0, 3), round(b - t0, 3)] for a, b in rec.visits],
            "degraded": rec.degraded,
            "scans": rec.scans,
            "points": rec.points,
            "neighbours": neighbours,
            "measured": measured,
            "objects": [
                {
                    "id": o.id,
                    "centre": _r3(o.centre),
                    "size": _r3([o.length, o.width, o.height]),
                    "yaw_deg": round(o.yaw_deg, 1),
                    "posture": o.posture,
                    "shape": o.shape,
                    "person_sized": o.person_sized,
                    "own": o.in_node_area and o.nearer_node is None,
                    "nearer_node": o.nearer_node,
                    "n_points": o.n_points,
                }
                for o in objects[:MAX_OBJECTS]
            ],
            "objects_total": len(objects),
            "objects_truncated": len(objects) > MAX_OBJECTS,
        }
        return ToolOutput(data)

    def _node_views(self, args: NodeViewsArgs, call: Call) -> ToolOutput:
        from datagraph_cli.render.png import png_bytes
        from datagraph_cli.render.views import render_node_views

        s = self._served(args.store)
        nid = self._node_id(s.store, args.node)
        snap = s.store.snapshot(nid)
        size = args.size
        while True:
            views = [(n, img) for n, img in render_node_views(snap.points, snap.position, snap.orientation, size=size)]
            pngs = [(n, img.width, img.height, png_bytes(img)) for n, img in views]
            total = sum(len(p) for *_, p in pngs)
            if total <= args.max_bytes or size <= 64:
                break
            size = max(64, int(size * 0.7))  # PNG bytes grow about with the pixels: shrink until they fit
        kept, used = [], 0
        for name, w, h, png in pngs:
            if used + len(png) <= args.max_bytes:
                kept.append((name, w, h, png))
                used += len(png)
        data = {
            "store": s.name,
            "node": nid,
            "size": size,
            "views": [{"name": n, "width": w, "height": h, "bytes": len(p)} for n, w, h, p in kept],
            "bytes": used,
            "truncated": size < args.size or len(kept) < len(pngs),
            "legend": "top: north (+y) up, the node at the marker with its heading; oblique: from above and behind "
            "the robot; points coloured by height above the floor (key in the image), floor grey, ceiling removed",
        }
        if len(kept) < len(pngs):
            data["note"] = f"{len(pngs) - len(kept)} view(s) left out to keep within max_bytes={args.max_bytes}"
        return ToolOutput(data, [(n, p) for n, _, _, p in kept])

    def _route(self, args: RouteArgs, call: Call) -> ToolOutput:
        from datagraph_cli.ask.queries import MAX_ROUTES
        from datagraph_cli.graph.traverse import k_routes

        if args.k > MAX_ROUTES:
            raise ToolFailure(f"`k` is at most {MAX_ROUTES}, got {args.k}")
        s = self._served(args.store)
        a = self._endpoint(s.store, args.from_node, args.from_position, "from")
        b = self._endpoint(s.store, args.to_node, args.to_position, "to")
        found = k_routes(s.store.graph, a["node"], b["node"], args.k)
        items = [
            {"route": i, "nodes": list(r), "length_m": round(length, 3), "hops": len(r) - 1}
            for i, (r, length) in enumerate(zip(found, found.lengths_m))
        ]
        head = {"store": s.name, "from": a, "to": b, "requested": args.k, "exhausted": found.exhausted}
        return ToolOutput(self._pages.first("route", "routes", head, items, args.limit or LIMIT, MAX_CHARS))

    # -- asking ----------------------------------------------------------------------------------
    def _drain(self, run: Any, call: Call, max_nodes: int | None = None) -> list[Any]:
        """The run's results in order, each told to ``call.progress``; stops at ``max_nodes`` results,
        and when ``call.cancel`` is set."""
        from datagraph_cli.errors import LMMError

        results: list[Any] = []
        with run:
            try:
                for r in run:
                    results.append(r)
                    if call.cancel.is_set():
                        raise Cancelled()
                    if call.progress is not None:
                        call.progress(len(results), min(run.stats.total, max_nodes or run.stats.total))
                    if max_nodes is not None and len(results) >= max_nodes:
                        break
            except LMMError as exc:
                raise ToolFailure(
                    f"{failure_message(exc)} ({len(results)} answer(s) before the failure are cached: ask again "
                    "to resume)"
                ) from None
        return results

    @staticmethod
    def _result(r: Any) -> dict[str, Any]:
        """One answer as the tools return it: the query's JSON line (``QueryResult.to_json``) without
        the backend's details (``degraded`` kept), its answer and detections bounded."""
        out = r.to_json()
        details = out.pop("details", None) or {}
        if details.get("degraded"):
            out["degraded"] = True
        if len(out["answer"]) > MAX_ANSWER_CHARS:
            out["answer_chars"] = len(out["answer"])
            out["answer"] = out["answer"][:MAX_ANSWER_CHARS]
            out["answer_truncated"] = True
        if len(out["detections"]) > MAX_DETECTIONS:
            out["detections_total"] = len(out["detections"])
            out["detections"] = out["detections"][:MAX_DETECTIONS]
        return jsonable(out)

    def _answers(self, tool: str, head: dict[str, Any], results: list[Any], run: Any, args: _AskArgs) -> dict[str, Any]:
        head = {**head, "question": args.question, "stats": run.stats.to_json()}
        items = [self._result(r) for r in results]
        return self._pages.first(tool, "results", head, items, args.limit or LIMIT, args.max_chars or MAX_CHARS)

    def _ask_near(self, args: AskNearArgs, call: Call) -> ToolOutput:
        from datagraph_cli.ask.queries import query_near
        from datagraph_cli.graph.traverse import nearest_node

        s = self._served(args.store)
        run, plan = query_near(
            s.store,
            args.question,
            self._asking(s),
            node=args.node,
            near=args.position,
            order=args.order,
            max_nodes=args.max_nodes,
            max_hops=args.max_hops,
            radius=args.radius,
            stop_on_found=args.stop_on_found,
        )
        results = self._drain(run, call)
        start: dict[str, Any] = {"node": plan.start}
        if args.position is not None:
            start["distance_m"] = round(nearest_node(s.store.graph, args.position)[1], 3)
        head = {"store": s.name, "store_id": s.store.store_id, "start": start, "unreachable": plan.unreachable}
        return ToolOutput(self._answers("ask_near", head, results, run, args))

    def _ask_path(self, args: AskPathArgs, call: Call) -> ToolOutput:
        from datagraph_cli.ask.queries import query_path, route_verdicts

        s = self._served(args.store)
        ends: dict[str, Any] = {}
        source = target = None
        if args.path is None:
            a = self._endpoint(s.store, args.from_node, args.from_position, "from")
            b = self._endpoint(s.store, args.to_node, args.to_position, "to")
            source, target, ends = a["node"], b["node"], {"from": a, "to": b}
        elif any(v is not None for v in (args.from_node, args.from_position, args.to_node, args.to_position, args.k)):
            raise ToolFailure("`path` lists the route itself: do not combine it with from_*, to_* or `k`")
        run, plan = query_path(
            s.store,
            args.question,
            self._asking(s),
            path=args.path,
            source=source,
            target=target,
            routes=args.k or 1,
            stop_on_found=args.stop_on_found,
        )
        results = self._drain(run, call, args.max_nodes)
        head: dict[str, Any] = {"store": s.name, "store_id": s.store.store_id, **ends}
        head["routes"] = route_verdicts(plan, results)
        if plan.exhausted:
            head["routes_note"] = f"only {len(plan.routes)} distinct route(s) exist, fewer than the {plan.requested}"
        return ToolOutput(self._answers("ask_path", head, results, run, args))

    def _ask_all(self, args: AskAllArgs, call: Call) -> ToolOutput:
        from datagraph_cli.ask.queries import all_aggregate, query_all_run
        from datagraph_cli.graph.traverse import plan_all

        s = self._served(args.store)
        nodes = args.nodes
        if args.max_nodes is not None:
            # The budget is the first max_nodes of the plan (in its order): exactly those are asked.
            chosen = plan_all(s.store.graph, nodes=args.nodes, near=args.position, radius=args.radius)
            nodes = [v.node for v in chosen[: args.max_nodes]] or None
            if nodes is None:
                raise ToolFailure(f"no node lies within `radius` {args.radius:g} m of `position`: nothing to ask")
        run, plan = query_all_run(
            s.store,
            args.question,
            self._asking(s),
            aggregate=args.aggregate,
            merge_radius=args.merge_radius,
            stop_on_found=args.stop_on_found,
            nodes=nodes,
            near=args.position,
            radius=args.radius,
        )
        results = self._drain(run, call)
        agg = all_aggregate(args.question, plan, run, results)
        summary = jsonable(agg.to_dict())
        summary["count_text"] = agg.count_text
        if len(summary.get("objects", [])) > MAX_LIMIT:
            summary["objects_total"] = len(summary["objects"])
            summary["objects"] = summary["objects"][:MAX_LIMIT]
            summary["objects_truncated"] = True
        head = {"store": s.name, "store_id": s.store.store_id, "aggregate": summary}
        return ToolOutput(self._answers("ask_all", head, results, run, args))
