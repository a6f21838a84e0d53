"""The views of one node that an LMM sees (numpy + Pillow on the CPU, no display, no GPU).

``render_node_views`` draws a ``top`` view (orthographic, north = +y up) and an ``oblique`` view
(perspective from above/behind the robot at ~45 deg) of one node. Points are coloured by height above
the floor (floor faded grey, ceiling removed), with a metres scale bar, the node position and heading,
and a height colour key. ``top_view_pixel`` maps world x/y to a top view's pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from datagraph_cli.geometry.floor import FLOOR_BAND, floor_or_lowest
from datagraph_cli.render.style import (
    FLOOR_GREY,
    LUT,
    background,
    colour_key,
    load_font,
    lut_index,
    north_arrow,
    scale_bar,
    splat,
    title,
)


def heights_above_floor(p: np.ndarray, at=None) -> tuple[np.ndarray, float, float | None]:
    """Heights of (N,3) points above their floor (``geometry.floor``: the floor the analyst's summary
    measures), with the floor's z and the ceiling's z (None if none seen) at ``at`` (default: the centre)."""
    floor = floor_or_lowest(p, at)
    ceiling = None if floor.room_height is None else floor.z + floor.room_height
    return floor.heights_above(p), floor.z, ceiling


def _yaw(orientation) -> float:
    qx, qy, qz, qw = [float(v) for v in np.asarray(orientation, float).ravel()[:4]]
    return float(np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))


def _prepare(points: np.ndarray, position) -> tuple[np.ndarray, np.ndarray, float]:
    p: np.ndarray = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(p).all(axis=1)
    if not finite.all():  # usually they all are: spare the copy
        p = p[finite]
    h, floor, ceiling = heights_above_floor(p, position)
    cut = (ceiling - floor - 0.2) if ceiling is not None else 2.3
    keep = h <= cut
    return p[keep], h[keep], floor


def _extent(p: np.ndarray) -> np.ndarray | None:
    """(2,2) [[x, y] at 0.5 %, [x, y] at 99.5 %] of the points (outliers left out), None without points.
    Both views frame the cloud with it."""
    return np.percentile(p[:, :2], [0.5, 99.5], axis=0) if len(p) else None


def _colour_rows(h: np.ndarray) -> np.ndarray:
    """Per point the row of ``LUT`` it is drawn in, -1 for the floor (``FLOOR_GREY``)."""
    return np.where(h < FLOOR_BAND, -1, lut_index(h)).astype(np.int16)


def _row_colours(rows: np.ndarray) -> np.ndarray:
    """(N,3) uint8 colours of ``_colour_rows``."""
    colours = LUT[np.maximum(rows, 0)]
    colours[rows < 0] = FLOOR_GREY
    return colours


def _top_view(p, h, extent, position, yaw, size) -> Image.Image:
    pos = np.asarray(position, float).ravel()[:3]
    if len(p):
        lo = np.minimum(extent[0], pos[:2]) - 0.5
        hi = np.maximum(extent[1], pos[:2]) + 0.5
    else:
        lo, hi = pos[:2] - 3, pos[:2] + 3
    centre = 0.5 * (lo + hi)
    span = float(max(hi - lo)) if len(p) else 6.0
    span = max(span, 2.0)
    ppm = size / span
    img = background(size, size)
    px = ((p[:, 0] - centre[0]) * ppm + size / 2).astype(np.int64)
    py = (size / 2 - (p[:, 1] - centre[1]) * ppm).astype(np.int64)
    radius = max(0, min(3, int(round(0.05 * ppm / 2))))
    # The highest point on a pixel wins: the floor first, then by colour row. (Sorting by the row
    # rather than the height draws the same picture, since the row never decreases with height, and
    # is a radix sort on small ints, ~15x faster.)
    rows = _colour_rows(h)
    order = np.argsort(rows, kind="stable")
    splat(img, px[order], py[order], _row_colours(rows[order]), radius)
    out = Image.fromarray(img)
    out.info["transform"] = {"centre": [float(centre[0]), float(centre[1])], "px_per_m": float(ppm)}
    draw = ImageDraw.Draw(out)
    font = load_font(max(10, size // 40))
    # Node position and heading.
    cx, cy = (pos[0] - centre[0]) * ppm + size / 2, size / 2 - (pos[1] - centre[1]) * ppm
    r = max(5, size // 70)
    tip = (cx + np.cos(yaw) * 4 * r, cy - np.sin(yaw) * 4 * r)
    draw.line([cx, cy, *tip], fill=(0, 0, 0), width=3)
    draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=(255, 0, 255), outline=(0, 0, 0), width=2)
    scale_bar(draw, ppm, size, size, font)
    north_arrow(draw, size, font)
    colour_key(out, draw, size - 40, 50, size // 4, font)
    title(out, "top view, north = +y up", max(10, size // 40))
    return out


def _far_to_near(d: np.ndarray) -> np.ndarray:
    """Drawing order that makes painting (the later point wins) a z-buffer: the farthest first, equal
    depths in their given order (so the later of two equally near points wins)."""
    order = np.argsort(-d)  # quicksort: ~6x faster than a stable sort of floats, but ties come in any order
    if np.any(d[order[1:]] == d[order[:-1]]):
        order = np.argsort(-d, kind="stable")
    return order


def _oblique_view(p, h, extent, position, yaw, floor, size, fov_deg: float = 60.0) -> Image.Image:
    pos = np.asarray(position, float).ravel()[:3]
    img = background(size, size)
    if len(p):
        span = float(np.max(extent[1] - extent[0]))
        centre_xy = 0.5 * (extent[1] + extent[0])
    else:
        span, centre_xy = 6.0, pos[:2]
    span = max(span, 2.0)
    target = np.array([0.5 * (centre_xy[0] + pos[0]), 0.5 * (centre_xy[1] + pos[1]), floor + 0.5])
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    dist = 0.9 * span
    eye = target - fwd * dist * np.cos(np.pi / 4) + np.array([0, 0, dist * np.sin(np.pi / 4)])
    zc = target - eye
    zc /= np.linalg.norm(zc)
    xc = np.cross(zc, [0, 0, 1.0])
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)  # image down
    R = np.stack([xc, yc, zc])
    f = size / (2 * np.tan(np.radians(fov_deg) / 2))
    font = load_font(max(10, size // 40))
    if len(p):
        c = (p - eye) @ R.T
        front = c[:, 2] > 0.2
        c, hh = c[front], h[front]
        u = (f * c[:, 0] / c[:, 2] + size / 2).astype(np.int64)
        v = (f * c[:, 1] / c[:, 2] + size / 2).astype(np.int64)
        d = c[:, 2]
        col = _row_colours(_colour_rows(hh)).astype(np.float64)
        shade = 1.0 - 0.55 * (d - d.min()) / max(float(d.max() - d.min()), 1e-6)  # depth shading
        col = (col * shade[:, None]).astype(np.uint8)
        rad = np.clip(np.round(0.05 * f / d / 2), 0, 3).astype(np.int64)
        # z-buffer: per pixel the nearest sample (ties: the later point).
        order = _far_to_near(d)
        splat(img, u[order], v[order], col[order], rad[order])
    out = Image.fromarray(img)
    draw = ImageDraw.Draw(out)
    # Node position on the floor.
    cpos = (np.array([pos[0], pos[1], floor]) - eye) @ R.T
    if cpos[2] > 0.2:
        u0, v0 = f * cpos[0] / cpos[2] + size / 2, f * cpos[1] / cpos[2] + size / 2
        r = max(5, size // 80)
        draw.ellipse([u0 - r, v0 - r, u0 + r, v0 + r], fill=(255, 0, 255), outline=(0, 0, 0), width=2)
    colour_key(out, draw, size - 40, 50, size // 4, font)
    title(out, "oblique view from behind the robot, 45 deg down", max(10, size // 40))
    return out


def top_view_pixel(img: Image.Image, xy: Sequence[float]) -> tuple[float, float]:
    """Pixel of world ``xy`` in a ``top`` view made by ``render_node_views`` (from ``img.info``)."""
    t = img.info["transform"]
    size = img.size[0]
    return (
        (float(xy[0]) - t["centre"][0]) * t["px_per_m"] + size / 2,
        size / 2 - (float(xy[1]) - t["centre"][1]) * t["px_per_m"],
    )


def render_node_views(points, position, orientation, size: int = 512) -> list[tuple[str, Image.Image]]:
    """``[("top", img), ("oblique", img)]`` of a node cloud ((N,3) odometry frame), ``size`` px square.

    ~20 ms for 40k points at 512 px (one core). The top view's world-to-pixel mapping is kept in
    ``img.info["transform"]`` (see ``top_view_pixel``).
    """
    p, h, floor = _prepare(points, position)
    yaw = _yaw(orientation)
    extent = _extent(p)
    return [
        ("top", _top_view(p, h, extent, position, yaw, size)),
        ("oblique", _oblique_view(p, h, extent, position, yaw, floor, size)),
    ]
