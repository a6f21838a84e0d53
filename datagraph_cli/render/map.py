"""The top-down map of a store: every node's points (subsampled), the trajectory, edges, node markers
coloured by a query's answers, the start node and highlighted routes, with the key below (``legend``:
scale, height colours, line styles, answer colours, which colour is which route). ``MapTransform``
maps world x/y to the map's pixels. ``render_node_sheet`` puts one node's views side by side, as the
LMM gets them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image, ImageDraw
from scipy.spatial import cKDTree

from datagraph_cli.geometry.floor import FLOOR_BAND
from datagraph_cli.render.legend import (
    colour_bar_block,
    cross,
    degraded_symbol,
    diamond,
    diamond_symbol,
    disc_symbol,
    item_block,
    key_font_size,
    lay_out,
    line_symbol,
    ring_symbol,
    row_height,
    scale_block,
)
from datagraph_cli.render.style import (
    ANSWER_COLOURS,
    BACKGROUND,
    DETECTION_COLOUR,
    EDGE_COLOUR,
    FLOOR_GREY,
    MARKER_FILL,
    MARKER_OUTLINE,
    ROUTE_COLOURS,
    TEXT,
    TRAJECTORY,
    dashed_line,
    height_colours,
    load_font,
    north_arrow,
    splat,
)
from datagraph_cli.render.views import heights_above_floor, render_node_views

if TYPE_CHECKING:
    from datagraph_cli.ask.answers import Answers
    from datagraph_cli.graph.store import Store

ANSWER_LABELS = {"found": "found", "not_found": "not found", "unknown": "unknown", "error": "error"}


@dataclass(frozen=True, slots=True)
class MapTransform:
    """World (odometry x, y in m) to map pixels.

    px = (x - x0) * scale + margin, py = height - ((y - y0) * scale + margin); ``height`` is the plot's
    height (the key is below it or, for a tall plot, beside it: the plot is the image's top left).
    North (+y) is up.
    """

    x0: float
    y0: float
    scale: float  # px per metre
    margin: float
    width: int
    height: int

    def world_to_pixel(self, xy: Sequence[float] | np.ndarray) -> tuple[float, float]:
        x, y = float(xy[0]), float(xy[1])
        return ((x - self.x0) * self.scale + self.margin, self.height - ((y - self.y0) * self.scale + self.margin))


def _marker_size(node_xy: np.ndarray, scale: float) -> tuple[int, bool, int]:
    """(marker radius, label every node, line width): markers shrink where nodes are dense."""
    if len(node_xy) > 1:
        nearest, _ = cKDTree(node_xy).query(node_xy, k=2)  # each node's nearest other node
        spacing_px = float(np.median(nearest[:, 1])) * scale
    else:
        spacing_px = 60.0
    r = int(np.clip(spacing_px / 3.0, 3, 11))
    return r, spacing_px >= 22, 1 if r <= 4 else 2


def _point_count(node: dict) -> int:
    """How many points a node has: its ``count`` when its points are loaded on demand."""
    pts = node.get("points")
    if callable(pts):
        count = node.get("count")
        return int(count) if isinstance(count, int) and count > 0 else 1
    return len(pts) if pts is not None else 0


def _route_widths(n: int, r: int) -> list[int]:
    """Line widths of ``n`` routes, the first widest: a later route drawn over an earlier one leaves
    the earlier one's colour showing on both sides where they share edges."""
    return [max(3, r) + 6 * (n - 1 - k) for k in range(n)]


def _route_label(k: int, route: Sequence, answers: dict) -> str:
    """``route K: its nodes, its verdict`` (as the routes table: found where a node said yes, not
    found when every node said no, else unknown)."""
    ids = [str(i) for i in route]
    nodes = "-".join(ids) if len(ids) <= 8 else f"{'-'.join(ids[:3])}-...-{'-'.join(ids[-2:])} ({len(ids)} nodes)"
    found = list(dict.fromkeys(str(i) for i in route if answers.get(i) == "found"))
    if found:
        verdict = "found at " + ", ".join(found)
    elif route and all(answers.get(i) == "not_found" for i in route):
        verdict = "not found"
    else:
        verdict = "unknown"
    return f"route {k}: {nodes}, {verdict}"


def _key_blocks(
    *,
    scale: float,
    plot_width: int,
    r: int,
    lw: int,
    answers: dict,
    start: Any,
    routes: Sequence,
    found: Sequence,
    font: Any,
    fs: int,
    degraded: bool = False,
) -> list[Image.Image]:
    """The key's blocks: the scale, the height colours, the lines, the nodes and (with routes) the routes,
    each symbol drawn as the map draws it."""
    rm = max(4, min(r + 1, fs // 2))  # a marker in the key: as on the map, not smaller than the text
    lines = [
        (line_symbol(TRAJECTORY, max(1, lw)), "trajectory"),
        (line_symbol(EDGE_COLOUR, lw + 1), "edge, traversed"),
        (line_symbol(EDGE_COLOUR, lw, dashed=True), "edge, proximity"),
    ]
    if answers:
        nodes = [(disc_symbol(c, rm, MARKER_OUTLINE, lw), ANSWER_LABELS[k]) for k, c in ANSWER_COLOURS.items()]
        nodes.append((disc_symbol(MARKER_FILL, rm, MARKER_OUTLINE, lw), "not asked"))
    else:
        nodes = [(disc_symbol(MARKER_FILL, rm, MARKER_OUTLINE, lw), "node")]
    if start is not None:
        nodes.append((ring_symbol(min(rm + 5, row_height(fs) // 2 - 1), 3), "start"))
    if found:
        nodes.append((diamond_symbol(DETECTION_COLOUR, rm), f"found here ({len(found)}, merged)"))
    if degraded:
        nodes.append((degraded_symbol(MARKER_FILL, rm, MARKER_OUTLINE, lw), "degraded odometry"))
    blocks = [
        scale_block(scale, plot_width, font, fs),
        colour_bar_block(font, fs),
        item_block("lines", lines, font, fs),
        item_block("answers" if answers else "nodes", nodes, font, fs),
    ]
    if routes:
        widths = _route_widths(len(routes), r)
        items = [
            (line_symbol(ROUTE_COLOURS[k % len(ROUTE_COLOURS)], min(widths[k], fs)), _route_label(k, rt, answers))
            for k, rt in enumerate(routes)
        ]
        blocks.append(item_block("routes" if len(routes) > 1 else "route", items, font, fs))
    return blocks


def render_map(
    nodes: Sequence[dict],
    edges: Iterable[tuple],
    trajectory,
    *,
    answers: dict | None = None,
    start=None,
    routes: Sequence[Sequence] | None = None,
    found: Sequence[Any] | None = None,
    size: int = 1600,
    max_points: int = 1_500_000,
) -> tuple[Image.Image, MapTransform]:
    """Top-down map of the datagraph with its key, ``size`` px on the long side; ``found``: things the
    answers found (``label``, ``x``, ``y``: ``ask.answers.Found``), drawn as labelled markers; a node
    with ``degraded`` true is crossed out (built where the odometry was degraded). Returns (image,
    MapTransform of the plot, which is the image's top left)."""
    answers = answers or {}
    routes = routes or []
    found = found or []
    traj = (
        np.asarray(trajectory, float).reshape(-1, 3) if trajectory is not None and len(trajectory) else np.zeros((0, 3))
    )
    pos = {n["id"]: np.asarray(n["position"], float).ravel()[:3] for n in nodes}
    degraded = {n["id"] for n in nodes if n.get("degraded")}
    if start not in pos:
        start = None

    # Subsample every node's points to the budget; heights relative to each node's own floor. Snapshots
    # overlap, and a node's floor fits its own surroundings, not a room two nodes away: each place is
    # drawn from the node nearest to it (in the horizontal plane), as the analyst gives objects to the
    # node that owns their place. A node's ``points`` may be a function that loads them: clouds are
    # then loaded one at a time and only their subsample kept (memory bounded by ``max_points``);
    # ``count`` is then the number of points the node has (graph.json's), else len(points).
    counts = [_point_count(n) for n in nodes]
    total = sum(counts)
    step = max(1, int(np.ceil(total / max_points)))
    ids = list(pos)
    index = {nid: k for k, nid in enumerate(ids)}
    owners = cKDTree(np.array([pos[i][:2] for i in ids]).reshape(-1, 2)) if ids else None
    xy_parts, h_parts = [], []
    for n, count in zip(nodes, counts):
        pts = n.get("points")
        if callable(pts):
            pts = pts()
        if pts is None or len(pts) == 0 or owners is None:
            continue
        # A cloud larger than it was counted is thinned to its counted share of the budget.
        pts = np.asarray(pts, float)[:: max(step, int(np.ceil(len(pts) * step / max(count, 1))))]
        h, floor, ceiling = heights_above_floor(pts, pos[n["id"]])
        cut = (ceiling - floor - 0.2) if ceiling is not None else 2.3
        _, nearest = owners.query(pts[:, :2])
        keep = (h <= cut) & (nearest == index[n["id"]])
        xy_parts.append(pts[keep, :2])
        h_parts.append(h[keep])
    xy = np.concatenate(xy_parts) if xy_parts else np.zeros((0, 2))
    hh = np.concatenate(h_parts) if h_parts else np.zeros(0)

    anchors = [xy] + [traj[:, :2]] + [np.array([p[:2] for p in pos.values()]).reshape(-1, 2)]
    allxy = np.concatenate([a for a in anchors if len(a)]) if any(len(a) for a in anchors) else np.zeros((1, 2))
    lo = np.percentile(allxy, 0.1, axis=0) if len(xy) > 1000 else allxy.min(axis=0)
    hi = np.percentile(allxy, 99.9, axis=0) if len(xy) > 1000 else allxy.max(axis=0)
    node_xy = np.array([p[:2] for p in pos.values()]).reshape(-1, 2)
    if len(node_xy):
        lo, hi = np.minimum(lo, node_xy.min(0)), np.maximum(hi, node_xy.max(0))
    span = np.maximum(hi - lo, 1.0)
    margin = 40.0

    # The plot and its key share the long side: the key goes below a wide plot and beside a tall one.
    # Below, its height depends on the plot's width (its blocks wrap to the next row where the plot is
    # narrow), so fit again until it settles.
    fs = key_font_size(size)
    key_font = load_font(fs)
    beside = bool(span[1] > span[0])
    room = 0  # what the key takes of the long side
    for _ in range(4):
        scale = min(
            (size - (room if beside else 0) - 2 * margin) / float(span[0]),
            (size - (0 if beside else room) - 2 * margin) / float(span[1]),
        )
        W = max(int(round(span[0] * scale + 2 * margin)), 200)
        H = max(int(round(span[1] * scale + 2 * margin)), 200)
        r, label_all, lw = _marker_size(node_xy, scale)
        blocks = _key_blocks(
            scale=scale,
            plot_width=W,
            r=r,
            lw=lw,
            answers=answers,
            start=start,
            routes=routes,
            found=found,
            font=key_font,
            fs=fs,
            degraded=bool(degraded),
        )
        key_w, key_h, at = lay_out(blocks, 0 if beside else W, fs)  # beside: one column
        if (key_w if beside else key_h) <= room:
            break
        room = key_w if beside else key_h
    T = MapTransform(x0=float(lo[0]), y0=float(lo[1]), scale=float(scale), margin=margin, width=W, height=H)

    # Points: floor faded, others by height (the highest point per pixel wins).
    img = np.full((H, W, 3), BACKGROUND, dtype=np.uint8)
    if len(xy):
        px = ((xy[:, 0] - T.x0) * scale + margin).astype(np.int64)
        py = (H - ((xy[:, 1] - T.y0) * scale + margin)).astype(np.int64)
        ok = (px >= 0) & (px < W) & (py >= 0) & (py < H)
        px, py, h = px[ok], py[ok], hh[ok]
        radius = int(np.clip(round(0.05 * scale / 2), 0, 2))
        on_floor = h < FLOOR_BAND
        grey = np.broadcast_to(np.array(FLOOR_GREY, np.uint8), (int(on_floor.sum()), 3))
        splat(img, px[on_floor], py[on_floor], grey, radius)
        order = np.flatnonzero(~on_floor)[np.argsort(h[~on_floor], kind="stable")]  # the highest point wins
        splat(img, px[order], py[order], height_colours(h[order]), radius)

    if beside:
        out = Image.new("RGB", (W + room, max(H, key_h)), BACKGROUND)
        key_at = (W, 0)
    else:
        out = Image.new("RGB", (max(W, key_w), H + room), BACKGROUND)
        key_at = (0, H)
    out.paste(Image.fromarray(img), (0, 0))
    draw = ImageDraw.Draw(out)
    draw.line([*key_at, W, H] if beside else [0, H, out.width, H], fill=(160, 160, 160))
    font = load_font(int(np.clip(r * 1.6, 10, max(16, fs))))

    # Trajectory, edges, routes.
    if len(traj) > 1:
        tp = [T.world_to_pixel(p) for p in traj[:, :2]]
        draw.line(tp, fill=TRAJECTORY, width=max(1, lw))
    for e in edges:
        u, v = e[0], e[1]
        kind = e[2] if len(e) > 2 else "traversed"
        if u not in pos or v not in pos:
            continue
        a, b = T.world_to_pixel(pos[u][:2]), T.world_to_pixel(pos[v][:2])
        if kind == "proximity":
            dashed_line(draw, a, b, EDGE_COLOUR, lw)
        else:
            draw.line([*a, *b], fill=EDGE_COLOUR, width=lw + 1)
    for k, (route, width) in enumerate(zip(routes, _route_widths(len(routes), r))):
        pts = [T.world_to_pixel(pos[i][:2]) for i in route if i in pos]
        if len(pts) > 1:
            draw.line(pts, fill=ROUTE_COLOURS[k % len(ROUTE_COLOURS)], width=width, joint="curve")

    # Node markers (answered ones drawn last so they stay on top), start ring, labels.
    answered = set(answers)
    for nid in sorted(pos, key=lambda i: (i in answered, str(i))):
        cx, cy = T.world_to_pixel(pos[nid][:2])
        fill = ANSWER_COLOURS.get(answers.get(nid, ""), MARKER_FILL)
        rr = r + 1 if nid in answered else r
        draw.ellipse([cx - rr, cy - rr, cx + rr, cy + rr], fill=fill, outline=MARKER_OUTLINE, width=lw)
        if nid in degraded:
            cross(draw, cx, cy, rr, lw)
    if start is not None:
        cx, cy = T.world_to_pixel(pos[start][:2])
        R0 = r + 5
        draw.ellipse([cx - R0, cy - R0, cx + R0, cy + R0], outline=(0, 0, 0), width=3)
        draw.text((cx + R0 + 2, cy - R0 - 12), "start", fill=TEXT, font=font)
    route_ends = {i for rt in routes for i in (list(rt[:1]) + list(rt[-1:]))}
    for nid in pos:
        if label_all or nid == start or answers.get(nid) == "found" or nid in route_ends:
            cx, cy = T.world_to_pixel(pos[nid][:2])
            draw.text(
                (cx + r + 1, cy + r - 2),
                str(nid),
                fill=TEXT,
                font=font,
                stroke_width=2,
                stroke_fill=(255, 255, 255),
            )

    # What the answers found: a marker at each (merged) object; one label for the markers of one label
    # that stand close together on the map ("3 x gas cylinder"), so a row of them stays readable.
    rd = max(4, r - 1)
    labels: list[list[Any]] = []  # [label, x, y, count]
    for f in found:
        fx, fy = T.world_to_pixel((f.x, f.y))
        diamond(draw, fx, fy, rd, DETECTION_COLOUR)
        near = next((g for g in labels if g[0] == f.label and math.dist(g[1:3], (fx, fy)) <= 6 * rd), None)
        if near is None:
            labels.append([f.label, fx, fy, 1])
        else:
            near[3] += 1
    for label, fx, fy, count in labels:
        text = label if len(label) <= 32 else label[:31] + "…"
        text = f"{count} x {text}" if count > 1 else text
        draw.text((fx + rd + 2, fy + rd), text, fill=TEXT, font=font, stroke_width=2, stroke_fill=(255, 255, 255))

    # The north arrow in the plot, the key below or beside it.
    north_arrow(draw, W, key_font, y=6)
    for block, (x, y) in zip(blocks, at):
        out.paste(block, (key_at[0] + x, key_at[1] + y))
    return out, T


def render_store_map(
    store: Store, *, answers: Answers | None = None, size: int = 1600
) -> tuple[Image.Image, MapTransform]:
    """The top-down map of a whole store, optionally coloured by a query's answers (``read_answers``)."""
    from datagraph_cli.io.trajectory import read_tum

    def loader(nid: int):
        def load() -> np.ndarray:
            try:
                return store.load_points(nid)[0]
            except Exception:  # an unreadable node is still drawn as a marker
                return np.zeros((0, 3))

        return load

    # Clouds are loaded one at a time as the map is drawn, never all at once.
    nodes = [
        {"id": nid, "position": rec.position, "points": loader(nid), "count": rec.points, "degraded": rec.degraded}
        for nid, rec in store.nodes.items()
    ]
    edges = [(e.source, e.target, e.kind) for e in store.data.edges]
    traj_file = store.root / "trajectory.tum"
    trajectory = read_tum(traj_file)[1][:, :3, 3] if traj_file.is_file() else None
    if answers is None:
        return render_map(nodes, edges, trajectory, size=size)
    return render_map(
        nodes,
        edges,
        trajectory,
        answers=answers.status or None,
        start=answers.start,
        routes=answers.routes or None,
        found=answers.found or None,
        size=size,
    )


def render_node_sheet(store: Store, node_id: int, size: int = 512) -> Image.Image:
    """The views of one node exactly as the LMM backends receive them, side by side in one image; its
    camera keyframes (as the openai backend sends them, at most ``size`` px) in a row below, scaled
    together to the sheet's width."""
    import io

    from datagraph_cli.backends.payload import camera_views

    snap = store.snapshot(node_id)
    views = render_node_views(snap.points, snap.position, snap.orientation, size=size)
    width, height = sum(v.width for _, v in views), max(v.height for _, v in views)
    photos = [Image.open(io.BytesIO(c.jpeg)).convert("RGB") for c in camera_views(snap.images, 32, size)]
    row = round(width / sum(p.width / p.height for p in photos)) if photos else 0
    sheet = Image.new("RGB", (width, height + row), "white")
    x = 0
    for _, v in views:
        sheet.paste(v, (x, 0))
        x += v.width
    x = 0
    for p in photos:
        w = min(round(p.width * row / p.height), width - x)
        sheet.paste(p.resize((w, row), Image.Resampling.LANCZOS), (x, height))
        x += w
    return sheet
