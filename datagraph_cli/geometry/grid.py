"""Boolean grids of the floor plan (5 cm cells): morphology, connected components, distances.

Cells are indexed [row, column] = [y, x]. Neighbourhoods are 8-connected (diagonals touch) unless a
disc radius is given; disc radii are in cells, centre to centre.
"""

from __future__ import annotations

import numpy as np

CELL = 0.05  # m: the cell of the object and clearance grids (the node voxel: one point per cell at most)


def shift(a: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    out = np.full_like(a, fill)
    h, w = a.shape
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    out[yd, xd] = a[ys, xs]
    return out


N8 = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D float array, the same value (the middle one, or the mean of the two
    middle ones) without its overhead: called thousands of times on small arrays."""
    n = len(x)
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2)


def cov(m: np.ndarray) -> np.ndarray:
    """``np.cov(m)`` of a (2, n) array, n >= 2, the same value (the same operations in the same order)
    without its argument handling: called for every object and object part."""
    x = np.array(m, dtype=np.float64)
    x -= x.mean(axis=1)[:, None]
    c = np.dot(x, x.T.conj())
    c *= np.true_divide(1, x.shape[1] - 1)
    return c


def dilate(mask: np.ndarray, steps: int = 1) -> np.ndarray:
    out = mask.copy()
    for _ in range(steps):
        grown = out.copy()
        for dy, dx in N8:
            grown |= shift(out, dy, dx, False)
        out = grown
    return out


def _roots(n: int, ea: np.ndarray, eb: np.ndarray) -> np.ndarray:
    """Union-find over ``n`` items joined by edges (ea[i], eb[i]), vectorised (hook + pointer jumping):
    each item's root, the smallest item of its set."""
    parent = np.arange(n)
    while len(ea):
        ra, rb = parent[ea], parent[eb]
        diff = ra != rb
        if not diff.any():
            break
        ea, eb, ra, rb = ea[diff], eb[diff], ra[diff], rb[diff]
        lo, hi = np.minimum(ra, rb), np.maximum(ra, rb)
        np.minimum.at(parent, hi, lo)  # hook the larger root under the smaller
        while True:  # pointer jumping until every item points at a root
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt
    return parent


def label(mask: np.ndarray) -> np.ndarray:
    """8-connected component labels 0..K-1 (-1 outside ``mask``), numbered in raster order of each
    component's first cell. Works on horizontal runs (a few per row instead of every cell): runs on
    neighbouring rows that touch (diagonals included) are joined by union-find."""
    h, w = mask.shape
    out = np.full((h, w), -1, dtype=np.int64)
    if h == 0 or w == 0 or not mask.any():
        return out
    pad = np.zeros((h, w + 2), dtype=np.int8)
    pad[:, 1:-1] = mask
    # Runs in raster order, [start, end) on their row: +1 / -1 steps of the padded row, which
    # alternate along each row (the padding closes every run), so one nonzero pass finds both.
    row, step = np.nonzero(np.diff(pad, axis=1))
    row, start, end = row[0::2], step[0::2], step[1::2]
    stride = w + 2
    key_start, key_end = row * stride + start, row * stride + end
    # Runs of row r + 1 touching run a of row r: start <= end_a and end >= start_a (8-connected).
    first = np.searchsorted(key_end, (row + 1) * stride + start, side="left")
    last = np.searchsorted(key_start, (row + 1) * stride + end, side="right")
    count = np.maximum(last - first, 0)
    ea = np.repeat(np.arange(len(row)), count)
    eb = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count) + np.repeat(first, count)
    roots = _roots(len(row), ea, eb)
    _, run_label = np.unique(roots, return_inverse=True)
    length = end - start
    cells = np.repeat(row * w + start - np.cumsum(length) + length, length) + np.arange(int(length.sum()))
    out.reshape(-1)[cells] = np.repeat(run_label.ravel(), length)
    return out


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
    return ~disk_dilate(~mask, radius_cells)


def close(mask: np.ndarray, radius: float) -> np.ndarray:
    """Morphological closing by a disc of ``radius`` m: fills gaps up to 2 * radius, keeps the outline."""
    return erode(disk_dilate(mask, radius / CELL), radius / CELL) | mask


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` plus every region of ~mask that does not touch the grid border."""
    lab = label(~mask)
    border = np.unique(np.r_[lab[0], lab[-1], lab[:, 0], lab[:, -1]])
    return mask | ((lab >= 0) & ~np.isin(lab, border))
