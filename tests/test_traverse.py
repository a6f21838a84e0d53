"""Traversal order, limits and path checks, compared with networkx itself."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datagraph_cli.errors import InputError, StoreError
from datagraph_cli.graph.traverse import (
    Visit,
    check_node,
    check_path,
    format_ids,
    k_routes,
    nearest_node,
    plan_near,
    route_length,
    route_visits,
    shortest_path,
)


def graph(edges, positions=None) -> nx.Graph:
    """Graph from (u, v, distance_m) triples; positions default to (id, 0, 0)."""
    G = nx.Graph()
    for u, v, d in edges:
        G.add_edge(u, v, distance_m=d, kind="traversed")
    for n in G.nodes:
        G.nodes[n]["position"] = list(positions[n]) if positions else [float(n), 0.0, 0.0]
    return G


def grid(w: int, h: int, spacing: float = 3.0) -> nx.Graph:
    G = nx.Graph()
    for y in range(h):
        for x in range(w):
            G.add_node(y * w + x, position=[x * spacing, y * spacing, 0.0])
    for y in range(h):
        for x in range(w):
            n = y * w + x
            if x + 1 < w:
                G.add_edge(n, n + 1, distance_m=spacing)
            if y + 1 < h:
                G.add_edge(n, n + w, distance_m=spacing)
    return G


def ids(visits: list[Visit]) -> list[int]:
    return [v.node for v in visits]


def near(G: nx.Graph, start: int, **options) -> list[Visit]:
    return plan_near(G, start, **options).visits


def raised(call, *args, **kwargs) -> InputError:
    """The InputError that ``call`` raises."""
    with pytest.raises(InputError) as err:
        call(*args, **kwargs)
    return err.value


# --- plan_near -----------------------------------------------------------------------------------


def test_grid_hops_order_matches_networkx_levels():
    G = grid(5, 4)
    start = 7
    visits = near(G, start)
    hops = nx.single_source_shortest_path_length(G, start)
    dist = nx.single_source_dijkstra_path_length(G, start, weight="distance_m")
    assert sorted(ids(visits)) == sorted(G.nodes)
    assert visits[0] == Visit(start, 0, 0.0, (6.0, 3.0, 0.0))
    for v in visits:
        assert v.hop == hops[v.node]
        assert v.distance_m == pytest.approx(dist[v.node])
    # uniform spacing: ties in hops are ties in distance, so id order within each level
    assert [(v.hop, v.node) for v in visits] == sorted((hops[n], n) for n in G.nodes)


def test_chain_from_middle_breaks_equal_ties_by_id():
    G = graph([(i, i + 1, 3.0) for i in range(6)])
    assert ids(near(G, 3)) == [3, 2, 4, 1, 5, 0, 6]
    assert ids(near(G, 0)) == list(range(7))
    assert [v.distance_m for v in near(G, 0)] == [3.0 * i for i in range(7)]


def test_within_a_level_nearer_by_travel_distance_comes_first():
    # all three are one hop away; 5 is nearest, 3 and 4 tie on distance -> id order
    G = graph([(0, 3, 2.0), (0, 4, 2.0), (0, 5, 1.0)])
    assert ids(near(G, 0)) == [0, 5, 3, 4]


def test_hop_level_distance_is_travel_distance_not_edge_length():
    # node 1 is one hop away over a 10 m edge, but only 2 m away via node 2
    G = graph([(0, 1, 10.0), (0, 2, 1.0), (2, 1, 1.0)])
    visits = near(G, 0)
    assert ids(visits) == [0, 2, 1]
    assert visits[2].hop == 1 and visits[2].distance_m == pytest.approx(2.0)


def test_metric_order_differs_from_hops():
    G = graph([(0, 1, 0.5), (1, 2, 0.5), (0, 3, 5.0)])
    assert ids(near(G, 0, order="hops")) == [0, 1, 3, 2]
    assert ids(near(G, 0, order="metric")) == [0, 1, 2, 3]


def test_metric_ties_by_hops_then_id_even_with_float_rounding():
    # 0.7 + 0.1 == 0.7999999999999999 < 0.8: a tie to a micrometre, so fewer hops wins
    G = graph([(0, 1, 0.7), (1, 9, 0.1), (0, 8, 0.8)])
    assert ids(near(G, 0, order="metric")) == [0, 1, 8, 9]
    # exact tie in distance and hops -> id order
    G = graph([(0, 7, 1.0), (0, 6, 1.0)])
    assert ids(near(G, 0, order="metric")) == [0, 6, 7]


def test_metric_order_matches_dijkstra():
    G = grid(6, 3)
    for i, (u, v) in enumerate(sorted(G.edges)):
        G.edges[u, v]["distance_m"] = 1.0 + (i * 7 % 5) * 0.5
    dist = nx.single_source_dijkstra_path_length(G, 4, weight="distance_m")
    visits = near(G, 4, order="metric")
    got = [v.distance_m for v in visits]
    assert got == sorted(got)
    assert {v.node: v.distance_m for v in visits} == pytest.approx(dist)


def test_disconnected_parts_are_not_visited_but_counted():
    G = graph([(0, 1, 1.0), (1, 2, 1.0), (10, 11, 1.0), (20, 21, 1.0)])
    G.add_node(30, position=[0, 0, 0])
    plan = plan_near(G, 1)
    assert ids(plan.visits) == [1, 0, 2]
    assert (plan.reachable, plan.unreachable, plan.limited) == (3, 5, 0)


def test_start_without_edges_yields_itself():
    G = graph([(0, 1, 1.0)])
    G.add_node(5, position=[9.0, 9.0, 0.0])
    plan = plan_near(G, 5)
    assert plan.visits == [Visit(5, 0, 0.0, (9.0, 9.0, 0.0))]
    assert plan.unreachable == 2


def test_max_nodes_max_hops_and_radius():
    G = graph([(i, i + 1, 3.0) for i in range(9)])
    assert ids(near(G, 0, max_nodes=4)) == [0, 1, 2, 3]
    assert ids(near(G, 5, max_hops=1)) == [5, 4, 6]
    assert ids(near(G, 5, max_hops=0)) == [5]
    # radius is travel distance, inclusive: 6 m reaches two hops
    assert ids(near(G, 5, radius=6.0)) == [5, 4, 6, 3, 7]
    assert ids(near(G, 5, radius=5.99)) == [5, 4, 6]
    plan = plan_near(G, 5, radius=6.0, max_nodes=2)
    assert ids(plan.visits) == [5, 4] and plan.limited == 8


def test_max_nodes_keeps_the_nearest_not_the_first_found():
    """The cut comes after the nearest-first sort: node 2 (1 m away) is kept before node 1 (5 m),
    though a breadth-first search meets 1 first."""
    G = graph([(0, 1, 5.0), (0, 2, 1.0), (2, 3, 1.0)])
    assert ids(near(G, 0, max_nodes=2)) == [0, 2]
    assert ids(near(G, 0, order="metric", max_nodes=3)) == [0, 2, 3]


def test_radius_is_along_edges_not_straight_line():
    # node 2 sits 1 m from the start in a straight line but 20 m away along the edges
    G = graph([(0, 1, 10.0), (1, 2, 10.0)], positions={0: (0, 0, 0), 1: (5, 5, 0), 2: (1, 0, 0)})
    assert ids(near(G, 0, radius=15.0)) == [0, 1]


@pytest.mark.parametrize(
    "options, param, message",
    [
        ({"order": "bfs"}, "order", "`order` 'bfs' is not known; use 'hops' or 'metric'"),
        ({"max_nodes": 0}, "max_nodes", "`max_nodes` must be at least 1, got 0"),
        ({"max_hops": -1}, "max_hops", "`max_hops` must be 0 or more, got -1"),
        ({"radius": -1.0}, "radius", "`radius` must be a finite number of metres >= 0, got -1.0"),
        ({"radius": math.nan}, "radius", "`radius` must be a finite number of metres >= 0, got nan"),
    ],
)
def test_bad_options_name_the_parameter(options, param, message):
    err = raised(plan_near, graph([(0, 1, 1.0)]), 0, **options)
    assert (str(err), err.param) == (message, param)


def test_invalid_edge_distance_is_a_store_error():
    G = graph([(0, 1, 1.0), (1, 2, 1.0)])
    del G.edges[1, 2]["distance_m"]
    with pytest.raises(StoreError) as err:
        near(G, 0)
    assert str(err.value) == "edge 1-2 has no valid distance_m; rebuild the store (datagraph build)"
    G.edges[1, 2]["distance_m"] = -3.0
    with pytest.raises(StoreError) as err:
        shortest_path(G, 0, 2)
    assert str(err.value) == "edge 1-2 has distance_m=-3.0; rebuild the store (datagraph build)"


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 30),
    p=st.floats(0.0, 0.4),
    seed=st.integers(0, 10_000),
    order=st.sampled_from(["hops", "metric"]),
    data=st.data(),
)
def test_random_graphs_match_networkx(n, p, seed, order, data):
    G = nx.gnp_random_graph(n, p, seed=seed)
    for u, v in G.edges:
        G.edges[u, v]["distance_m"] = data.draw(st.sampled_from([0.5, 1.0, 2.5, 3.0, 3.1]))
    for v in G.nodes:
        G.nodes[v]["position"] = [float(v), 0.0, 0.0]
    start = data.draw(st.integers(0, n - 1))
    hops = nx.single_source_shortest_path_length(G, start)
    dist = nx.single_source_dijkstra_path_length(G, start, weight="distance_m")
    plan = plan_near(G, start, order=order)
    got = ids(plan.visits)
    assert sorted(got) == sorted(hops)  # every reachable node exactly once
    assert plan.unreachable == n - len(hops)
    assert got[0] == start
    for v in plan.visits:
        assert v.hop == hops[v.node]
        assert v.distance_m == pytest.approx(dist[v.node])
    if order == "hops":
        keys = [(hops[x], round(dist[x], 6), x) for x in got]
    else:
        keys = [(round(dist[x], 6), hops[x], x) for x in got]
    assert keys == sorted(keys)
    if order == "hops":  # BFS levels exactly as networkx finds them
        levels = [sorted(x for x in got if hops[x] == h) for h in range(max(hops.values()) + 1)]
        assert levels == [sorted(layer) for layer in nx.bfs_layers(G, [start])]


# --- ids, nearest node ------------------------------------------------------------------------------


def test_format_ids():
    assert format_ids([3, 0, 1, 2, 5, 7, 8]) == "0-3, 5, 7-8"
    assert format_ids([]) == "none"
    assert format_ids([4]) == "4"
    assert "more ranges" in format_ids(range(0, 100, 2))


def test_check_node_unknown_id_names_existing_ids_and_nearest():
    G = nx.Graph()
    G.add_nodes_from([*range(0, 13), 15, *range(20, 31)])
    err = raised(check_node, G, 17, param="source")
    assert (
        str(err) == "node 17 does not exist; the graph has 25 nodes with ids 0-12, 15, 20-30 (nearest ids: 15, 20, 21)"
    )
    assert err.param == "source"
    assert check_node(G, 15) == 15 and check_node(G, " 20 ") == 20 and check_node(G, 3.0) == 3
    assert check_node(G, np.int64(4)) == 4 and type(check_node(G, np.int64(4))) is int
    for bad in ("abc", 2.5, True, None, math.inf):
        err = raised(check_node, G, bad)
        assert str(err) == f"node id {bad!r} is not an integer; give a node id such as 0" and err.param == "node"
    err = raised(check_node, nx.Graph(), 0)
    assert str(err) == "node 0 does not exist: the graph has no nodes; rebuild the store from a log with more data"


def test_nearest_node_xy_and_xyz():
    G = graph([(0, 1, 1.0), (1, 2, 1.0)], positions={0: (0, 0, 0), 1: (3, 0, 5), 2: (3, 0.5, 0)})
    assert nearest_node(G, (3.0, 0.0)) == (1, 0.0)  # xy only: z ignored
    node, d = nearest_node(G, (3.0, 0.0, 0.0))  # with z, node 2 is nearer
    assert node == 2 and d == pytest.approx(0.5)
    G2 = graph([(4, 3, 1.0)], positions={4: (1, 0, 0), 3: (-1, 0, 0)})
    assert nearest_node(G2, (0.0, 0.0)) == (3, 1.0)  # tie -> lower id
    err = raised(nearest_node, G, (1.0,))
    assert str(err) == "a position needs 2 or 3 finite coordinates (x,y[,z]), got [1.0]" and err.param == "near"
    err = raised(nearest_node, G, (1.0, math.nan))
    assert str(err) == "a position needs 2 or 3 finite coordinates (x,y[,z]), got [1.0, nan]"
    err = raised(nearest_node, nx.Graph(), (0.0, 0.0))
    assert str(err) == "the graph has no nodes with a position; rebuild the store (datagraph build)"


# --- paths ------------------------------------------------------------------------------------------


def test_check_path_with_revisit_accumulates_distance():
    G = graph([(0, 1, 3.0), (1, 2, 2.0), (2, 3, 1.0)])
    visits = check_path(G, [0, 1, 2, 1, 0], route=None)
    assert ids(visits) == [0, 1, 2, 1, 0]
    assert [v.step for v in visits] == [0, 1, 2, 3, 4]
    assert [v.distance_m for v in visits] == [0.0, 3.0, 5.0, 7.0, 10.0]
    assert all(v.route is None for v in visits)
    assert check_path(G, [2]) == [Visit(2, 0, 0.0, (2.0, 0.0, 0.0), step=0)]


def test_check_path_errors_name_the_pair_and_neighbours():
    G = graph([(0, 1, 1.0), (1, 2, 1.0), (1, 5, 1.0), (2, 3, 1.0)])
    err = raised(check_path, G, [0, 1, 3])
    assert str(err) == (
        "nodes 1 and 3 (steps 1-2) are not neighbours; neighbours of 1: 0, 2, 5; "
        "fix the path or give only its ends to route between them"
    )
    assert err.param == "path"
    err = raised(check_path, G, [0, 1, 1, 2])
    assert str(err) == "the path repeats node 1 at steps 1 and 2; list each place once per stay"
    assert err.param == "path"
    err = raised(check_path, G, [])
    assert (str(err), err.param) == ("the path is empty; give at least one node id", "path")
    err = raised(check_path, G, [0, 1, 9])
    assert str(err) == "node 9 does not exist; the graph has 5 nodes with ids 0-3, 5 (nearest ids: 5, 3, 2)"
    assert err.param == "path"


def test_shortest_path_by_distance():
    G = graph([(0, 1, 1.0), (1, 2, 1.0), (0, 2, 5.0), (2, 3, 1.0)])
    assert shortest_path(G, 0, 3) == [0, 1, 2, 3]
    assert shortest_path(G, 0, 3) == nx.dijkstra_path(G, 0, 3, weight="distance_m")
    assert shortest_path(G, 2, 2) == [2]


def test_shortest_path_across_components_names_both_parts():
    G = graph([(0, 1, 1.0), (1, 2, 1.0), (7, 8, 1.0)])
    err = raised(shortest_path, G, 0, 8)
    assert str(err) == (
        "no route joins nodes 0 and 8: they are in different parts of the graph "
        "(0 is in a part of 3 nodes (0-2); 8 is in a part of 2 nodes (7-8)); pick ends in the same part"
    )
    err = raised(k_routes, G, 8, 2, 3)
    assert str(err) == (
        "no route joins nodes 8 and 2: they are in different parts of the graph "
        "(8 is in a part of 2 nodes (7-8); 2 is in a part of 3 nodes (0-2)); pick ends in the same part"
    )
    assert raised(shortest_path, G, 0, 99).param == "target" and raised(k_routes, G, 99, 0, 2).param == "source"


def two_route_graph() -> nx.Graph:
    # route A 0-1-2-5 (3 + 3 + 3 = 9 m) and route B 0-3-4-5 (4 + 4 + 4 = 12 m)
    return graph([(0, 1, 3.0), (1, 2, 3.0), (2, 5, 3.0), (0, 3, 4.0), (3, 4, 4.0), (4, 5, 4.0)])


def test_k_routes_two_known_routes():
    G = two_route_graph()
    routes = k_routes(G, 0, 5, 3)
    assert routes == [[0, 1, 2, 5], [0, 3, 4, 5]]
    assert routes.exhausted and routes.requested == 3
    assert routes.lengths_m == [9.0, 12.0]
    one = k_routes(G, 0, 5, 1)
    assert one == [[0, 1, 2, 5]] and not one.exhausted
    two = k_routes(G, 0, 5, 2)
    assert not two.exhausted
    assert route_length(G, [0, 3, 4, 5]) == 12.0
    err = raised(k_routes, G, 0, 5, 0)
    assert (str(err), err.param) == ("the number of routes must be at least 1, got 0", "routes")


def test_k_routes_on_grid_match_networkx_and_are_distinct():
    G = grid(4, 3)
    routes = k_routes(G, 0, 11, 5)
    assert len(routes) == 5 and not routes.exhausted
    assert len({tuple(r) for r in routes}) == 5
    assert routes.lengths_m == sorted(routes.lengths_m)
    assert routes.lengths_m[0] == route_length(G, nx.dijkstra_path(G, 0, 11, weight="distance_m")) == 15.0
    assert all(G.has_edge(u, v) for r in routes for u, v in zip(r, r[1:]))


def test_route_visits_tag_each_route():
    G = two_route_graph()
    visits = route_visits(G, k_routes(G, 0, 5, 2))
    assert [(v.route, v.step, v.node) for v in visits] == [
        (0, 0, 0),
        (0, 1, 1),
        (0, 2, 2),
        (0, 3, 5),
        (1, 0, 0),
        (1, 1, 3),
        (1, 2, 4),
        (1, 3, 5),
    ]
    assert visits[-1].distance_m == 12.0
