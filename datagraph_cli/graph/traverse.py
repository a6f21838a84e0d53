"""Which places to ask, in which order: the traversals behind query-near and query-path.

The graph is an undirected ``nx.Graph`` with int node keys, node attribute ``position`` [x, y, z]
and edge attribute ``distance_m``. All searches are networkx's; this module only orders, limits and
validates, and turns bad ids into one-line InputErrors (``param``: the query parameter at fault).

* ``plan_near``  (Algorithm 1): every node reachable from the start, nearest first. ``order="hops"``
  sorts by hop count (BFS level), then travel distance, then id; ``order="metric"`` sorts by travel
  distance (Dijkstra on ``distance_m``), then hops, then id. Travel distance is always the shortest
  distance along edges, never the straight line.
* ``check_path`` / ``shortest_path`` / ``k_routes`` (Algorithm 2): the nodes along a route in order.
* ``plan_all`` (query-all): every node, or the nodes given, or those within a straight-line radius of
  a point; by id, or with a point by distance from it (then id). Connected or not: a question about
  the building is put to every place in it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import islice
from typing import Literal

import networkx as nx

from datagraph_cli.errors import InputError, StoreError
from datagraph_cli.graph.ids import check_node, format_ids
from datagraph_cli.types import Visit

WEIGHT = "distance_m"
# Travel distances are sums of floats; two that agree to a micrometre count as a tie.
_TIE_DECIMALS = 6


@dataclass(slots=True)
class NearPlan:
    """The outcome of ``plan_near``: the visits in order and what was left out.

    reachable:   nodes in the start's connected component (the start included).
    unreachable: nodes in other components (never visited).
    limited:     reachable nodes dropped by max_hops / radius / max_nodes.
    """

    start: int
    order: str
    visits: list[Visit]
    reachable: int
    unreachable: int
    limited: int = 0


class RouteList(list):
    """``k_routes``'s answer: a list of routes (lists of node ids), shortest first, plus

    requested:  the K asked for;
    exhausted:  True when fewer than K distinct simple routes exist (all of them are here);
    lengths_m:  the length of each route in metres.
    """

    requested: int
    exhausted: bool
    lengths_m: list[float]


def _position(G: nx.Graph, node: int) -> tuple[float, float, float] | None:
    pos = G.nodes[node].get("position")
    if pos is None:
        return None
    x, y, z = (float(v) for v in list(pos)[:3])
    return (x, y, z)


def _weight(u: int, v: int, data: dict) -> float:
    """Edge weight for networkx: ``distance_m``, which must be a finite number >= 0."""
    try:
        w = float(data[WEIGHT])
    except (KeyError, TypeError, ValueError):
        raise StoreError(f"edge {u}-{v} has no valid {WEIGHT}; rebuild the store (datagraph build)") from None
    if not math.isfinite(w) or w < 0:
        raise StoreError(f"edge {u}-{v} has {WEIGHT}={w}; rebuild the store (datagraph build)")
    return w


def _component_summary(G: nx.Graph, node: int) -> str:

    comp = nx.node_connected_component(G, node)
    return f"{node} is in a part of {len(comp)} node{'s' if len(comp) != 1 else ''} ({format_ids(comp, 4)})"


# ---------------------------------------------------------------------------------------------
# Algorithm 1: nearest first


def check_near_options(order: str, max_nodes: int | None, max_hops: int | None, radius: float | None) -> None:
    """InputError for an unknown order or a limit out of range (``plan_near``'s options)."""
    if order not in ("hops", "metric"):
        raise InputError(f"`order` {order!r} is not known; use 'hops' or 'metric'", param="order")
    if max_nodes is not None and max_nodes < 1:
        raise InputError(f"`max_nodes` must be at least 1, got {max_nodes}", param="max_nodes")
    if max_hops is not None and max_hops < 0:
        raise InputError(f"`max_hops` must be 0 or more, got {max_hops}", param="max_hops")
    if radius is not None and not (radius >= 0 and math.isfinite(radius)):
        raise InputError(f"`radius` must be a finite number of metres >= 0, got {radius}", param="radius")


def plan_near(
    G: nx.Graph,
    start: object,
    *,
    order: Literal["hops", "metric"] = "hops",
    max_nodes: int | None = None,
    max_hops: int | None = None,
    radius: float | None = None,
) -> NearPlan:
    """Order every node reachable from ``start``, nearest first, and count what was left out.

    max_hops: keep nodes at most this many edges away; radius: keep nodes whose travel distance
    (shortest, along edges) is at most this many metres; max_nodes: keep the first N after ordering.
    The start itself is always visit 0 (hop 0, distance 0).
    """

    start = check_node(G, start)
    check_near_options(order, max_nodes, max_hops, radius)
    hops = nx.single_source_shortest_path_length(G, start)
    dist = nx.single_source_dijkstra_path_length(G, start, weight=_weight)
    reachable = len(hops)

    def key(v: int) -> tuple:
        d = round(dist[v], _TIE_DECIMALS)
        return (hops[v], d, v) if order == "hops" else (d, hops[v], v)

    keep = [
        v
        for v in hops
        if (max_hops is None or hops[v] <= max_hops) and (radius is None or dist[v] <= radius + 10.0**-_TIE_DECIMALS)
    ]
    keep.sort(key=key)
    if max_nodes is not None:
        keep = keep[:max_nodes]
    visits = [Visit(v, hops[v], float(dist[v]), _position(G, v)) for v in keep]
    return NearPlan(
        start=start,
        order=order,
        visits=visits,
        reachable=reachable,
        unreachable=G.number_of_nodes() - reachable,
        limited=reachable - len(visits),
    )


def nearest_node(G: nx.Graph, xyz: Sequence[float]) -> tuple[int, float]:
    """The node whose position is closest to ``xyz``: Euclidean in x, y (and z when given).

    Ties go to the lower id. Returns (node, distance in metres).
    """
    coords = [float(c) for c in xyz]
    if len(coords) not in (2, 3) or not all(math.isfinite(c) for c in coords):
        raise InputError(f"a position needs 2 or 3 finite coordinates (x,y[,z]), got {list(xyz)}", param="near")
    best: tuple[float, int] | None = None
    for v in G.nodes:
        pos = _position(G, v)
        if pos is None:
            continue
        d = math.dist(coords, pos[: len(coords)])
        if best is None or (d, v) < best:
            best = (d, v)
    if best is None:
        raise InputError("the graph has no nodes with a position; rebuild the store (datagraph build)")
    return best[1], best[0]


# ---------------------------------------------------------------------------------------------
# Algorithm 2: along a path


def check_path(G: nx.Graph, ids: Sequence[object], *, route: int | None = None) -> list[Visit]:
    """Validate a path (each consecutive pair must be an edge) and return its visits in order.

    Nodes may repeat (a path may come back through a place). distance_m is cumulative along the path.
    """
    nodes = [check_node(G, v, param="path") for v in ids]
    if not nodes:
        raise InputError("the path is empty; give at least one node id", param="path")
    visits = [Visit(nodes[0], 0, 0.0, _position(G, nodes[0]), step=0, route=route)]
    total = 0.0
    for i, (a, b) in enumerate(zip(nodes, nodes[1:]), start=1):
        if a == b:
            raise InputError(
                f"the path repeats node {a} at steps {i - 1} and {i}; list each place once per stay", param="path"
            )
        if not G.has_edge(a, b):
            nbrs = format_ids(G.neighbors(a))
            raise InputError(
                f"nodes {a} and {b} (steps {i - 1}-{i}) are not neighbours; neighbours of {a}: {nbrs}; "
                f"fix the path or give only its ends to route between them",
                param="path",
            )
        total += _weight(a, b, G.edges[a, b])
        visits.append(Visit(b, i, total, _position(G, b), step=i, route=route))
    return visits


def _check_connected(G: nx.Graph, a: int, b: int) -> None:

    if not nx.has_path(G, a, b):
        raise InputError(
            f"no route joins nodes {a} and {b}: they are in different parts of the graph "
            f"({_component_summary(G, a)}; {_component_summary(G, b)}); pick ends in the same part"
        )


def shortest_path(G: nx.Graph, source: object, target: object) -> list[int]:
    """The shortest route from source to target by ``distance_m`` (node ids, ends included)."""
    a, b = check_node(G, source, param="source"), check_node(G, target, param="target")
    _check_connected(G, a, b)
    return list(nx.dijkstra_path(G, a, b, weight=_weight))


def route_length(G: nx.Graph, path: Sequence[int]) -> float:
    """Length of a route in metres (sum of ``distance_m`` along it)."""
    return float(sum(_weight(u, v, G.edges[u, v]) for u, v in zip(path, path[1:])))


def k_routes(G: nx.Graph, source: object, target: object, k: int) -> RouteList:
    """The K shortest distinct simple routes from source to target by ``distance_m``, shortest first.

    When fewer than K exist all of them are returned and ``.exhausted`` is True.
    """
    a, b = check_node(G, source, param="source"), check_node(G, target, param="target")
    if k < 1:
        raise InputError(f"the number of routes must be at least 1, got {k}", param="routes")
    _check_connected(G, a, b)

    routes = RouteList(islice(nx.shortest_simple_paths(G, a, b, weight=_weight), k))
    routes.requested = k
    routes.exhausted = len(routes) < k
    routes.lengths_m = [route_length(G, r) for r in routes]
    return routes


def route_visits(G: nx.Graph, routes: Sequence[Sequence[int]]) -> list[Visit]:
    """Visits of several routes one after the other, each tagged with its route index."""
    out: list[Visit] = []
    for i, r in enumerate(routes):
        out.extend(check_path(G, r, route=i))
    return out


# ---------------------------------------------------------------------------------------------
# query-all: every node, or a selection


def plan_all(
    G: nx.Graph,
    *,
    nodes: Sequence[object] | None = None,
    near: Sequence[float] | None = None,
    radius: float | None = None,
) -> list[Visit]:
    """The visits of a query over many nodes: ``nodes`` (ids; every node when None, each once, in the
    order given), with ``near`` (x, y[, z]) ordered by straight-line distance from that point (then
    id) and, with ``radius``, only those within ``radius`` metres of it. ``hop`` is None (there is no
    start); ``distance_m`` is the distance from ``near`` (0 without it)."""
    if radius is not None:
        if near is None:
            raise InputError("`radius` is a distance from a point: give `near` (x, y[, z]) with it", param="radius")
        if not (math.isfinite(radius) and radius > 0):
            raise InputError(f"`radius` must be a distance above 0 m, got {radius}", param="radius")
    if nodes is None:
        ids = sorted(G.nodes)
    else:
        ids = list(dict.fromkeys(check_node(G, v, param="nodes") for v in nodes))
        if not ids:
            raise InputError("`nodes` is empty: give node ids, e.g. 1, 2, 5", param="nodes")
    dist = {v: 0.0 for v in ids}
    if near is not None:
        coords = [float(c) for c in near]
        if len(coords) not in (2, 3) or not all(math.isfinite(c) for c in coords):
            raise InputError(f"a position needs 2 or 3 finite coordinates (x,y[,z]), got {list(near)}", param="near")
        far = math.inf
        for v in ids:
            pos = _position(G, v)
            dist[v] = math.dist(coords, pos[: len(coords)]) if pos is not None else far
        ids.sort(key=lambda v: (dist[v], v))
        if radius is not None:
            ids = [v for v in ids if dist[v] <= radius]
    return [Visit(v, None, dist[v], _position(G, v)) for v in ids]
