"""The map's key, drawn under the plot: the scale, the height colour bar, the line styles, the node
colours and the routes.

The key is made of blocks, each a title over rows of (symbol, label), drawn on its own image and
laid out left to right under the plot, wrapping to a new row where the map is narrow. Symbols are
drawn with the same colours and widths as the map itself, and the colour bar with the same colour
function as the points, so the key cannot say something the map does not. Text is ``key_font_size``
of the map's size: readable at any ``--size``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from datagraph_cli.geometry.floor import FLOOR_BAND
from datagraph_cli.render.style import (
    BACKGROUND,
    FLOOR_GREY,
    H_MAX,
    TEXT,
    dashed_line,
    height_colours,
    nice_length,
)

Box = tuple[int, int, int, int]
Symbol = Callable[[ImageDraw.ImageDraw, Box], None]  # draws into (x0, y0, x1, y1)
MAX_ROWS = 3  # item rows under a block's title; more items go to a further column


def key_font_size(size: int) -> int:
    """The key's text size for a map of ``size`` px on its long side."""
    return int(np.clip(round(size / 65), 12, 28))


def row_height(fs: int) -> int:
    """The height of one row of the key."""
    return round(fs * 1.5)


def _text_left_mid(draw: ImageDraw.ImageDraw, x: float, y_mid: float, text: str, font: Any) -> None:
    """Text starting at ``x``, its ink centred on ``y_mid``."""
    x0, y0, x1, y1 = draw.textbbox((0, 0), text, font=font)
    draw.text((x - x0, y_mid - (y0 + y1) / 2), text, fill=TEXT, font=font)


def _text_width(text: str, font: Any) -> int:
    return int(np.ceil(font.getlength(text)))


def line_symbol(colour: tuple[int, int, int], width: int, dashed: bool = False) -> Symbol:
    def draw(d: ImageDraw.ImageDraw, box: Box) -> None:
        y = (box[1] + box[3]) // 2
        a, b = (box[0] + 1, y), (box[2] - 1, y)
        if dashed:
            dashed_line(d, a, b, colour, width)
        else:
            d.line([a, b], fill=colour, width=width)

    return draw


def disc_symbol(fill: tuple[int, int, int], radius: int, outline: tuple[int, int, int], width: int) -> Symbol:
    def draw(d: ImageDraw.ImageDraw, box: Box) -> None:
        cx, cy = (box[0] + box[2]) // 2, (box[1] + box[3]) // 2
        d.ellipse([cx - radius, cy - radius, cx + radius, cy + radius], fill=fill, outline=outline, width=width)

    return draw


def diamond(d: ImageDraw.ImageDraw, cx: float, cy: float, radius: int, fill: tuple[int, int, int]) -> None:
    """A filled diamond with a white rim: the marker of a thing found, on the map and in its key."""
    pts = [(cx, cy - radius), (cx + radius, cy), (cx, cy + radius), (cx - radius, cy)]
    d.polygon(pts, fill=fill, outline=(255, 255, 255), width=max(1, radius // 4))


def diamond_symbol(fill: tuple[int, int, int], radius: int) -> Symbol:
    def draw(d: ImageDraw.ImageDraw, box: Box) -> None:
        diamond(d, (box[0] + box[2]) // 2, (box[1] + box[3]) // 2, radius, fill)

    return draw


def cross(d: ImageDraw.ImageDraw, cx: float, cy: float, radius: int, width: int) -> None:
    """A black X with a white rim over a node marker: the node was built where the odometry was degraded."""
    for colour, w in (((255, 255, 255), width + 2), ((0, 0, 0), width)):
        d.line([cx - radius, cy - radius, cx + radius, cy + radius], fill=colour, width=w)
        d.line([cx - radius, cy + radius, cx + radius, cy - radius], fill=colour, width=w)


def degraded_symbol(fill: tuple[int, int, int], radius: int, outline: tuple[int, int, int], width: int) -> Symbol:
    disc = disc_symbol(fill, radius, outline, width)

    def draw(d: ImageDraw.ImageDraw, box: Box) -> None:
        disc(d, box)
        cross(d, (box[0] + box[2]) // 2, (box[1] + box[3]) // 2, radius, max(1, width))

    return draw


def ring_symbol(radius: int, width: int) -> Symbol:
    def draw(d: ImageDraw.ImageDraw, box: Box) -> None:
        cx, cy = (box[0] + box[2]) // 2, (box[1] + box[3]) // 2
        d.ellipse([cx - radius, cy - radius, cx + radius, cy + radius], outline=(0, 0, 0), width=width)

    return draw


def item_block(title: str, items: Sequence[tuple[Symbol, str]], font: Any, fs: int) -> Image.Image:
    """A title over rows of (symbol, label), ``MAX_ROWS`` rows a column."""
    rh, sw, gap = row_height(fs), 3 * fs, fs
    cols = [items[i : i + MAX_ROWS] for i in range(0, len(items), MAX_ROWS)]
    col_w = [sw + gap // 2 + max(_text_width(label, font) for _, label in col) for col in cols]
    width = max(_text_width(title, font), sum(col_w) + 2 * gap * (len(cols) - 1))
    img = Image.new("RGB", (width + 2, rh * (1 + min(len(items), MAX_ROWS))), BACKGROUND)
    d = ImageDraw.Draw(img)
    _text_left_mid(d, 0, rh / 2, title, font)
    x = 0
    for col, w in zip(cols, col_w):
        for j, (symbol, label) in enumerate(col):
            y = rh * (1 + j)
            symbol(d, (x, y, x + sw, y + rh))
            _text_left_mid(d, x + sw + gap // 2, y + rh / 2, label, font)
        x += w + 2 * gap
    return img


def colour_bar_block(font: Any, fs: int) -> Image.Image:
    """The height colour bar, 0 .. ``H_MAX`` m above the floor, coloured as the points are (the floor
    band grey), after a grey swatch for the floor."""
    rh = row_height(fs)
    swatch, length = 2 * fs, 12 * fs
    x0 = swatch + fs  # the bar's left end
    title = "height above the floor, m"
    width = max(x0 + length + fs, _text_width(title, font))
    img = Image.new("RGB", (width + 2, 3 * rh), BACKGROUND)
    d = ImageDraw.Draw(img)
    _text_left_mid(d, 0, rh / 2, title, font)
    bar_top, bar_h = rh + (rh - fs) // 2, fs
    d.rectangle([0, bar_top, swatch - 1, bar_top + bar_h - 1], fill=FLOOR_GREY)
    _text_left_mid(d, 0, 2.5 * rh, "floor", font)
    h = (np.arange(length) + 0.5) / length * H_MAX
    colours = height_colours(h)
    colours[h < FLOOR_BAND] = FLOOR_GREY
    img.paste(Image.fromarray(np.ascontiguousarray(np.repeat(colours[None], bar_h, axis=0))), (x0, bar_top))
    for v in np.arange(0.0, H_MAX + 1e-9, 0.5):
        x = x0 + min(int(round(v / H_MAX * length)), length - 1)
        d.line([x, bar_top + bar_h, x, bar_top + bar_h + fs // 4], fill=TEXT, width=1)
        label = f"{v:g}" + ("+" if v >= H_MAX else "")  # the top colour goes on above the scale
        w = _text_width(label, font)
        _text_left_mid(d, int(np.clip(x - w / 2, x0, width - w)), 2.5 * rh, label, font)
    return img


def scale_block(px_per_m: float, plot_width: int, font: Any, fs: int) -> Image.Image:
    """A scale bar of a round length, about a tenth of the plot's width."""
    rh = row_height(fs)
    length_m = nice_length(plot_width / px_per_m / 2)
    L = max(int(round(length_m * px_per_m)), 1)
    label = f"{length_m:g} m"
    img = Image.new("RGB", (max(L, _text_width("scale", font)) + fs + _text_width(label, font), 2 * rh), BACKGROUND)
    d = ImageDraw.Draw(img)
    _text_left_mid(d, 0, rh / 2, "scale", font)
    y = rh + rh // 2
    t = max(2, fs // 5)
    d.rectangle([0, y - t // 2, L, y + t - t // 2], fill=TEXT)
    for x in (0, L // 2, L):
        d.line([x, y - t - 2, x, y + t + 2], fill=TEXT, width=1)
    _text_left_mid(d, L + fs // 2, y, label, font)
    return img


def lay_out(blocks: Sequence[Image.Image], width: int, fs: int) -> tuple[int, int, list[tuple[int, int]]]:
    """Where each block goes in a key ``width`` px wide (wider when one block is): (width, height, the
    top-left corner of each block). Blocks go left to right, a new row when the next does not fit."""
    pad, gap = fs, 2 * fs
    width = max([width] + [b.width + 2 * pad for b in blocks])
    at: list[tuple[int, int]] = []
    x, y, row_h = pad, pad, 0
    for b in blocks:
        if x > pad and x + b.width > width - pad:
            x, y, row_h = pad, y + row_h + pad, 0
        at.append((x, y))
        x += b.width + gap
        row_h = max(row_h, b.height)
    return width, y + row_h + pad, at
