"""The look every picture shares: colours, the height colour scale, fonts and the drawing helpers.

Heights are drawn against one scale (``LUT``: blue at the floor to red at ``H_MAX`` m above it); points
within ``geometry.floor.FLOOR_BAND`` of the floor (the analyst's floor) are faded grey. Splats are
square and the later point wins where they overlap, so a caller orders its points to choose what
shows (the highest, the nearest).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

BACKGROUND = (255, 255, 255)
FLOOR_GREY = (215, 215, 215)
TRAJECTORY = (30, 60, 200)
EDGE_COLOUR = (90, 90, 90)
MARKER_FILL = (185, 205, 235)  # a node without an answer
MARKER_OUTLINE = (0, 0, 0)
TEXT = (0, 0, 0)
ANSWER_COLOURS = {
    "found": (230, 20, 20),
    "not_found": (20, 170, 60),
    "unknown": (245, 170, 0),
    "error": (150, 40, 200),
}
DETECTION_COLOUR = (0, 0, 0)  # a thing the answers found: a black diamond, unlike any node, height or route colour
ROUTE_COLOURS = [(255, 0, 200), (0, 200, 230), (255, 120, 0), (120, 80, 255)]
H_MAX = 2.0  # m above the floor at the top of the colour scale


def load_font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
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


def lut_index(h: np.ndarray) -> np.ndarray:
    """Row of ``LUT`` for heights above the floor; never decreases as the height grows."""
    k = np.clip(h / H_MAX, 0, 1) * (len(LUT) - 1)
    return k.astype(np.int64)


def height_colours(h: np.ndarray) -> np.ndarray:
    """(N,3) uint8 colours for heights above the floor (0 .. ``H_MAX`` m)."""
    return LUT[lut_index(h)]


def nice_length(span_m: float) -> float:
    """A round length (0.5, 1, 2, 5, 10 ... m) near a fifth of ``span_m``: a scale bar's."""
    target = span_m / 5
    for v in (0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500):
        if v >= target * 0.7:
            return float(v)
    return 1000.0


def scale_bar(draw: ImageDraw.ImageDraw, px_per_m: float, width: int, height: int, font) -> None:
    length_m = nice_length(width / px_per_m)
    L = int(round(length_m * px_per_m))
    x0, y0 = 10, height - 14
    draw.rectangle([x0 - 3, y0 - 16, x0 + L + 3 + 40, y0 + 6], fill=(255, 255, 255))
    draw.rectangle([x0, y0, x0 + L, y0 + 4], fill=(0, 0, 0))
    for t in (0, L // 2, L):
        draw.line([x0 + t, y0 - 4, x0 + t, y0 + 4], fill=(0, 0, 0), width=1)
    draw.text((x0 + L + 5, y0 - 10), f"{length_m:g} m", fill=(0, 0, 0), font=font)


def north_arrow(draw: ImageDraw.ImageDraw, width: int, font, x: int | None = None, y: int = 8) -> None:
    x = width - 22 if x is None else x
    draw.polygon([(x, y), (x - 7, y + 18), (x, y + 13), (x + 7, y + 18)], fill=(0, 0, 0))
    draw.text((x - 4, y + 19), "N", fill=(0, 0, 0), font=font)


def dashed_line(draw: ImageDraw.ImageDraw, a, b, fill, width: int, dash: float = 6.0) -> None:
    """A line from ``a`` to ``b`` (pixels) in dashes ``dash`` px long, ``dash`` px apart."""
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


@lru_cache(maxsize=8)
def _key_strip(h: int) -> Image.Image:
    """The colour key's bar: 9 px wide, ``h`` tall, the top of the height scale at the top."""
    rows = LUT[((h - 1 - np.arange(h)) / max(h - 1, 1) * (len(LUT) - 1)).astype(np.int64)]
    return Image.fromarray(np.ascontiguousarray(np.repeat(rows[:, None, :], 9, axis=1)))


def colour_key(img: Image.Image, draw: ImageDraw.ImageDraw, x: int, y: int, h: int, font) -> None:
    """A vertical height key (0 .. H_MAX m above the floor), drawn on ``img`` through ``draw``."""
    draw.rectangle([x - 2, y - 12, x + 34, y + h + 12], fill=(255, 255, 255))
    img.paste(_key_strip(h), (x, y))  # one paste, not a line per row
    draw.text((x + 11, y - 6), f"{H_MAX:g}m", fill=(0, 0, 0), font=font)
    draw.text((x + 11, y + h - 6), "0m", fill=(0, 0, 0), font=font)


@lru_cache(maxsize=8)
def _title_box(text: str, font_size: int) -> tuple[Image.Image, tuple[int, int]]:
    """A title's white box with its text, and where it goes. It covers whatever is under it (the text
    lies inside its bounding box), so it is drawn once per text: its glyphs are most of a view's text."""
    font = load_font(font_size)
    bbox = ImageDraw.Draw(Image.new("RGB", (1, 1))).textbbox((6, 4), text, font=font)
    x0, y0, x1, y1 = (int(v) for v in bbox)
    x0, y0, x1, y1 = x0 - 3, y0 - 2, x1 + 3, y1 + 2
    box = Image.new("RGB", (x1 - x0 + 1, y1 - y0 + 1), (255, 255, 255))
    ImageDraw.Draw(box).text((6 - x0, 4 - y0), text, fill=(0, 0, 0), font=font)
    return box, (x0, y0)


def title(img: Image.Image, text: str, font_size: int) -> None:
    box, at = _title_box(text, font_size)
    img.paste(box, at)


def background(height: int, width: int) -> np.ndarray:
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
    acc: np.ndarray | None = None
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
    assert acc is not None  # the loop always draws radius 0
    return acc


def _pixels(a: np.ndarray) -> np.ndarray:
    """A C-contiguous (..., 3) uint8 array viewed as one 3-byte item per pixel (numpy moves whole items
    much faster than rows of three bytes)."""
    return a.reshape(-1, 3).view("V3").reshape(-1)


def splat(img: np.ndarray, px: np.ndarray, py: np.ndarray, colours: np.ndarray, radius: int | np.ndarray) -> None:
    """Draw square splats into a C-contiguous (H,W,3) uint8 array; where splats overlap, the later point
    wins. ``radius``: one int, or one per point."""
    if not img.flags.c_contiguous:
        raise ValueError("splat draws into a C-contiguous image")
    if len(px) == 0:
        return
    owner = _splat_owners(img.shape[0], img.shape[1], px, py, radius).reshape(-1)
    drawn = np.flatnonzero(owner)
    _pixels(img)[drawn] = _pixels(np.ascontiguousarray(colours, dtype=np.uint8))[owner[drawn] - 1]
