"""Headless renders: node views show points where they are, map markers land at world_to_pixel."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from datagraph_cli.ask.answers import Found
from datagraph_cli.render.map import render_map
from datagraph_cli.render.png import png_bytes
from datagraph_cli.render.style import (
    ANSWER_COLOURS,
    DETECTION_COLOUR,
    EDGE_COLOUR,
    FLOOR_GREY,
    LUT,
    MARKER_FILL,
    ROUTE_COLOURS,
    TRAJECTORY,
    height_colours,
    splat,
)
from datagraph_cli.render.views import render_node_views, top_view_pixel

FLOOR = -0.5


def plane(rng, x0, x1, y0, y1, z, step=0.05):
    xs, ys = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    p = np.c_[xs.ravel(), ys.ravel(), np.full(xs.size, z)]
    return p + rng.normal(0, 0.005, p.shape)


def column(rng, cx, cy, half, z0, z1, step=0.05):
    """Points on the four sides of a vertical square column."""
    out = []
    for zz in np.arange(z0, z1, step):
        for t in np.arange(-half, half, step):
            out += [[cx + t, cy - half, zz], [cx + t, cy + half, zz], [cx - half, cy + t, zz], [cx + half, cy + t, zz]]
    return np.array(out) + rng.normal(0, 0.005, (len(out), 3))


@pytest.fixture(scope="module")
def scene():
    """A 6 x 6 m room with a ceiling at 2.6 m and a 1.0 m high column at (2, 0)."""
    rng = np.random.default_rng(0)
    return np.concatenate(
        [
            plane(rng, -3, 3, -3, 3, FLOOR),
            plane(rng, -3, 3, -3, 3, FLOOR + 2.6),
            column(rng, 2.0, 0.0, 0.2, FLOOR, FLOOR + 1.0),
        ]
    )


def pixel(img, xy):
    u, v = top_view_pixel(img, xy)
    return np.asarray(img)[int(round(v)), int(round(u))]


@pytest.mark.parametrize("size", [512, 256])
def test_node_views_sizes(scene, size):
    views = dict(render_node_views(scene, (0, 0, 0), (0, 0, 0, 1), size=size))
    assert set(views) >= {"top", "oblique"}
    for img in views.values():
        assert isinstance(img, Image.Image) and img.size == (size, size) and img.mode == "RGB"


def test_top_view_shows_the_object_where_it_is_and_removes_the_ceiling(scene):
    top = dict(render_node_views(scene, (0, 0, 0), (0, 0, 0, 1)))["top"]
    # The column's top edge (1.0 m above the floor) is drawn in its height colour at its place ...
    edge = pixel(top, (2.0, 0.2))
    assert np.abs(edge.astype(int) - height_colours(np.array([0.975]))[0].astype(int)).max() <= 40
    # ... the mirrored place is floor: faded grey, not hidden by the (removed) ceiling.
    assert tuple(pixel(top, (-2.0, 0.2))) == FLOOR_GREY
    assert tuple(pixel(top, (1.0, -1.5))) == FLOOR_GREY


def test_top_view_marks_the_node_position(scene):
    top = dict(render_node_views(scene, (0.5, -1.0, 0), (0, 0, 0, 1)))["top"]
    assert tuple(pixel(top, (0.5, -1.0))) == (255, 0, 255)


def test_oblique_view_has_content(scene):
    views = dict(render_node_views(scene, (0, 0, 0), (0, 0, np.sin(0.4), np.cos(0.4))))
    ob = np.asarray(views["oblique"])
    not_white = (ob < 250).any(axis=2).mean()
    assert not_white > 0.3
    # The ceiling is removed, so the floor's grey (depth-shaded) dominates, not the ceiling's red.
    red = (ob[..., 0] > 200) & (ob[..., 1] < 80) & (ob[..., 2] < 80)
    assert red.mean() < 0.05


def test_empty_cloud_still_renders():
    views = render_node_views(np.zeros((0, 3)), (0, 0, 0), (0, 0, 0, 1), size=128)
    assert [n for n, _ in views] == ["top", "oblique"]


def test_png_bytes_round_trip(scene):
    top = render_node_views(scene, (0, 0, 0), (0, 0, 0, 1), size=128)[0][1]
    data = png_bytes(top)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    back = Image.open(io.BytesIO(data))
    back.load()  # decodes every chunk: a wrong length or CRC raises here
    assert back.size == (128, 128) and back.mode == "RGB" and back.tobytes() == top.tobytes()


@pytest.mark.parametrize("per_point", [False, True])
def test_splat_paints_squares_in_order(per_point):
    # The splats are drawn by dilating a canvas of point centres: the same picture as painting each
    # point's (2r+1)^2 square in order, the later point winning, squares clipped at the border.
    rng = np.random.default_rng(11)
    n, H, W = 400, 37, 53
    px, py = rng.integers(-5, W + 5, n), rng.integers(-5, H + 5, n)
    radius = rng.integers(0, 4, n) if per_point else 2
    colours = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    got = np.full((H, W, 3), 255, dtype=np.uint8)
    splat(got, px, py, colours, radius)
    want = np.full((H, W, 3), 255, dtype=np.uint8)
    for k in range(n):
        r = int(radius[k]) if per_point else radius
        y0, y1, x0, x1 = max(py[k] - r, 0), min(py[k] + r + 1, H), max(px[k] - r, 0), min(px[k] + r + 1, W)
        if y0 < y1 and x0 < x1:
            want[y0:y1, x0:x1] = colours[k]
    assert np.array_equal(got, want)


@pytest.mark.parametrize("mode", ["L", "RGB", "RGBA", "P", "I;16"])
def test_png_bytes_keeps_every_pixel(mode):
    # L/RGB/RGBA are written by png_bytes itself (unfiltered rows, zlib); other modes go through Pillow.
    rng = np.random.default_rng(3)
    bands = {"L": 1, "RGB": 3, "RGBA": 4, "P": 1}.get(mode)
    if bands is None:
        img = Image.fromarray(rng.integers(0, 65535, size=(37, 53), dtype=np.uint16))  # I;16
    else:
        arr = rng.integers(0, 256, size=(37, 53, bands), dtype=np.uint8).squeeze()
        img = Image.fromarray(arr, mode="L" if mode == "P" else mode)
        if mode == "P":
            img = img.convert("P")
    back = Image.open(io.BytesIO(png_bytes(img)))
    back.load()
    assert back.mode == img.mode and back.size == (53, 37) and back.tobytes() == img.tobytes()


# --------------------------------------------------------------------------------------------------
# Map


def small_graph(n=6, spacing=3.0):
    rng = np.random.default_rng(1)
    nodes = []
    for i in range(n):
        x = i * spacing
        pts = np.concatenate(
            [
                plane(rng, x - 1.5, x + 1.5, -1.0, 1.0, FLOOR, 0.1),
                column(rng, x + 0.8, 0.7, 0.1, FLOOR, FLOOR + 0.6, 0.1),
            ]
        )
        nodes.append({"id": i, "position": [x, 0.0, 0.0], "points": pts})
    edges = [(i, i + 1, "traversed") for i in range(n - 1)] + [(0, 2, "proximity")]
    traj = np.c_[np.linspace(0, (n - 1) * spacing, 50), np.zeros(50), np.zeros(50)]
    return nodes, edges, traj


def test_map_markers_at_world_to_pixel():
    nodes, edges, traj = small_graph()
    img, T = render_map(nodes, edges, traj, answers={3: "found", 4: "not_found"}, start=0, size=800)
    arr = np.asarray(img)
    assert max(img.size) == 800
    for n in nodes:
        u, v = T.world_to_pixel(n["position"][:2])
        colour = tuple(arr[int(round(v)), int(round(u))])
        want = {3: ANSWER_COLOURS["found"], 4: ANSWER_COLOURS["not_found"]}.get(n["id"], MARKER_FILL)
        assert colour == want, (n["id"], colour)
    # Away from the nodes no marker colour is drawn.
    u, v = T.world_to_pixel((1.5, 0.9))
    assert tuple(arr[int(round(v)), int(round(u))]) not in {MARKER_FILL, *ANSWER_COLOURS.values()}


def test_map_without_answers_uses_the_plain_marker():
    nodes, edges, traj = small_graph()
    img, T = render_map(nodes, edges, traj, size=800)
    u, v = T.world_to_pixel(nodes[3]["position"][:2])
    assert tuple(np.asarray(img)[int(round(v)), int(round(u))]) == MARKER_FILL


def _edge_fraction(arr, T, a, b):
    hits = 0
    ts = np.linspace(0.3, 0.7, 60)
    for t in ts:
        u, v = T.world_to_pixel(np.asarray(a) + t * (np.asarray(b) - np.asarray(a)))
        hits += tuple(arr[int(round(v)), int(round(u))]) == EDGE_COLOUR
    return hits / len(ts)


def test_map_edges_solid_and_dashed():
    rng = np.random.default_rng(2)
    nodes = [
        {"id": i, "position": p, "points": plane(rng, -1, 7, -1, 5, FLOOR, 0.2)[:0]}
        for i, p in enumerate([[0, 0, 0], [6, 0, 0], [0, 4, 0], [6, 4, 0]])
    ]
    edges = [(0, 1, "traversed"), (2, 3, "proximity")]
    img, T = render_map(nodes, edges, np.zeros((0, 3)), size=600)
    arr = np.asarray(img)
    assert _edge_fraction(arr, T, [0, 0], [6, 0]) >= 0.9
    assert 0.25 <= _edge_fraction(arr, T, [0, 4], [6, 4]) <= 0.75


def test_map_route_is_highlighted():
    nodes, edges, traj = small_graph()
    img, T = render_map(nodes, edges, traj, routes=[[0, 1, 2]], size=800)
    u, v = T.world_to_pixel((1.5, 0.0))  # between nodes 0 and 1
    assert tuple(np.asarray(img)[int(round(v)), int(round(u))]) == (255, 0, 200)


def test_map_of_many_nodes_keeps_markers_small():
    rng = np.random.default_rng(3)
    nodes = [
        {
            "id": i,
            "position": [3.0 * (i % 20), 3.0 * (i // 20), 0.0],
            "points": plane(rng, 0, 1, 0, 1, FLOOR, 0.25) + [3.0 * (i % 20), 3.0 * (i // 20), 0],
        }
        for i in range(200)
    ]
    img, T = render_map(nodes, [], np.zeros((0, 3)), answers={57: "found"}, size=1600)
    arr = np.asarray(img)
    u, v = T.world_to_pixel(nodes[57]["position"][:2])
    assert tuple(arr[int(round(v)), int(round(u))]) == ANSWER_COLOURS["found"]
    # Markers shrink with density: 1.5 m beside a node (half the spacing) is not covered by a marker.
    u, v = T.world_to_pixel((3.0 * 5 + 1.5, 3.0 * 5))
    assert tuple(arr[int(round(v)), int(round(u))]) not in {MARKER_FILL, *ANSWER_COLOURS.values()}


# The key under the map: its pixels are those below the plot (T.height).


def key_region(img, T):
    return np.asarray(img)[T.height + 1 :]


def has_colour(region, colour):
    return bool((region == np.array(colour, np.uint8)).all(axis=-1).any())


def runs(mask_row):
    """(start, length) of each run of True in a 1-D mask."""
    padded = np.r_[False, mask_row, False].astype(np.int8)
    d = np.diff(padded)
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return list(zip(starts, ends - starts))


def test_map_key_has_the_height_colour_bar_of_the_points():
    nodes, edges, traj = small_graph()
    img, T = render_map(nodes, edges, traj, size=800)
    key = key_region(img, T)
    assert has_colour(key, FLOOR_GREY)  # the floor's swatch
    # One row of the key runs through the whole colour scale, low to high, left to right: the same
    # colours the points get for their heights.
    index = {tuple(c): k for k, c in enumerate(LUT)}
    best: list[int] = []
    for row in key:
        hits = [index[tuple(p)] for p in row if tuple(p) in index]
        if len(hits) > len(best):
            best = hits
    assert len(best) >= 100
    assert best == sorted(best)
    assert best[0] <= 0.05 * len(LUT) and best[-1] >= 0.95 * len(LUT)


def test_map_key_shows_both_edge_styles_and_the_trajectory():
    nodes, edges, traj = small_graph()
    img, T = render_map(nodes, edges, traj, size=800)
    key = key_region(img, T)
    assert has_colour(key, TRAJECTORY)
    edge = (key == np.array(EDGE_COLOUR, np.uint8)).all(axis=-1)
    row_runs = [runs(row) for row in edge]
    assert any(len(r) == 1 and r[0][1] >= 25 for r in row_runs)  # traversed: one solid stroke
    assert any(len(r) >= 3 and all(n <= 8 for _, n in r) for r in row_runs)  # proximity: dashes


def test_map_key_names_every_answer_colour_only_with_answers():
    nodes, edges, traj = small_graph()
    img, T = render_map(nodes, edges, traj, answers={3: "found", 4: "not_found"}, start=0, size=800)
    key = key_region(img, T)
    for colour in [*ANSWER_COLOURS.values(), MARKER_FILL]:
        assert has_colour(key, colour), colour
    img, T = render_map(nodes, edges, traj, size=800)
    key = key_region(img, T)
    assert has_colour(key, MARKER_FILL)
    assert not any(has_colour(key, c) for c in ANSWER_COLOURS.values())


@pytest.mark.parametrize("n_routes", [0, 1, 3])
def test_map_key_has_one_entry_per_route_colour(n_routes):
    nodes, edges, traj = small_graph()
    routes = [[0, 1, 2, 3], [0, 2, 3], [0, 2, 3, 4, 5]][:n_routes]
    img, T = render_map(nodes, edges, traj, routes=routes, answers={2: "found"} if routes else None, size=800)
    key = key_region(img, T)
    for k, colour in enumerate(ROUTE_COLOURS):
        assert has_colour(key, colour) == (k < n_routes), k
    # Route k's entry is the k-th row of the routes block: each colour on its own row, in order.
    rows = [np.flatnonzero((key == np.array(c, np.uint8)).all(axis=-1).any(axis=1)) for c in ROUTE_COLOURS[:n_routes]]
    for upper, lower in zip(rows, rows[1:]):
        assert upper.max() < lower.min()


def test_map_key_text_grows_with_the_map():
    nodes, edges, traj = small_graph()
    small, Ts = render_map(nodes, edges, traj, answers={3: "found"}, start=0, size=800)
    big, Tb = render_map(nodes, edges, traj, answers={3: "found"}, start=0, size=1600)
    assert big.height - Tb.height >= 1.6 * (small.height - Ts.height)


@pytest.mark.parametrize("along", ["x", "y"])
def test_map_and_key_fit_the_size(along):
    nodes, edges, traj = small_graph()
    if along == "y":  # a tall map
        nodes = [{**n, "position": n["position"][::-1], "points": n["points"][:, [1, 0, 2]]} for n in nodes]
        traj = traj[:, [1, 0, 2]]
    img, T = render_map(nodes, edges, traj, answers={3: "found"}, start=0, routes=[[0, 1, 2]], size=900)
    assert max(img.size) == 900
    arr = np.asarray(img)
    # The key goes below a wide map and beside a tall one, whole: every colour it shows is there.
    key = arr[T.height + 1 :] if along == "x" else arr[:, T.width + 1 :]
    assert (img.height > T.height) if along == "x" else (img.width > T.width)
    for colour in [*ANSWER_COLOURS.values(), FLOOR_GREY, TRAJECTORY, EDGE_COLOUR, ROUTE_COLOURS[0]]:
        assert has_colour(key, colour), colour
    assert len({tuple(c) for c in key.reshape(-1, 3)} & {tuple(c) for c in LUT}) >= 100  # the colour bar


def test_map_draws_each_place_from_its_nearest_node():
    # Node 0 saw a 1 m box at x = 4 from afar; node 1, at x = 4, sees only floor there (its own view of
    # the place). The place is drawn as node 1 sees it: floor grey, not the far node's box.
    rng = np.random.default_rng(5)
    far_view = np.concatenate(
        [plane(rng, -1.5, 1.5, -1.0, 1.0, FLOOR, 0.1), column(rng, 4.0, 0.0, 0.3, FLOOR, FLOOR + 1.0, 0.05)]
    )
    near_view = plane(rng, 2.5, 5.5, -1.0, 1.0, FLOOR, 0.1)
    nodes = [
        {"id": 0, "position": [0.0, 0.0, 0.0], "points": far_view},
        {"id": 1, "position": [4.0, 0.0, 0.0], "points": near_view},
    ]
    img, T = render_map(nodes, [(0, 1, "traversed")], np.zeros((0, 3)), size=800)
    arr = np.asarray(img)
    (u0, v0), (u1, v1) = T.world_to_pixel((3.75, 0.35)), T.world_to_pixel((4.25, 0.25))
    strip = arr[int(v0) : int(v1) + 1, int(u0) : int(u1) + 1].reshape(-1, 3)  # along the box's north side
    drawn = {tuple(c) for c in strip} - {FLOOR_GREY, (255, 255, 255)}
    assert (strip == FLOOR_GREY).all(axis=1).any() and not drawn, drawn


def test_map_draws_each_thing_found_as_a_marker():
    nodes, edges, traj = small_graph()
    found = [Found("gas cylinder", 6.0 + 0.35 * k, 0.5, (2,)) for k in range(3)] + [Found("person", 12.0, -0.5, (4,))]
    img, T = render_map(nodes, edges, traj, answers={2: "found"}, found=found, size=800)
    arr = np.asarray(img)
    for f in found:
        u, v = T.world_to_pixel((f.x, f.y))
        assert tuple(arr[int(round(v)), int(round(u))]) == DETECTION_COLOUR, f
    plain, _ = render_map(nodes, edges, traj, answers={2: "found"}, size=800)
    u, v = T.world_to_pixel((12.0, -0.5))
    assert tuple(np.asarray(plain)[int(round(v)), int(round(u))]) != DETECTION_COLOUR


def test_a_degraded_node_is_crossed_out_on_the_map_and_named_in_the_key():
    nodes, edges, traj = small_graph()
    plain, _ = render_map(nodes, edges, traj, size=800)
    nodes[2]["degraded"] = True
    img, T = render_map(nodes, edges, traj, size=800)
    arr = np.asarray(img)
    u, v = T.world_to_pixel(nodes[2]["position"][:2])
    assert tuple(arr[int(round(v)), int(round(u))]) == (0, 0, 0)  # the cross's centre, over the marker
    u, v = T.world_to_pixel(nodes[3]["position"][:2])
    assert tuple(arr[int(round(v)), int(round(u))]) == MARKER_FILL  # the others as they were
    # the key has one more row: "degraded odometry", with the crossed marker
    key, key_plain = key_region(img, T), key_region(plain, T)
    dark = lambda k: int(((k == 0).all(axis=-1)).sum())  # noqa: E731
    assert dark(key) > dark(key_plain)
