"""Boolean grids of the floor plan (5 cm cells): morphology, connected components, distances.

Cells are indexed [row, column] = [y, x]. Neighbourhoods are 8-connected (diagonals touch); disc radii
are in cells, centre to centre. Cells beyond the grid's border are never True: a dilation grows only
from cells inside it, an erosion only from the False cells inside it.

Labelling, hole filling and the 8-neighbour operations are ``scipy.ndimage``'s. The disc operations
(``disk_dilate``, ``erode``, ``close``, ``sq_distance``) are written here: ``measure`` runs about ten
of them per node, and scipy's ways to the same result (``distance_transform_edt``, or
``binary_dilation`` with a disc structure, slower still) would be the largest single cost of
``measure``, ahead of the wall finder. They are separable: per column the distance to the nearest True
cell, then per row a few shifted minimums or ORs; tests/test_geometry_grid.py holds them to scipy's.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

CELL = 0.05  # m: the cell of the object and clearance grids (the node voxel: one point per cell at most)

EIGHT = np.ones((3, 3), dtype=bool)  # a cell and its 8 neighbours
_RING = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], dtype=np.uint8)  # its 8 neighbours only


def dilate(mask: np.ndarray, steps: int = 1) -> np.ndarray:
    """Every cell within ``steps`` 8-neighbour steps of a True cell: the (2 steps + 1)^2 square around it."""
    return ndimage.maximum_filter(mask, size=2 * steps + 1, mode="constant", cval=False)


def label(mask: np.ndarray) -> np.ndarray:
    """8-connected component labels 0..K-1 (-1 outside ``mask``), numbered in raster order of each
    component's first cell."""
    lab, _ = ndimage.label(mask, EIGHT)
    return lab.astype(np.int64) - 1


def neighbour_count(mask: np.ndarray) -> np.ndarray:
    """Per cell, how many of its 8 neighbours are True."""
    return ndimage.correlate(mask.astype(np.uint8), _RING, mode="constant")


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` plus every region of ~mask (8-connected) that does not touch the grid border."""
    return ndimage.binary_fill_holes(mask, EIGHT)


def column_distance(mask: np.ndarray, cap: int) -> np.ndarray:
    """Per cell, the distance (cells) to the nearest True cell in the same column; > cap where none is that near."""
    h = mask.shape[0]
    # int16 when every intermediate (up to 2h + cap + 1) fits: half the memory traffic of int32.
    dtype = np.int16 if 2 * h + cap + 2 < np.iinfo(np.int16).max else np.int32
    i = np.arange(h, dtype=dtype)[:, None]
    far = dtype(h + cap + 1)
    last = np.maximum.accumulate(np.where(mask, i, -far), axis=0)
    nxt = np.minimum.accumulate(np.where(mask, i, h + far)[::-1], axis=0)[::-1]
    return np.minimum(i - last, nxt - i)


def sq_distance(mask: np.ndarray, max_cells: float) -> np.ndarray:
    """Squared distance (in cells^2, between cell centres) from every cell to the nearest True cell
    of ``mask``: exact up to ``floor(max_cells)`` cells, +inf beyond. Separable: per column the
    distance to the nearest cell of the column, then per row the lower envelope over <= max_cells shifts.
    The envelope runs on integers (exact; a sentinel above 2 r^2 stands for "none that near"), int16
    when it fits: a quarter of the memory traffic of float64."""
    w = mask.shape[1]
    r = int(np.floor(max_cells))
    none = 2 * r * r + 1  # above any squared distance within r cells along both axes
    dtype = np.int16 if none + r * r < np.iinfo(np.int16).max else np.int64
    g = np.minimum(column_distance(mask, r), r + 1).astype(dtype)
    g2 = np.where(g <= r, g * g, dtype(none))
    out = g2.copy()
    tmp = np.empty_like(g2)
    for dx in range(1, min(r, w - 1) + 1):
        dd = dtype(dx * dx)
        np.add(g2[:, :-dx], dd, out=tmp[:, dx:])
        np.minimum(out[:, dx:], tmp[:, dx:], out=out[:, dx:])
        np.add(g2[:, dx:], dd, out=tmp[:, :-dx])
        np.minimum(out[:, :-dx], tmp[:, :-dx], out=out[:, :-dx])
    return np.where(out >= none, np.inf, out.astype(np.float64))


def disk_dilate(mask: np.ndarray, radius_cells: float) -> np.ndarray:
    """Binary dilation by a disc: every cell within ``radius_cells`` (centre to centre) of a True cell.

    A cell is reached from column x + dx when that column has a True cell within
    floor(sqrt(r^2 - dx^2)) rows: one comparison per distinct half-height and 2r + 1 shifted ORs."""
    r = int(np.floor(radius_cells))
    if r <= 0 or not mask.any():
        return mask.copy()
    w = mask.shape[1]
    g = column_distance(mask, r)
    r2 = radius_cells * radius_cells
    reach: dict[int, np.ndarray] = {}
    out = np.zeros_like(mask)
    for dx in range(0, min(r, w - 1) + 1):
        half = int(np.floor(np.sqrt(max(r2 - dx * dx, 0.0)) + 1e-9))
        while (half + 1) ** 2 + dx * dx <= r2:  # guard against rounding in sqrt
            half += 1
        while half >= 0 and half * half + dx * dx > r2:
            half -= 1
        if half < 0:
            continue
        near = reach.get(half)
        if near is None:
            near = reach[half] = g <= half
        if dx == 0:
            out |= near
        else:
            out[:, dx:] |= near[:, :-dx]
            out[:, :-dx] |= near[:, dx:]
    return out


def erode(mask: np.ndarray, radius_cells: float) -> np.ndarray:
    """The cells of ``mask`` farther than ``radius_cells`` from every False cell of the grid."""
    return ~disk_dilate(~mask, radius_cells)


def close(mask: np.ndarray, radius: float) -> np.ndarray:
    """Morphological closing by a disc of ``radius`` m: fills gaps up to 2 * radius, keeps the outline."""
    return erode(disk_dilate(mask, radius / CELL), radius / CELL) | mask
