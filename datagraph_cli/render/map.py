"""The top-down map of a store: every node's points (subsampled), the trajectory, edges, node markers
coloured by a query's answers, the start node and highlighted routes. ``MapTransform`` maps world x/y
to the map's pixels. ``render_node_sheet`` puts one node's views side by side, as the LMM gets them.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw

from datagraph_cli.geometry.floor import FLOOR_BAND
from datagraph_cli.render.style import (
    ANSWER_COLOURS,
    BACKGROUND,
    EDGE_COLOUR,
    FLOOR_GREY,
    MARKER_FILL,
    MARKER_OUTLINE,
    ROUTE_COLOURS,
    TRAJECTORY,
    height_colours,
    load_font,
    north_arrow,
    scale_bar,
    splat,
)
from datagraph_cli.render.views import heights_above_floor, render_node_views

if TYPE_CHECKING:
    from datagraph_cli.ask.answers import Answers
    from datagraph_cli.graph.store import Store


@dataclass(frozen=True, slots=True)
class MapTransform:
    """World (odometry x, y in m) to map pixels.

    px = (x - x0) * scale + margin, py = height - ((y - y0) * scale + margin); ``height`` is the plot's
    height (the image has a 30 px legend strip below it). North (+y) is up.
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


def _dashed(draw: ImageDraw.ImageDraw, a, b, fill, width: int, dash: float = 6.0) -> None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    L = float(np.linalg.norm(b - a))
    if L < 1e-6:
        return
    n = max(1, int(L // (2 * dash)))
    for k in range(n + 1):
        s, e = 2 * k * dash / L, min((2 * k + 1) * dash / L, 1.0)
        if s >= 1.0:
            break
        draw.line([*(a + (b - a) * s), *(a + (b - a) * e)], fill=fill, width=width)


def render_map(
    nodes: Sequence[dict],
    edges: Iterable[tuple],
    trajectory,
    *,
    answers: dict | None = None,
    start=None,
    routes: Sequence[Sequence] | None = None,
    size: int = 1600,
    max_points: int = 1_500_000,
) -> tuple[Image.Image, MapTransform]:
    """Top-down map of the datagraph; ``size`` px on the long side. Returns (image, MapTransform)."""
    answers = answers or {}
    routes = routes or []
    traj = (
        np.asarray(trajectory, float).reshape(-1, 3) if trajectory is not None and len(trajectory) else np.zeros((0, 3))
    )
    pos = {n["id"]: np.asarray(n["position"], float).ravel()[:3] for n in nodes}

    # Subsample every node's points to the budget; heights relative to each node's own floor.
    total = sum(len(n.get("points", ())) for n in nodes)
    step = max(1, int(np.ceil(total / max_points)))
    xy_parts, h_parts = [], []
    for n in nodes:
        pts = n.get("points")
        if pts is None or len(pts) == 0:
            continue
        pts = np.asarray(pts, float)[::step]
        h, floor, ceiling = heights_above_floor(pts, pos[n["id"]])
        cut = (ceiling - floor - 0.2) if ceiling is not None else 2.3
        keep = h <= cut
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
    scale = (size - 2 * margin) / float(span.max())
    W = int(round(span[0] * scale + 2 * margin))
    H = int(round(span[1] * scale + 2 * margin))
    W, H = max(W, 200), max(H, 200)
    T = MapTransform(x0=float(lo[0]), y0=float(lo[1]), scale=float(scale), margin=margin, width=W, height=H)
    FOOT = 30  # strip below the plot: scale bar and legend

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

    out = Image.new("RGB", (W, H + FOOT), BACKGROUND)
    out.paste(Image.fromarray(img), (0, 0))
    draw = ImageDraw.Draw(out)
    draw.line([0, H, W, H], fill=(160, 160, 160))

    # Marker size and labels scale with node density.
    if len(node_xy) > 1:
        d = np.sqrt(((node_xy[:, None, :] - node_xy[None, :, :]) ** 2).sum(-1))
        np.fill_diagonal(d, np.inf)
        spacing_px = float(np.median(d.min(axis=1))) * scale
    else:
        spacing_px = 60.0
    r = int(np.clip(spacing_px / 3.0, 3, 11))
    label_all = spacing_px >= 22
    font = load_font(int(np.clip(r * 1.6, 9, 16)))
    lw = 1 if r <= 4 else 2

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
            _dashed(draw, a, b, EDGE_COLOUR, lw)
        else:
            draw.line([*a, *b], fill=EDGE_COLOUR, width=lw + 1)
    for k, route in enumerate(routes):
        pts = [T.world_to_pixel(pos[i][:2]) for i in route if i in pos]
        if len(pts) > 1:
            draw.line(pts, fill=ROUTE_COLOURS[k % len(ROUTE_COLOURS)], width=max(3, r))

    # Node markers (answered ones drawn last so they stay on top), start ring, labels.
    answered = set(answers)
    for nid in sorted(pos, key=lambda i: (i in answered, str(i))):
        cx, cy = T.world_to_pixel(pos[nid][:2])
        fill = ANSWER_COLOURS.get(answers.get(nid, ""), MARKER_FILL)
        rr = r + 1 if nid in answered else r
        draw.ellipse([cx - rr, cy - rr, cx + rr, cy + rr], fill=fill, outline=MARKER_OUTLINE, width=lw)
    if start is not None and start in pos:
        cx, cy = T.world_to_pixel(pos[start][:2])
        R0 = r + 5
        draw.ellipse([cx - R0, cy - R0, cx + R0, cy + R0], outline=(0, 0, 0), width=3)
        draw.text((cx + R0 + 2, cy - R0 - 12), "start", fill=(0, 0, 0), font=font)
    route_ends = {i for rt in routes for i in (list(rt[:1]) + list(rt[-1:]))}
    for nid in pos:
        if label_all or nid == start or answers.get(nid) == "found" or nid in route_ends:
            cx, cy = T.world_to_pixel(pos[nid][:2])
            draw.text(
                (cx + r + 1, cy + r - 2),
                str(nid),
                fill=(0, 0, 0),
                font=font,
                stroke_width=2,
                stroke_fill=(255, 255, 255),
            )

    # Scale bar, north arrow, legend (in the strip below the plot).
    small = load_font(13)
    scale_bar(draw, scale, W, H + FOOT, small)
    north_arrow(draw, W, small, y=6)
    if answers:
        items = [("no answer", MARKER_FILL)] + [(k.replace("_", " "), c) for k, c in ANSWER_COLOURS.items()]
        x = W - 10 - 95 * len(items)
        for k, (label, c) in enumerate(items):
            xx, yy = x + 95 * k, H + 9
            draw.ellipse([xx, yy, xx + 11, yy + 11], fill=c, outline=MARKER_OUTLINE)
            draw.text((xx + 15, yy - 1), label, fill=(0, 0, 0), font=small)
    return out, T


def render_store_map(
    store: Store, *, answers: Answers | None = None, size: int = 1600
) -> tuple[Image.Image, MapTransform]:
    """The top-down map of a whole store, optionally coloured by a query's answers (``read_answers``)."""
    from datagraph_cli.io.trajectory import read_tum

    nodes = []
    for nid, rec in store.nodes.items():
        try:
            pts, _ = store.load_points(nid)
        except Exception:  # an unreadable node is still drawn as a marker
            pts = np.zeros((0, 3))
        nodes.append({"id": nid, "position": rec.position, "points": pts})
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
        size=size,
    )


def render_node_sheet(store: Store, node_id: int, size: int = 512) -> Image.Image:
    """The views of one node exactly as the LMM backends receive them, side by side in one image."""
    snap = store.snapshot(node_id)
    views = render_node_views(snap.points, snap.position, snap.orientation, size=size)
    sheet = Image.new("RGB", (sum(v.width for _, v in views), max(v.height for _, v in views)), "white")
    x = 0
    for _, v in views:
        sheet.paste(v, (x, 0))
        x += v.width
    return sheet
