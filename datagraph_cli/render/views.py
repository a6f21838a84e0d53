"""Headless CPU renders of node clouds and of the whole datagraph (numpy + Pillow, no display, no GPU).

* ``render_node_views``: a ``top`` view (orthographic, north = +y up) and an ``oblique`` view
  (perspective from above/behind the robot at ~45 deg) of one node, for an LMM to look at. Points are
  coloured by height above the floor (floor faded grey, ceiling removed), with a metres scale bar, the
  node position and heading, and a height colour key.
* ``render_map``: every node's points (subsampled), the trajectory, edges, node markers coloured by a
  query's answers, the start node and highlighted routes; ``MapTransform`` maps world x/y to pixels.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

BACKGROUND = (255, 255, 255)
FLOOR_GREY = (215, 215, 215)
TRAJECTORY = (30, 60, 200)
EDGE_COLOUR = (90, 90, 90)
MARKER_FILL = (185, 205, 235)  # a node without an answer
MARKER_OUTLINE = (0, 0, 0)
ANSWER_COLOURS = {
    "found": (230, 20, 20),
    "not_found": (20, 170, 60),
    "unknown": (245, 170, 0),
    "error": (150, 40, 200),
}
ROUTE_COLOURS = [(255, 0, 200), (0, 200, 230), (255, 120, 0), (120, 80, 255)]
H_MAX = 2.0  # m above the floor at the top of the colour scale
FLOOR_BAND = 0.08  # m: points lower than this above the floor are drawn as faded floor


# --------------------------------------------------------------------------------------------------
# Shared helpers


def _font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType
        return ImageFont.load_default()


def _colour_lut(n: int = 256) -> np.ndarray:
    """Height colours, high contrast: blue (low) - cyan - green - yellow - red (high)."""
    stops = np.array([[40, 40, 220], [0, 190, 230], [30, 200, 40], [250, 210, 0], [230, 30, 30]], float)
    x = np.linspace(0, len(stops) - 1, n)
    i = np.minimum(np.floor(x).astype(int), len(stops) - 2)
    f = (x - i)[:, None]
    return (stops[i] * (1 - f) + stops[i + 1] * f).astype(np.uint8)


LUT = _colour_lut()


def _lut_index(h: np.ndarray) -> np.ndarray:
    """Row of ``LUT`` for heights above the floor; never decreases as the height grows."""
    k = np.clip(h / H_MAX, 0, 1) * (len(LUT) - 1)
    return k.astype(np.int64)


def height_colours(h: np.ndarray) -> np.ndarray:
    """(N,3) uint8 colours for heights above the floor (0 .. ``H_MAX`` m)."""
    return LUT[_lut_index(h)]


def estimate_floor_ceiling(z: np.ndarray) -> tuple[float, float | None]:
    """Cheap floor/ceiling from z: lowest and highest dense 3 cm levels (ceiling >= 1.6 m above floor)."""
    if len(z) == 0:
        return 0.0, None
    lo = float(z.min())
    hist, edges = np.histogram(z, bins=np.arange(lo, float(z.max()) + 0.06, 0.03))
    thr = max(10.0, 0.03 * len(z))
    dense = np.flatnonzero(hist >= thr)
    if len(dense) == 0:
        return float(np.percentile(z, 2)), None
    i = dense[0]
    j = i + int(np.argmax(hist[i : i + 4]))  # the peak just above the first dense bin
    z0 = 0.5 * (edges[j] + edges[j + 1])
    floor = float(np.median(z[np.abs(z - z0) <= 0.05]))
    ceiling = None
    top = dense[dense >= 0]
    k = top[-1]
    zc = 0.5 * (edges[k] + edges[k + 1])
    if zc - floor >= 1.6 and np.mean(z > zc + 0.15) < 0.02:
        ceiling = float(np.median(z[np.abs(z - zc) <= 0.05]))
    return floor, ceiling


def heights_above_floor(p: np.ndarray) -> tuple[np.ndarray, float, float | None]:
    """Heights of (N,3) points above the floor, with the floor fitted as a plane (odometry frames
    tilt a little, and drift: over a 10 m snapshot the floor's z may change by several cm).
    Returns (heights, floor z at the centre, ceiling z at the centre or None)."""
    floor, ceiling = estimate_floor_ceiling(p[:, 2])
    if len(p) < 100:
        return p[:, 2] - floor, floor, ceiling
    c = p[:, :2].mean(axis=0)
    xy, z = p[:, :2] - c, p[:, 2].copy()  # computed once: the fit below reads them four times
    coef = np.array([0.0, 0.0, floor])
    band = 0.12
    for _ in range(3):
        plane = xy @ coef[:2] + coef[2]
        sel = np.flatnonzero(np.abs(z - plane) < band)
        if len(sel) < 50:
            break
        A = np.column_stack([xy[sel], np.ones(len(sel))])
        coef, *_ = np.linalg.lstsq(A, z[sel], rcond=None)
        if np.hypot(coef[0], coef[1]) > 0.1:  # > ~6 deg: not a floor, keep the level estimate
            coef = np.array([0.0, 0.0, floor])
            break
        band = 0.06
    h = z - (xy @ coef[:2] + coef[2])
    if ceiling is not None:
        ceiling = float(coef[2] + (ceiling - floor))
    return h, float(coef[2]), ceiling


def _yaw(orientation) -> float:
    qx, qy, qz, qw = [float(v) for v in np.asarray(orientation, float).ravel()[:4]]
    return float(np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))


def _nice_length(span_m: float) -> float:
    target = span_m / 5
    for v in (0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500):
        if v >= target * 0.7:
            return float(v)
    return 1000.0


def _scale_bar(draw: ImageDraw.ImageDraw, px_per_m: float, width: int, height: int, font) -> None:
    length_m = _nice_length(width / px_per_m)
    L = int(round(length_m * px_per_m))
    x0, y0 = 10, height - 14
    draw.rectangle([x0 - 3, y0 - 16, x0 + L + 3 + 40, y0 + 6], fill=(255, 255, 255))
    draw.rectangle([x0, y0, x0 + L, y0 + 4], fill=(0, 0, 0))
    for t in (0, L // 2, L):
        draw.line([x0 + t, y0 - 4, x0 + t, y0 + 4], fill=(0, 0, 0), width=1)
    draw.text((x0 + L + 5, y0 - 10), f"{length_m:g} m", fill=(0, 0, 0), font=font)


def _north_arrow(draw: ImageDraw.ImageDraw, width: int, font, x: int | None = None, y: int = 8) -> None:
    x = width - 22 if x is None else x
    draw.polygon([(x, y), (x - 7, y + 18), (x, y + 13), (x + 7, y + 18)], fill=(0, 0, 0))
    draw.text((x - 4, y + 19), "N", fill=(0, 0, 0), font=font)


@lru_cache(maxsize=8)
def _key_strip(h: int) -> Image.Image:
    """The colour key's bar: 9 px wide, ``h`` tall, the top of the height scale at the top."""
    rows = LUT[((h - 1 - np.arange(h)) / max(h - 1, 1) * (len(LUT) - 1)).astype(np.int64)]
    return Image.fromarray(np.ascontiguousarray(np.repeat(rows[:, None, :], 9, axis=1)))


def _colour_key(img: Image.Image, draw: ImageDraw.ImageDraw, x: int, y: int, h: int, font) -> None:
    """A vertical height key (0 .. H_MAX m above the floor), drawn on ``img`` through ``draw``."""
    draw.rectangle([x - 2, y - 12, x + 34, y + h + 12], fill=(255, 255, 255))
    img.paste(_key_strip(h), (x, y))  # one paste, not a line per row
    draw.text((x + 11, y - 6), f"{H_MAX:g}m", fill=(0, 0, 0), font=font)
    draw.text((x + 11, y + h - 6), "0m", fill=(0, 0, 0), font=font)


@lru_cache(maxsize=8)
def _title_box(text: str, font_size: int) -> tuple[Image.Image, tuple[int, int]]:
    """A title's white box with its text, and where it goes. It covers whatever is under it (the text
    lies inside its bounding box), so it is drawn once per text: its glyphs are most of a view's text."""
    font = _font(font_size)
    x0, y0, x1, y1 = ImageDraw.Draw(Image.new("RGB", (1, 1))).textbbox((6, 4), text, font=font)
    x0, y0, x1, y1 = x0 - 3, y0 - 2, x1 + 3, y1 + 2
    box = Image.new("RGB", (x1 - x0 + 1, y1 - y0 + 1), (255, 255, 255))
    ImageDraw.Draw(box).text((6 - x0, 4 - y0), text, fill=(0, 0, 0), font=font)
    return box, (x0, y0)


def _title(img: Image.Image, text: str, font_size: int) -> None:
    box, at = _title_box(text, font_size)
    img.paste(box, at)


def _background(height: int, width: int) -> np.ndarray:
    """An (height, width, 3) uint8 image of ``BACKGROUND``. (Copying one filled row is ~50x faster than
    ``np.full`` with an RGB triple, which fills byte by byte.)"""
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[0] = BACKGROUND
    img[1:] = img[0]
    return img


def _dilate(a: np.ndarray) -> np.ndarray:
    """The max over every 3x3 window of a 2-D array ("valid" windows: 2 smaller on each axis)."""
    m = np.maximum(a[:-2], a[1:-1])
    np.maximum(m, a[2:], out=m)
    out = np.maximum(m[:, :-2], m[:, 1:-1])
    return np.maximum(out, m[:, 2:], out=out)


def _splat_owners(height: int, width: int, px: np.ndarray, py: np.ndarray, radius: int | np.ndarray) -> np.ndarray:
    """Which point each pixel shows when square splats (side 2*radius+1, centred on (px, py)) are drawn
    in order and the later point wins: a (height, width) array of 1 + that point's index, 0 where no
    splat lands. ``radius``: one int, or one per point (small: the work grows with the largest).

    Rather than expanding every point into its (2r+1)^2 pixels, each point is written at its centre only
    (the highest index per pixel) and the canvas is max-dilated: dilating squares of radius r by one pixel
    gives the squares of radius r+1, and dilation commutes with max, so one pass from the largest radius
    down (each radius' points joining on a canvas padded by that radius) draws every size at once."""
    n = len(px)
    radius = np.broadcast_to(np.asarray(radius, dtype=np.int64), (n,))
    rank = np.arange(1, n + 1, dtype=np.min_scalar_type(n))  # the smallest type: dilation is memory-bound
    acc = None
    for r in range(int(radius.max()) if n else 0, -1, -1):
        if acc is not None:
            acc = _dilate(acc)  # the squares drawn so far grow by one, onto this radius' canvas
        sel = np.flatnonzero(radius == r)
        if acc is not None and len(sel) == 0:
            continue
        h, w = height + 2 * r, width + 2 * r
        x, y = px[sel] + r, py[sel] + r
        ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)  # farther out, a splat misses the image
        layer = np.zeros((h, w), dtype=rank.dtype)
        np.maximum.at(layer.reshape(-1), y[ok] * w + x[ok], rank[sel[ok]])
        acc = layer if acc is None else np.maximum(acc, layer, out=acc)
    return acc


def _pixels(a: np.ndarray) -> np.ndarray:
    """A C-contiguous (..., 3) uint8 array viewed as one 3-byte item per pixel (numpy moves whole items
    much faster than rows of three bytes)."""
    return a.reshape(-1, 3).view("V3").reshape(-1)


def _splat(img: np.ndarray, px: np.ndarray, py: np.ndarray, colours: np.ndarray, radius: int | np.ndarray) -> None:
    """Draw square splats into a C-contiguous (H,W,3) uint8 array; where splats overlap, the later point
    wins. ``radius``: one int, or one per point."""
    if not img.flags.c_contiguous:
        raise ValueError("_splat draws into a C-contiguous image")
    if len(px) == 0:
        return
    owner = _splat_owners(img.shape[0], img.shape[1], px, py, radius).reshape(-1)
    drawn = np.flatnonzero(owner)
    _pixels(img)[drawn] = _pixels(np.ascontiguousarray(colours, dtype=np.uint8))[owner[drawn] - 1]


_PNG_COLOUR_TYPES = {"L": 0, "RGB": 2, "RGBA": 6}  # 8 bits per sample


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bytes(img: Image.Image) -> bytes:
    """PNG-encode an image.

    The views are flat colours on white, where PNG's row filters only make the data less repetitive,
    and Pillow's encoder spends most of its time choosing a filter for every row (at any zlib level).
    So plain 8-bit L/RGB/RGBA images are written here unfiltered at zlib level 3: for the node views
    ~2.4x less CPU than Pillow at level 3, and ~17% fewer bytes. Anything else goes through Pillow."""
    colour_type = _PNG_COLOUR_TYPES.get(img.mode)
    if colour_type is None or img.width * img.height == 0 or img.info.keys() & {"transparency", "icc_profile"}:
        buf = io.BytesIO()
        img.save(buf, format="PNG", optimize=False)
        return buf.getvalue()
    rows = np.zeros((img.height, 1 + len(img.mode) * img.width), dtype=np.uint8)  # each row: filter 0, samples
    rows[:, 1:] = np.frombuffer(img.tobytes(), dtype=np.uint8).reshape(img.height, -1)
    header = struct.pack(">IIBBBBB", img.width, img.height, 8, colour_type, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"IDAT", zlib.compress(rows, 3))
        + _png_chunk(b"IEND", b"")
    )


# --------------------------------------------------------------------------------------------------
# Node views


def _prepare(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(p).all(axis=1)
    if not finite.all():  # usually they all are: spare the copy
        p = p[finite]
    h, floor, ceiling = heights_above_floor(p)
    cut = (ceiling - floor - 0.2) if ceiling is not None else 2.3
    keep = h <= cut
    return p[keep], h[keep], floor


def _extent(p: np.ndarray) -> np.ndarray | None:
    """(2,2) [[x, y] at 0.5 %, [x, y] at 99.5 %] of the points (outliers left out), None without points.
    Both views frame the cloud with it."""
    return np.percentile(p[:, :2], [0.5, 99.5], axis=0) if len(p) else None


def _colour_rows(h: np.ndarray) -> np.ndarray:
    """Per point the row of ``LUT`` it is drawn in, -1 for the floor (``FLOOR_GREY``)."""
    return np.where(h < FLOOR_BAND, -1, _lut_index(h)).astype(np.int16)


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
    img = _background(size, size)
    px = ((p[:, 0] - centre[0]) * ppm + size / 2).astype(np.int64)
    py = (size / 2 - (p[:, 1] - centre[1]) * ppm).astype(np.int64)
    radius = max(0, min(3, int(round(0.05 * ppm / 2))))
    # The highest point on a pixel wins: the floor first, then by colour row. (Sorting by the row
    # rather than the height draws the same picture, since the row never decreases with height, and
    # is a radix sort on small ints, ~15x faster.)
    rows = _colour_rows(h)
    order = np.argsort(rows, kind="stable")
    _splat(img, px[order], py[order], _row_colours(rows[order]), radius)
    out = Image.fromarray(img)
    out.info["transform"] = {"centre": [float(centre[0]), float(centre[1])], "px_per_m": float(ppm)}
    draw = ImageDraw.Draw(out)
    font = _font(max(10, size // 40))
    # Node position and heading.
    cx, cy = (pos[0] - centre[0]) * ppm + size / 2, size / 2 - (pos[1] - centre[1]) * ppm
    r = max(5, size // 70)
    tip = (cx + np.cos(yaw) * 4 * r, cy - np.sin(yaw) * 4 * r)
    draw.line([cx, cy, *tip], fill=(0, 0, 0), width=3)
    draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=(255, 0, 255), outline=(0, 0, 0), width=2)
    _scale_bar(draw, ppm, size, size, font)
    _north_arrow(draw, size, font)
    _colour_key(out, draw, size - 40, 50, size // 4, font)
    _title(out, "top view, north = +y up", max(10, size // 40))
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
    img = _background(size, size)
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
    font = _font(max(10, size // 40))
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
        _splat(img, u[order], v[order], col[order], rad[order])
    out = Image.fromarray(img)
    draw = ImageDraw.Draw(out)
    # Node position on the floor.
    cpos = (np.array([pos[0], pos[1], floor]) - eye) @ R.T
    if cpos[2] > 0.2:
        u0, v0 = f * cpos[0] / cpos[2] + size / 2, f * cpos[1] / cpos[2] + size / 2
        r = max(5, size // 80)
        draw.ellipse([u0 - r, v0 - r, u0 + r, v0 + r], fill=(255, 0, 255), outline=(0, 0, 0), width=2)
    _colour_key(out, draw, size - 40, 50, size // 4, font)
    _title(out, "oblique view from behind the robot, 45 deg down", max(10, size // 40))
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
    p, h, floor = _prepare(points)
    yaw = _yaw(orientation)
    extent = _extent(p)
    return [
        ("top", _top_view(p, h, extent, position, yaw, size)),
        ("oblique", _oblique_view(p, h, extent, position, yaw, floor, size)),
    ]


# --------------------------------------------------------------------------------------------------
# Map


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

    def world_to_pixel(self, xy: Sequence[float]) -> tuple[float, float]:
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
        h, floor, ceiling = heights_above_floor(pts)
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
        floor = h < FLOOR_BAND
        grey = np.broadcast_to(np.array(FLOOR_GREY, np.uint8), (int(floor.sum()), 3))
        _splat(img, px[floor], py[floor], grey, radius)
        order = np.flatnonzero(~floor)[np.argsort(h[~floor], kind="stable")]  # the highest point wins
        _splat(img, px[order], py[order], height_colours(h[order]), radius)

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
    font = _font(int(np.clip(r * 1.6, 9, 16)))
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
        fill = ANSWER_COLOURS.get(answers.get(nid), MARKER_FILL)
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
    small = _font(13)
    _scale_bar(draw, scale, W, H + FOOT, small)
    _north_arrow(draw, W, small, y=6)
    if answers:
        items = [("no answer", MARKER_FILL)] + [(k.replace("_", " "), c) for k, c in ANSWER_COLOURS.items()]
        x = W - 10 - 95 * len(items)
        for k, (label, c) in enumerate(items):
            xx, yy = x + 95 * k, H + 9
            draw.ellipse([xx, yy, xx + 11, yy + 11], fill=c, outline=MARKER_OUTLINE)
            draw.text((xx + 15, yy - 1), label, fill=(0, 0, 0), font=small)
    return out, T


# --------------------------------------------------------------------------------------------------
# Store-level pictures (what `datagraph render` draws)


def read_answers(path) -> tuple[dict[int, str], int | None, list[list[int]]]:
    """Read the ``--json`` output of query-near / query-path: each node's status
    (found / not_found / unknown / error), the start node (hop 0 of a near query) and the routes
    (path lines grouped by route, in step order)."""
    from datagraph_cli.errors import InputError

    status: dict[int, str] = {}
    start = None
    steps: dict[int, list[tuple[int, int]]] = {}
    try:
        lines = open(path, encoding="utf-8").read().splitlines()
    except OSError as exc:
        raise InputError(
            f"cannot read answers file {path}: {exc.strerror or exc}; pass the --json output of a query"
        ) from None
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            raise InputError(f"{path} line {i} is not JSON; pass the --json output of query-near/query-path") from None
        if not isinstance(row, dict) or "node" not in row:
            continue  # route summaries and other records
        node = int(row["node"])
        if row.get("error"):
            s = "error"
        else:
            s = {True: "found", False: "not_found"}.get(row.get("found"), "unknown")
        # A node asked on several routes is coloured by its most telling answer.
        rank = {"found": 3, "error": 2, "not_found": 1, "unknown": 0}
        if rank[s] >= rank.get(status.get(node, "unknown"), 0):
            status[node] = s
        if row.get("hop") == 0 and "step" not in row:
            start = node
        if "step" in row:
            steps.setdefault(int(row.get("route") or 0), []).append((int(row["step"]), node))
    routes = [[n for _, n in sorted(v)] for _, v in sorted(steps.items())]
    if routes and start is None:
        start = routes[0][0]
    return status, start, routes


def render_store_map(store, *, answers=None, size: int = 1600) -> tuple[Image.Image, MapTransform]:
    """The top-down map of a whole store, optionally coloured by a query's answers file."""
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
    status, start, routes = read_answers(answers) if answers else ({}, None, [])
    return render_map(nodes, edges, trajectory, answers=status or None, start=start, routes=routes or None, size=size)


def render_node_sheet(store, node_id: int, size: int = 512) -> Image.Image:
    """The views of one node exactly as the LMM backends receive them, side by side in one image."""
    snap = store.snapshot(node_id)
    views = render_node_views(snap.points, snap.position, snap.orientation, size=size)
    sheet = Image.new("RGB", (sum(v.width for _, v in views), max(v.height for _, v in views)), "white")
    x = 0
    for _, v in views:
        sheet.paste(v, (x, 0))
        x += v.width
    return sheet
