"""The offline ``builtin`` backend: a geometric analyst that answers from measurements of a node's cloud.

It never guesses semantics. It measures what a point cloud can show - floor and ceiling heights,
the extent of the area, free floor, objects standing on the floor (size, posture, shape), and the
narrowest gap a robot's path through the area offers - and answers a small vocabulary of geometric
questions from those numbers (``VOCABULARY``). Colour, text, material and object identity are out of
reach (``CANNOT_ANSWER``); such questions get ``found=None`` and the measurement summary.

The steps of ``measure``:
  1. Drop non-finite points and isolated outliers.
  2. Find horizontal surfaces: z-histogram peaks of points outside wall-like columns; the lowest wide
     one is the floor (a plane is fitted to it), the highest wide one >= 1.6 m above it the ceiling.
  3. Grid the points in a height band above the floor (5 cm cells); remove structure: cells whose
     column reaches wall height, long straight lines (Hough), thin fragments beside them.
  4. Label the remaining cells into objects and measure each (footprint, height, posture, shape);
     split rows of touching columns; mark objects outside the node's own room/corridor (beyond walls,
     through door openings) as ``in_node_area=False``: answers count only the node's own.
  5. Clearance: the widest path across the observed floor along its main axis (largest disc that
     travels from one end to the other without touching an obstacle point); passable if >= robot width.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from datagraph_cli.types import Answer, NodeSnapshot

CELL = 0.05  # m, object / clearance grid
COLUMN_CELL = 0.10  # m, grid for telling wall-like columns from open floor
BAND_BOTTOM = 0.08  # m above the floor: lower points are floor (noise, tilt)
WALL_HEIGHT = 2.1  # m above the floor: a column reaching this high is structure, not an object
WALL_MIN_LENGTH = 2.4  # m: straight runs at least this long are walls (a lying person is <= 2.1 m)
THIN = 0.25  # m: thin sparse footprints beside structure are wall remnants (as is anything >= 1.9 m high there)
PANEL_WIDTH = 0.3  # m: thin, >= 0.9 m long and >= 1 m high footprints are wall segments
# (a box taller than the sensor shows only its facing side: a thin footprint alone is no wall)
WALL_BAND = 0.22  # m either side of a fitted wall line: wall (thickened by noise and drift)
WALL_EXTEND = 0.4  # m: wall lines are prolonged this far past their ends (corners, jambs)
BOUNDARY = 0.3  # m: components with most cells this close to never-observed space are walls
BOUNDARY_WIDTH = 0.35  # m: ... if they are this thin (what hides the space behind a box is the box)
MIN_CEILING_ABOVE_FLOOR = 1.6  # m
AREA_CUT = 0.55  # m: openings narrower than 2 x this (doors) separate the node's area from the next

# Person-sized footprints (slightly wider than a body's, partial lidar views shrink them).
PERSON_LYING = {"length": (1.3, 2.2), "width": (0.25, 0.9), "height": (0.12, 0.65)}
# Standing: free-standing (not touching a wall) and >= 0.2 m deep: a 1.4 m gas cylinder, a door jamb,
# an open door leaf or a pipe are not one.
PERSON_STANDING = {"height": (1.5, 2.05), "length": (0.3, 0.85), "width": (0.2, 0.85)}


# --------------------------------------------------------------------------------------------------
# Measurement model


class ObjectInfo(BaseModel):
    """One object standing on the floor, as measured (lidar sees only its sensor-facing side)."""

    id: int
    centre: list[float]  # [x, y, z] m, odometry frame; z = mid-height
    length: float  # m, longer footprint side
    width: float  # m, shorter footprint side
    height: float  # m above the floor (top of the object)
    yaw_deg: float  # direction of the long side, degrees from +x
    posture: str  # "lying" (long and low), "standing" (tall and narrow) or "block"
    shape: str  # plain-words shape, e.g. "vertical cylinder-like", "low box-like", "box-like"
    person_sized: bool
    n_points: int
    in_node_area: bool = True  # False: seen beyond a wall or through a door opening (another room)
    nearer_node: int | None = None  # in the same open space but nearer this other place: counted there


class Extent(BaseModel):
    xmin: float
    xmax: float
    ymin: float
    ymax: float
    size_x: float
    size_y: float


class Measurements(BaseModel):
    """What ``measure`` found; ``model_dump()`` gives plain JSON. Heights in metres, odometry frame."""

    n_points: int
    position: list[float] | None = None
    floor_z: float | None = None  # floor height (at the node position, else at the cloud centre)
    floor_tilt_deg: float | None = None
    ceiling_z: float | None = None  # None: no ceiling seen
    room_height: float | None = None
    extent: Extent | None = None
    floor_area_seen_m2: float = 0.0  # cells where floor points were measured (ring gaps <= 0.4 m filled)
    free_floor_area_m2: float = 0.0  # of those, cells with nothing standing above them
    objects: list[ObjectInfo] = Field(default_factory=list)
    structure_cells_m2: float = 0.0  # footprint classified as walls / structure
    clearance_m: float | None = None  # narrowest gap on the widest path across the area (see module doc)
    clearance_at: list[float] | None = None  # [x, y] of that bottleneck
    clearance_axis_deg: float | None = None  # direction the path crosses the area, degrees from +x
    passable: bool | None = None
    robot_width_m: float = 0.6
    notes: list[str] = Field(default_factory=list)


# --------------------------------------------------------------------------------------------------
# Small grid helpers (numpy only)


def _shift(a: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    out = np.full_like(a, fill)
    h, w = a.shape
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    out[yd, xd] = a[ys, xs]
    return out


_N8 = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D float array, the same value (the middle one, or the mean of the two
    middle ones) without its overhead: called thousands of times on small arrays."""
    n = len(x)
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2)


def _cov(m: np.ndarray) -> np.ndarray:
    """``np.cov(m)`` of a (2, n) array, n >= 2, the same value (the same operations in the same order)
    without its argument handling: called for every object and object part."""
    x = np.array(m, dtype=np.float64)
    x -= x.mean(axis=1)[:, None]
    c = np.dot(x, x.T.conj())
    c *= np.true_divide(1, x.shape[1] - 1)
    return c


def _dilate(mask: np.ndarray, steps: int = 1) -> np.ndarray:
    out = mask.copy()
    for _ in range(steps):
        grown = out.copy()
        for dy, dx in _N8:
            grown |= _shift(out, dy, dx, False)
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


def _label(mask: np.ndarray) -> np.ndarray:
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


def _column_distance(mask: np.ndarray, cap: int) -> np.ndarray:
    """Per cell, the distance (cells) to the nearest True cell in the same column; > cap where none is that near."""
    h = mask.shape[0]
    # int16 when every intermediate (up to 2h + cap + 1) fits: half the memory traffic of int32.
    dtype = np.int16 if 2 * h + cap + 2 < np.iinfo(np.int16).max else np.int32
    i = np.arange(h, dtype=dtype)[:, None]
    far = dtype(h + cap + 1)
    last = np.maximum.accumulate(np.where(mask, i, -far), axis=0)
    nxt = np.minimum.accumulate(np.where(mask, i, h + far)[::-1], axis=0)[::-1]
    return np.minimum(i - last, nxt - i)


def _sq_distance(mask: np.ndarray, max_cells: float) -> np.ndarray:
    """Squared distance (in cells^2, between cell centres) from every cell to the nearest True cell
    of ``mask``: exact up to ``floor(max_cells)`` cells, +inf beyond. Separable: per column the
    distance to the nearest cell of the column, then per row the lower envelope over <= max_cells shifts.
    The envelope runs on integers (exact; a sentinel above 2 r^2 stands for "none that near"), int16
    when it fits: a quarter of the memory traffic of float64."""
    w = mask.shape[1]
    r = int(np.floor(max_cells))
    none = 2 * r * r + 1  # above any squared distance within r cells along both axes
    dtype = np.int16 if none + r * r < np.iinfo(np.int16).max else np.int64
    g = np.minimum(_column_distance(mask, r), r + 1).astype(dtype)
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


def _disk_dilate(mask: np.ndarray, radius_cells: float) -> np.ndarray:
    """Binary dilation by a disc: every cell within ``radius_cells`` (centre to centre) of a True cell.

    A cell is reached from column x + dx when that column has a True cell within
    floor(sqrt(r^2 - dx^2)) rows: one comparison per distinct half-height and 2r + 1 shifted ORs."""
    r = int(np.floor(radius_cells))
    if r <= 0 or not mask.any():
        return mask.copy()
    w = mask.shape[1]
    g = _column_distance(mask, r)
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


def _remove_outliers(p: np.ndarray, voxel: float = 0.15, min_neighbours: int = 3) -> np.ndarray:
    """Drop points with fewer than ``min_neighbours`` points in their 3x3x3 voxel neighbourhood."""
    if len(p) == 0:
        return p
    v = np.floor(p / voxel).astype(np.int64)
    v -= v.min(axis=0) - 1
    dims = v.max(axis=0) + 2  # a free voxel layer on every side
    key = (v[:, 0] * dims[1] + v[:, 1]) * dims[2] + v[:, 2]
    if int(np.prod(dims)) <= 16_000_000:  # a node snapshot: a dense grid, box-summed axis by axis
        grid = np.bincount(key, minlength=int(np.prod(dims))).reshape(tuple(int(d) for d in dims))
        for axis in range(3):  # each voxel plus its neighbours along the axis (the free layers stay 0)
            total = grid.copy()
            lo, hi = [slice(None)] * 3, [slice(None)] * 3
            lo[axis], hi[axis] = slice(None, -1), slice(1, None)
            total[tuple(hi)] += grid[tuple(lo)]
            total[tuple(lo)] += grid[tuple(hi)]
            grid = total
        return p[grid.ravel()[key] >= min_neighbours]
    uniq, counts = np.unique(key, return_counts=True)  # a huge extent: sparse look-ups
    total = np.zeros(len(p), dtype=np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                k = key + (dx * dims[1] + dy) * dims[2] + dz
                i = np.searchsorted(uniq, k)
                i = np.clip(i, 0, len(uniq) - 1)
                total += np.where(uniq[i] == k, counts[i], 0)
    return p[total >= min_neighbours]


# --------------------------------------------------------------------------------------------------
# Step 2: horizontal surfaces


def _open_columns(p: np.ndarray) -> np.ndarray:
    """True for points in 10 cm columns that are NOT wall-like (walls have points at many levels)."""
    c = np.floor(p[:, :2] / COLUMN_CELL).astype(np.int64)
    c -= c.min(axis=0)
    cid = c[:, 0] * (c[:, 1].max() + 1) + c[:, 1]
    lev = np.floor(p[:, 2] / 0.1).astype(np.int64)
    ncell = int(cid.max()) + 1
    lmin = np.full(ncell, np.iinfo(np.int64).max)
    lmax = np.full(ncell, np.iinfo(np.int64).min)
    np.minimum.at(lmin, cid, lev)
    np.maximum.at(lmax, cid, lev)
    pairs = np.unique(cid * 100000 + (lev - lev.min()))
    pc, pl = pairs // 100000, pairs % 100000 + lev.min()
    inner = (pl >= lmin[pc] + 2) & (pl <= lmax[pc] - 2)
    levels = np.bincount(pc[inner], minlength=ncell)
    return levels[cid] < 3


def _distinct_cells(ij: np.ndarray) -> int:
    """The number of distinct rows of an (N,2) int array: ``len(np.unique(ij, axis=0))`` through one
    int key per row (unique on rows sorts structured items, ~5x slower)."""
    if len(ij) == 0:
        return 0
    lo = ij.min(axis=0)
    span = int(ij[:, 1].max() - lo[1]) + 1
    return len(np.unique((ij[:, 0] - lo[0]) * span + (ij[:, 1] - lo[1])))


def _horizontal_levels(p: np.ndarray) -> list[tuple[float, int]]:
    """Heights of wide horizontal surfaces (z, support), lowest first."""
    z = p[:, 2]
    lo, hi = np.floor(z.min() / 0.03) * 0.03, z.max() + 0.03
    hist, edges = np.histogram(z, bins=np.arange(lo, hi + 0.03, 0.03))
    if len(hist) < 3:
        return [(float(np.median(z)), len(z))]
    sm = np.convolve(hist, [1, 2, 1], mode="same") / 4.0
    thr = max(15.0, 0.02 * len(z))
    out = []
    for i in range(len(sm)):
        if sm[i] < thr or sm[i] < sm[max(i - 1, 0)] or sm[i] < sm[min(i + 1, len(sm) - 1)]:
            continue
        z0 = 0.5 * (edges[i] + edges[i + 1])
        slab = p[np.abs(z - z0) <= 0.05]
        if len(slab) < thr:
            continue
        q = np.percentile(slab[:, :2], [10, 90], axis=0)
        cells = _distinct_cells(np.floor(slab[:, :2] / 0.2).astype(np.int64))
        if (q[1] - q[0]).min() < 0.4 or cells < 10:
            continue
        zm = float(np.median(slab[:, 2]))
        if out and abs(out[-1][0] - zm) < 0.06:  # plateau of one surface
            if len(slab) > out[-1][1]:
                out[-1] = (zm, len(slab))
            continue
        out.append((zm, len(slab)))
    return out


def _fit_floor(p: np.ndarray, z0: float) -> np.ndarray:
    """Plane z = a x + b y + c through the floor points near ``z0``; flat if the fit is implausible."""
    sel = p[np.abs(p[:, 2] - z0) <= 0.06]
    coef = np.array([0.0, 0.0, z0])
    if len(sel) < 30:
        return coef
    for _ in range(3):
        A = np.c_[sel[:, 0], sel[:, 1], np.ones(len(sel))]
        c, *_ = np.linalg.lstsq(A, sel[:, 2], rcond=None)
        r = sel[:, 2] - A @ c
        keep = np.abs(r) <= max(0.02, 2.5 * np.std(r))
        if keep.sum() < 30:
            break
        sel = sel[keep]
        coef = c
    if np.degrees(np.arctan(np.hypot(coef[0], coef[1]))) > 4.0:
        return np.array([0.0, 0.0, float(np.median(sel[:, 2]))])
    return coef


# --------------------------------------------------------------------------------------------------
# Step 3: structure (walls)


def _hough_walls(cells: np.ndarray, heights: np.ndarray, min_length: float) -> tuple[np.ndarray, list, float | None]:
    """Boolean per cell (centres (K,2) m, column heights (K,)): on a wall line; the wall pieces found,
    each (cos, sin, rho, s_lo, s_hi): points with x cos + y sin = rho, s = -x sin + y cos; and the
    walls' main direction (normal angle mod 90, degrees; None without walls).

    A wall line is a straight run >= ``min_length`` (gaps <= 0.25 m), or pieces >= 0.6 m on one line
    whose columns stand >= 0.8 m high (median), with door-sized gaps (<= 1.2 m) between them."""
    on_wall = np.zeros(len(cells), dtype=bool)
    lines: list[tuple[float, float, float, float, float]] = []
    if len(cells) < min_length / CELL * 0.5:
        return on_wall, lines, None
    thetas = np.deg2rad(np.arange(0, 180, 1.0))
    cos, sin = np.cos(thetas), np.sin(thetas)
    rbin = 0.05
    min_votes = int(min_length / CELL * 0.5)
    # Accumulator over (angle, rho) computed once; cells taken by a wall are subtracted from it.
    T = len(thetas)
    proj = np.multiply(cells[:, :1], cos)  # (x cos + y sin) / rbin, in place: (K, 180) float64 is big
    np.add(proj, cells[:, 1:] * sin, out=proj)
    np.divide(proj, rbin, out=proj)
    ri_all = np.rint(proj, out=proj).astype(np.int32)
    del proj
    off = int(ri_all.min())
    nr = int(ri_all.max()) - off + 1
    ri_all -= np.int32(off)
    ri_all += (np.arange(T) * nr).astype(np.int32)
    flat_all = ri_all  # (K, T) accumulator bins of each cell
    acc = np.bincount(flat_all.ravel(), minlength=T * nr)
    meta: list[tuple[int, bool, np.ndarray]] = []  # per piece: angle index, pieces across gaps?, cells
    for _ in range(60):
        free = ~on_wall
        if free.sum() < min_votes:
            break
        best = int(np.argmax(acc))
        t, r = divmod(best, nr)
        if acc[best] < min_votes:
            break
        r += off
        r0 = r * rbin
        d = cells[:, 0] * cos[t] + cells[:, 1] * sin[t] - r0
        near = np.flatnonzero(free & (np.abs(d) <= 0.08))
        if len(near) == 0:
            acc[best] = 0
            continue
        s = -cells[near, 0] * sin[t] + cells[near, 1] * cos[t]
        order = np.argsort(s)
        s, near = s[order], near[order]
        # Runs: gaps <= 0.25 m. A wall continues across door gaps (<= 1.2 m): the runs of a group
        # count together, and only a group spanning min_length can hold a wall.
        starts = np.flatnonzero(np.diff(s, prepend=-np.inf) > 0.25)  # the first cell of each run
        ends = np.append(starts[1:], len(s))
        first_s, last_s = s[starts], s[ends - 1]
        g_first = np.flatnonzero(first_s - np.append(-np.inf, last_s[:-1]) > 1.2)  # first run of each group
        g_last = np.append(g_first[1:], len(starts)) - 1
        long_cells = np.where(last_s - first_s >= 0.6, ends - starts, 0)  # runs that can be wall pieces
        taken: list[np.ndarray] = []  # cells put on a wall now (all of them free before)
        for g0, g1 in zip(g_first, g_last):
            span = last_s[g1] - first_s[g0]
            if span < min_length:
                continue
            if g1 > g0 and long_cells[g0 : g1 + 1].sum() * CELL < 0.5 * min_length:
                continue  # too few cells in runs long enough to count: no wall, whatever their heights
            runs = [(s[a:b], near[a:b]) for a, b in zip(starts[g0 : g1 + 1], ends[g0 : g1 + 1])]
            if len(runs) > 1:
                pieces = [(gs, gi) for gs, gi in runs if gs[-1] - gs[0] >= 0.6 and _median(heights[gi]) >= 0.8]
            else:
                pieces = runs
            covered = sum(len(gs) for gs, _ in pieces) * CELL
            if pieces and covered >= 0.5 * min_length:
                for gs, gi in pieces:
                    if len(gs) * CELL / max(gs[-1] - gs[0], CELL) >= 0.5:
                        on_wall[gi] = True
                        taken.append(gi)
                        rho = _median(cells[gi, 0] * cos[t] + cells[gi, 1] * sin[t])
                        lines.append((float(cos[t]), float(sin[t]), rho, float(gs[0]), float(gs[-1])))
                        meta.append((t, len(runs) > 1, gi))
        if taken:
            acc -= np.bincount(flat_all[np.concatenate(taken)].ravel(), minlength=T * nr)
        else:
            acc[best] = 0  # no wall on this line: do not try it again
    if not lines:
        return on_wall, lines, None
    # Walls of a building run along two perpendicular directions. Pieces joined across gaps on a line
    # off those directions are rows of objects (cylinders, chairs) lined up by chance, not a wall.
    lengths = np.array([ln[4] - ln[3] for ln in lines])
    ang = np.array([mt[0] for mt in meta]) % 90
    votes = np.bincount(ang, weights=lengths, minlength=90)
    votes = votes + np.roll(votes, 1) + np.roll(votes, -1)
    dom = int(np.argmax(votes))
    keep = []
    for k, (t, grouped, gi) in enumerate(meta):
        dev = abs((t - dom + 45) % 90 - 45)
        # off-axis lines: joined pieces, or a shallow diagonal through thick walls and a corner
        if dev > 4 and (grouped or dev < 20):
            on_wall[gi] = False
        else:
            keep.append(lines[k])
    return on_wall, keep, float(dom)


def _door_leaf(o: ObjectInfo, touches: bool, wall_dir: float | None) -> bool:
    """A thin panel >= 0.5 m long and >= 0.9 m high standing out from a wall at right angles (an open
    door leaf, a wall stub): structure."""
    if not touches or wall_dir is None or o.width > PANEL_WIDTH or o.length < 0.5 or o.height < 0.9:
        return False
    dev = abs((o.yaw_deg - wall_dir + 45) % 90 - 45)  # yaw vs the wall normals (mod 90)
    return dev <= 15


def _near_lines(xy: np.ndarray, lines: list, tol: float, extend: float) -> np.ndarray:
    """Boolean per cell centre (K,2): within ``tol`` of a wall piece (``_hough_walls``) prolonged by ``extend``."""
    out = np.zeros(len(xy), dtype=bool)
    for c, s_, rho, lo, hi in lines:
        d = np.abs(xy[:, 0] * c + xy[:, 1] * s_ - rho)
        sv = -xy[:, 0] * s_ + xy[:, 1] * c
        out |= (d <= tol) & (sv >= lo - extend) & (sv <= hi + extend)
    return out


# --------------------------------------------------------------------------------------------------
# Step 4: objects


def _bin_medians(bins: np.ndarray, values: np.ndarray, nb: int, min_count: int) -> np.ndarray:
    """Per bin 0..nb-1 the median of its ``values`` (np.median's value exactly: the middle one, or the
    mean of the two middle ones), NaN for bins with fewer than ``min_count``. One sort, no loop."""
    out = np.full(nb, np.nan)
    counts = np.bincount(bins, minlength=nb)
    ks = np.flatnonzero(counts >= min_count)
    if len(ks) == 0:
        return out
    v = values[np.lexsort((values, bins))]
    starts = np.cumsum(counts) - counts
    n, s = counts[ks], starts[ks]
    out[ks] = (v[s + (n - 1) // 2] + v[s + n // 2]) / 2
    return out


def _split_columns(pts: np.ndarray, h: np.ndarray, context: np.ndarray | None = None) -> list[np.ndarray] | None:
    """Split a tall object along its long side into >= 2 similar columns (a row of cylinders), else None.

    Cuts where the surface facing the sensor recedes by >= 8 cm between two bulges (the gap between
    round columns; ``context`` (M,2): other points around the object, e.g. the wall seen through the
    gaps, count for the surface) or where >= 5 cm along the side holds (almost) no points.
    """
    mu = pts[:, :2].mean(axis=0)
    xy = pts[:, :2] - mu
    _, v = np.linalg.eigh(_cov(xy.T))
    s, t = xy @ v[:, 1], xy @ v[:, 0]
    binw = 0.025
    b = np.floor((s - s.min()) / binw).astype(np.int64)
    nb = int(b.max()) + 1
    hist = np.bincount(b, minlength=nb)
    med = np.median(hist[hist > 0])
    _ds, dt, db = s, t, b
    if context is not None and len(context):
        cxy = context[:, :2] - mu
        cs, ct = cxy @ v[:, 1], cxy @ v[:, 0]
        ok_c = (cs >= s.min()) & (cs < s.min() + nb * binw) & (ct >= t.min() - 0.6) & (ct <= t.max() + 0.6)
        cb = np.floor((cs[ok_c] - s.min()) / binw).astype(np.int64)
        dt, db = np.r_[t, ct[ok_c]], np.r_[b, cb]
    depth = _bin_medians(db, dt, nb, min_count=3)
    ok = np.isfinite(depth)
    if ok.sum() < 6:
        return None
    front = 1.0 if np.median(t) > 0.5 * (t.min() + t.max()) else -1.0  # arcs bulge towards the sensor
    rec = np.where(ok, np.nanmax(front * depth) - front * depth, np.nan)  # recession from the front
    # Cut at bin k (2 <= k < nb - 2) where the recession peaks (the largest within 2 bins) and the
    # surface comes back to the front (< 3 cm) within 6 bins on either side. Bins without a depth
    # take no part (NaN: -inf in the peak test, +inf in the return test).
    cut = np.zeros(nb, dtype=bool)
    if nb >= 5:
        peak = np.lib.stride_tricks.sliding_window_view(np.where(ok, rec, -np.inf), 5).max(axis=1)
        back = np.lib.stride_tricks.sliding_window_view(
            np.concatenate([np.full(6, np.inf), np.where(ok, rec, np.inf), np.full(6, np.inf)]), 6
        ).min(axis=1)
        k = np.arange(2, nb - 2)
        cut[k] = ok[k] & (rec[k] >= 0.08) & (rec[k] >= peak[k - 2]) & (back[k] < 0.03) & (back[k + 7] < 0.03)
    # See-through gaps: (almost) none of the object's own points, and what is seen there (a wall) lies
    # >= 15 cm behind the surface on both sides: separate objects standing side by side.
    own_depth = _bin_medians(b, t, nb, min_count=3)
    see_through = np.zeros(nb, dtype=bool)
    tall_row = float(np.sort(h)[-min(3, len(h))]) >= 1.2  # columns, not chairs (see between their legs)
    for k in range(2, nb - 2 if tall_row else 2):
        if hist[k] > max(2.0, 0.2 * med) or not ok[k]:
            continue
        left, right = own_depth[max(0, k - 4) : k], own_depth[k + 1 : k + 5]
        if not (np.isfinite(left).any() and np.isfinite(right).any()):
            continue
        behind_l = front * (np.nanmedian(left) - depth[k])
        behind_r = front * (np.nanmedian(right) - depth[k])
        if behind_l >= 0.15 and behind_r >= 0.15:
            see_through[k] = True
    cut |= see_through
    sparse = hist <= max(1.0, 0.1 * med)
    for k in range(1, nb - 2):
        if sparse[k] and sparse[k + 1]:
            cut[k] = True
    if not cut.any():
        return None
    seg = np.cumsum(cut)  # segment index per bin; cut bins belong to no segment
    top = float(np.sort(h)[-min(3, len(h))])
    parts = []
    for g in np.unique(seg[~cut]):
        bins = np.flatnonzero((seg == g) & ~cut)
        idx = np.flatnonzero((b >= bins[0]) & (b <= bins[-1]))  # a segment's bins are consecutive
        if len(idx) < 10 or len(bins) * binw < 0.08:
            continue
        if np.sort(h[idx])[-min(3, len(idx))] < 0.6 * top and not see_through.any():
            return None  # parts of different heights: one object (a chair, a desk with a monitor)
        parts.append(idx)
    return parts if len(parts) >= 2 else None


def _describe(length: float, width: float, height: float) -> tuple[str, str, bool]:
    if height >= 1.5 * length:
        posture = "standing"
    elif length >= 2.0 * height:
        posture = "lying"
    else:
        posture = "block"
    if posture == "standing" and length <= 0.6:
        shape = "vertical cylinder-like" if width >= 0.35 * length else "thin vertical panel-like"
    elif posture == "lying":
        shape = "low elongated box-like" if length >= 2.0 * width else "low flat box-like"
    elif posture == "standing":
        shape = "tall box-like"
    else:
        shape = "box-like"

    def within(rng, v):
        return rng[0] <= v <= rng[1]

    person = (
        posture == "lying"
        and within(PERSON_LYING["length"], length)
        and within(PERSON_LYING["width"], width)
        and within(PERSON_LYING["height"], height)
    ) or (
        posture == "standing"
        and within(PERSON_STANDING["height"], height)
        and within(PERSON_STANDING["length"], length)
        and within(PERSON_STANDING["width"], width)
    )
    return posture, shape, bool(person)


def _measure_object(oid: int, pts: np.ndarray, h: np.ndarray, floor_z_at) -> ObjectInfo:
    xy = pts[:, :2]
    mu = xy.mean(axis=0)
    cov = _cov((xy - mu).T) if len(xy) > 2 else np.eye(2)
    w, v = np.linalg.eigh(cov)
    major = v[:, 1]
    rot = np.array([[major[0], -major[1]], [major[1], major[0]]])  # columns: major axis, its normal
    uv = (xy - mu) @ rot
    lo, hi = np.percentile(uv, [1, 99], axis=0)  # robust to a few stray points
    length, width = float(hi[0] - lo[0] + CELL), float(hi[1] - lo[1] + CELL)
    if width > length:
        length, width = width, length
    top = float(np.sort(h)[-min(3, len(h))])  # third-highest: robust to stray points
    mid_uv = 0.5 * (lo + hi)
    cxy = mu + rot @ mid_uv
    posture, shape, person = _describe(length, width, top)
    yaw = float(np.degrees(np.arctan2(major[1], major[0])) % 180.0)
    cz = float(floor_z_at(cxy[None, :])[0] + top / 2)
    return ObjectInfo(
        id=oid,
        centre=[round(float(cxy[0]), 3), round(float(cxy[1]), 3), round(cz, 3)],
        length=round(length, 3),
        width=round(width, 3),
        height=round(top, 3),
        yaw_deg=round(yaw, 1),
        posture=posture,
        shape=shape,
        person_sized=person,
        n_points=int(len(pts)),
    )


# --------------------------------------------------------------------------------------------------
# Step 5: clearance


def _erode(mask: np.ndarray, radius_cells: float) -> np.ndarray:
    return ~_disk_dilate(~mask, radius_cells)


def _close(mask: np.ndarray, radius: float) -> np.ndarray:
    """Morphological closing by a disc of ``radius`` m: fills gaps up to 2 * radius, keeps the outline."""
    return _erode(_disk_dilate(mask, radius / CELL), radius / CELL) | mask


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` plus every region of ~mask that does not touch the grid border."""
    lab = _label(~mask)
    border = np.unique(np.r_[lab[0], lab[-1], lab[:, 0], lab[:, -1]])
    return mask | ((lab >= 0) & ~np.isin(lab, border))


def _clearance(
    floor_seen: np.ndarray, obstacle: np.ndarray, origin: np.ndarray, position: list[float] | None
) -> tuple[float | None, list[float] | None, float | None]:
    """Gap width offered by the widest path across the observed area along its main axis.

    The area is the observed floor and obstacle cells, lidar ring gaps up to 1.2 m closed and enclosed
    unobserved holes (e.g. the blind circle around the sensor) filled; its connected part containing
    the node position (else the largest). A disc of radius r passes if the cells farther than r from
    every obstacle point connect the two ends of that area along its principal axis (cells within
    1.5 r + 0.3 m of the 3rd / 97th percentile of the axis coordinate). The clearance is 2 r + one cell
    for the largest passing r (5 cm steps, capped at 4 m); the robot passes if it is >= its width.
    """
    known = _fill_holes(_close(floor_seen | obstacle, 0.6))
    if (known & ~obstacle).sum() < 50:
        return None, None, None
    lab0 = _label(known)
    main = None
    if position is not None:
        px, py = np.floor((np.asarray(position[:2]) - origin) / CELL + 0.5).astype(int)
        if 0 <= py < known.shape[0] and 0 <= px < known.shape[1] and lab0[py, px] >= 0:
            main = lab0[py, px]
    if main is None:
        main = int(np.argmax(np.bincount(lab0[lab0 >= 0])))
    area = lab0 == main
    region = area & ~obstacle
    iy, ix = np.nonzero(area)
    xy = np.c_[ix, iy].astype(float) * CELL
    mu = xy.mean(axis=0)
    _, v = np.linalg.eigh(_cov((xy - mu).T))
    axis = v[:, 1]
    s_grid = np.full(region.shape, np.nan)
    s_grid[iy, ix] = (xy - mu) @ axis
    s_min, s_max = np.percentile(s_grid[iy, ix], [3, 97])
    if s_max - s_min < 1.0:
        return None, None, None

    radii = np.arange(CELL, 2.0 + 1e-9, CELL)
    # Squared distance to the nearest obstacle, once: a disc of radius r fits where it exceeds r^2.
    obstacle_d2 = _sq_distance(obstacle, radii[-1] / CELL) if obstacle.any() else np.full(obstacle.shape, np.inf)

    def free_of(radius: float) -> np.ndarray:
        rc = radius / CELL
        return ~(obstacle_d2 <= rc * rc) if int(np.floor(rc)) > 0 else ~obstacle

    def passing(radius: float) -> np.ndarray | None:
        ok = region & free_of(radius)
        if not ok.any():
            return None
        lab = _label(ok)
        a = lab[ok & (s_grid <= s_min + 1.5 * radius + 0.3)]
        b = lab[ok & (s_grid >= s_max - 1.5 * radius - 0.3)]
        common = np.intersect1d(a, b)
        return np.isin(lab, common) & ok if len(common) else None

    if passing(radii[0]) is None:
        return 0.0, None, None
    lo, hi = 0, len(radii) - 1  # invariant: radii[lo] passes
    if passing(radii[hi]) is not None:
        lo = hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if passing(radii[mid]) is not None:
            lo = mid
        else:
            hi = mid
    r = radii[lo]
    gap = min(2.0 * r + CELL, 4.0)
    where = None
    if lo < len(radii) - 1:
        # Where: the cross-section (10 cm slices along the axis) whose widest free cell is the narrowest.
        depth = np.zeros(region.shape, dtype=np.int64)
        for k in range(lo + 2):
            depth += region & free_of(radii[k])
        comp = passing(r)
        ry, rx = np.nonzero(comp)
        sv = s_grid[ry, rx]
        margin = 1.5 * r + 0.3
        inner = (sv > s_min + margin) & (sv < s_max - margin)
        if inner.any():
            ry, rx, sv = ry[inner], rx[inner], sv[inner]
            slab = np.floor((sv - sv.min()) / 0.1).astype(np.int64)
            dv = depth[ry, rx]
            best = np.full(slab.max() + 1, -1)
            np.maximum.at(best, slab, dv)
            n_cells = np.bincount(slab, minlength=len(best))
            present = np.flatnonzero(best >= 0)
            tight = present[best[present] == best[present].min()]
            worst = tight[np.argmin(n_cells[tight])]
            cand = np.flatnonzero((slab == worst) & (dv == best[worst]))
            k = cand[len(cand) // 2]
            where = [round(float(origin[0] + rx[k] * CELL), 2), round(float(origin[1] + ry[k] * CELL), 2)]
    axis_deg = float(np.degrees(np.arctan2(axis[1], axis[0])) % 180.0)
    return round(float(gap), 2), where, round(axis_deg, 1)


def _node_area(known: np.ndarray, structure: np.ndarray, origin: np.ndarray, position) -> np.ndarray | None:
    """The room/corridor part the node stands in: the observed area minus walls, cut at openings
    narrower than ~1.1 m (doors) by an erosion of 0.55 m, the part holding the node position grown back."""
    if position is None:
        return None
    region = known & ~_dilate(structure, 1)
    core = _erode(region, AREA_CUT / CELL)
    if not core.any():
        return None
    lab = _label(core)
    px, py = np.floor((np.asarray(position[:2]) - origin) / CELL).astype(int)
    cy, cx = np.nonzero(core)
    d2 = (cx - px) ** 2 + (cy - py) ** 2
    k = int(np.argmin(d2))
    if d2[k] * CELL * CELL > 1.0:
        return None  # the node is not on the observed floor
    return _disk_dilate(lab == lab[cy[k], cx[k]], (AREA_CUT + 0.1) / CELL) & region


def _split_with_other_nodes(objects, area: np.ndarray, origin: np.ndarray, pos, other_nodes) -> None:
    """Hand objects nearer another place of the same open space to that place (duplicate detections)."""
    H, W = area.shape
    rivals = []
    for nid, xyz in other_nodes.items():
        cx, cy = np.floor((np.asarray(xyz[:2], dtype=float) - origin) / CELL).astype(int)
        if 0 <= cx < W and 0 <= cy < H and area[cy, cx]:
            rivals.append((int(nid), np.asarray(xyz[:2], dtype=float)))
    if not rivals:
        return
    own = np.asarray(pos[:2], dtype=float)
    for o in objects:
        if not o.in_node_area:
            continue
        c = np.asarray(o.centre[:2], dtype=float)
        d_own = float(np.linalg.norm(c - own))
        best = min(rivals, key=lambda r: float(np.linalg.norm(c - r[1])))
        if float(np.linalg.norm(c - best[1])) < d_own:
            o.in_node_area = False
            o.nearer_node = best[0]


# --------------------------------------------------------------------------------------------------
# measure


def measure(
    points: np.ndarray,
    position: np.ndarray | None = None,
    *,
    robot_width: float = 0.6,
    robot_height: float = 1.2,
    other_nodes: dict[int, Any] | None = None,
) -> Measurements:
    """Measure a node's cloud ((N,3) odometry frame, z up). Deterministic; ~50 ms for 25k points (one core).

    ``other_nodes`` ({id: position}) are the datagraph's other places nearby. Snapshots overlap, so an
    object near the boundary of two places in the same open space (a corridor) is seen by both; it is
    counted only by the place it is nearest to (a Voronoi split), the other reports it as
    ``nearer_node``. Places beyond walls (not in this node's area) do not compete.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    pos = None if position is None else [float(v) for v in np.asarray(position, dtype=float).ravel()[:3]]
    m = Measurements(n_points=int(len(p)), position=pos, robot_width_m=robot_width)
    if len(p) < 50:
        m.notes.append("too few points to measure")
        return m
    p = _remove_outliers(p)
    if len(p) < 50:
        m.notes.append("too few points to measure after outlier removal")
        return m

    q = np.percentile(p[:, :2], [0.5, 99.5], axis=0)
    m.extent = Extent(
        xmin=round(float(q[0, 0]), 2),
        xmax=round(float(q[1, 0]), 2),
        ymin=round(float(q[0, 1]), 2),
        ymax=round(float(q[1, 1]), 2),
        size_x=round(float(q[1, 0] - q[0, 0]), 2),
        size_y=round(float(q[1, 1] - q[0, 1]), 2),
    )

    # Horizontal surfaces: floor = lowest wide level, ceiling = highest wide level well above it.
    open_pts = p[_open_columns(p)]
    levels = _horizontal_levels(open_pts if len(open_pts) >= 100 else p)
    if not levels:
        m.notes.append("no horizontal floor surface found")
        return m
    coef = _fit_floor(open_pts if len(open_pts) >= 100 else p, levels[0][0])

    def floor_z_at(xy: np.ndarray) -> np.ndarray:
        return xy[:, 0] * coef[0] + xy[:, 1] * coef[1] + coef[2]

    ref = np.array([pos[:2]]) if pos else p[:, :2].mean(axis=0, keepdims=True)
    floor_z = float(floor_z_at(ref)[0])
    m.floor_z = round(floor_z, 3)
    m.floor_tilt_deg = round(float(np.degrees(np.arctan(np.hypot(coef[0], coef[1])))), 2)
    h = p[:, 2] - floor_z_at(p[:, :2])
    for zc, _n in reversed(levels[1:]):
        hc = zc - floor_z
        if hc < MIN_CEILING_ABOVE_FLOOR:
            break
        if np.mean(h > hc + 0.15) <= 0.02:  # nothing substantial above a ceiling
            m.ceiling_z = round(float(zc), 3)
            m.room_height = round(float(hc), 3)
            break
    ceil_h = m.room_height

    # Grid (5 cm) of the area.
    origin = p[:, :2].min(axis=0) - 2 * CELL
    ij = np.floor((p[:, :2] - origin) / CELL).astype(np.int64)
    W, H = int(ij[:, 0].max()) + 3, int(ij[:, 1].max()) + 3

    def grid(sel: np.ndarray) -> np.ndarray:
        g = np.zeros((H, W), dtype=bool)
        g[ij[sel, 1], ij[sel, 0]] = True
        return g

    floor_seen = grid(np.abs(h) <= 0.05)
    wall_h = WALL_HEIGHT if ceil_h is None else min(WALL_HEIGHT, ceil_h - 0.3)
    top_band = 2.5 if ceil_h is None else ceil_h - 0.15
    band = (h >= BAND_BOTTOM) & (h <= top_band)
    occupied = grid(band)
    colmax = np.full((H, W), -np.inf)
    np.maximum.at(colmax, (ij[band, 1], ij[band, 0]), h[band])
    tall = occupied & (colmax >= wall_h)

    # Structure: tall columns, long straight runs, thin fragments beside them.
    cy, cx = np.nonzero(occupied)
    centres = np.c_[cx, cy] * CELL
    structure = tall.copy()
    on_line, lines, wall_dir = _hough_walls(centres, colmax[cy, cx], WALL_MIN_LENGTH)
    structure[cy[on_line], cx[on_line]] = True
    # Walls are seen 10-20 cm thick (range noise, drift between visits) and broken at corners and
    # door jambs: everything within WALL_BAND of a wall line (extended WALL_EXTEND past its ends,
    # through corners) is wall too.
    band_cells = _near_lines(centres, lines, WALL_BAND, WALL_EXTEND)
    structure[cy[band_cells], cx[band_cells]] = True
    candidates = occupied & ~structure
    lab = _label(_dilate(candidates, 2)) if candidates.any() else np.full((H, W), -1)  # gaps <= 0.2 m
    lab = np.where(candidates, lab, -1)
    near_structure = _dilate(structure, 2)
    # Never-observed space: beyond the walls. Cells next to it are the boundary of the observed area.
    known = _fill_holes(_close(floor_seen | occupied, 0.6))
    near_unknown = _disk_dilate(~known, BOUNDARY / CELL)

    pt_lab = np.where(band, lab[ij[:, 1], ij[:, 0]], -1)
    ctx_pool = np.flatnonzero(band & (h >= 0.3))  # what a row of columns is split against (split below)
    ctx_x, ctx_y = p[ctx_pool, 0], p[ctx_pool, 1]
    objects: list[ObjectInfo] = []
    cell_counts = np.bincount(lab[lab >= 0])
    point_counts = np.bincount(pt_lab[pt_lab >= 0], minlength=len(cell_counts))
    for comp in np.flatnonzero(cell_counts):
        if point_counts[comp] < 12 or cell_counts[comp] < 3:
            continue
        sel = pt_lab == comp
        obj = _measure_object(0, p[sel], h[sel], floor_z_at)
        if obj.height < 0.12:
            continue  # floor bump, cable, noise
        comp_mask = lab == comp
        touches = bool((comp_mask & near_structure).any())
        if touches and (obj.height >= 1.9 or (obj.width <= THIN and (obj.n_points < 60 or obj.height >= 1.8))):
            structure |= comp_mask  # a remnant of the wall beside it (door jamb, sparse wall bit)
            continue

        def split(idx: np.ndarray, o: ObjectInfo) -> list[np.ndarray] | None:
            if o.height < 0.8 or o.length < 0.45:
                return None
            # Context: band points >= 0.3 m high within 0.6 m of the object's box, not its own.
            (x0, y0), (x1, y1) = p[idx, :2].min(axis=0) - 0.6, p[idx, :2].max(axis=0) + 0.6
            ctx = ctx_pool[(ctx_x >= x0) & (ctx_x <= x1) & (ctx_y >= y0) & (ctx_y <= y1)]
            ctx = ctx[~np.isin(ctx, idx)]
            return _split_columns(p[idx], h[idx], p[ctx])

        boundary = near_unknown[comp_mask].mean() >= 0.5 and obj.height >= 1.0 and obj.width <= BOUNDARY_WIDTH
        if boundary or _door_leaf(obj, touches, wall_dir):
            structure |= comp_mask  # the outer boundary of what was observed (walls), or a door leaf
            continue
        parts = split(np.flatnonzero(sel), obj)
        if parts is not None:  # a row of columns standing close together (cylinders, posts)
            todo, depth = [np.flatnonzero(sel)[k] for k in parts], 0
            while todo and depth < 4:  # parts may be rows themselves (the first cut was across them)
                nxt = []
                for idx in todo:
                    part = _measure_object(0, p[idx], h[idx], floor_z_at)
                    sub = split(idx, part)
                    if sub is not None and depth < 3:
                        nxt.extend(idx[k] for k in sub)
                        continue
                    part.person_sized = part.person_sized and not (touches and part.posture == "standing")
                    objects.append(part)
                todo, depth = nxt, depth + 1
            continue
        if obj.width <= PANEL_WIDTH and obj.length >= 0.9 and obj.height >= 1.0:
            structure |= comp_mask  # a wall segment too short for the line finder (between doors)
            continue
        if obj.posture == "standing" and touches:
            obj.person_sized = False  # door jambs, pilasters, pipes and panels on walls look the same
        objects.append(obj)
    objects.sort(key=lambda o: (round(o.centre[0], 1), round(o.centre[1], 1)))
    area = _node_area(known, structure, origin, pos)
    for i, o in enumerate(objects):
        o.id = i
        if area is not None:
            cx_, cy_ = np.floor((np.asarray(o.centre[:2]) - origin) / CELL).astype(int)
            y0, y1, x0, x1 = max(cy_ - 2, 0), cy_ + 3, max(cx_ - 2, 0), cx_ + 3
            o.in_node_area = bool(area[y0:y1, x0:x1].any())
    if area is not None and other_nodes:
        _split_with_other_nodes(objects, area, origin, pos, other_nodes)
    m.objects = objects
    m.structure_cells_m2 = round(float(structure.sum()) * CELL * CELL, 2)

    # Floor area and clearance (obstacles: anything up to robot height).
    filled = _close(floor_seen, 0.2)  # lidar ring gaps up to 0.4 m
    # Obstacles for the robot: cells with points up to robot height; lone points (stray returns) skipped.
    low = (h >= BAND_BOTTOM) & (h <= robot_height)
    counts = np.zeros((H, W), dtype=np.int64)
    np.add.at(counts, (ij[low, 1], ij[low, 0]), 1)
    obstacle = counts > 0
    neighbours = sum(_shift(obstacle, dy, dx, False).astype(np.int64) for dy, dx in _N8)
    obstacle &= (counts >= 2) | (neighbours >= 1)
    m.floor_area_seen_m2 = round(float(filled.sum()) * CELL * CELL, 2)
    m.free_floor_area_m2 = round(float((filled & ~_dilate(obstacle, 1)).sum()) * CELL * CELL, 2)
    gap, where, axis_deg = _clearance(floor_seen, obstacle, origin + CELL / 2, pos)
    m.clearance_m, m.clearance_at, m.clearance_axis_deg = gap, where, axis_deg
    if gap is not None:
        m.passable = bool(gap >= robot_width)
    else:
        m.notes.append("too little floor seen to measure a clearance")
    if ceil_h is None:
        m.notes.append("no ceiling seen")
    return m


# --------------------------------------------------------------------------------------------------
# Text


def _f(v: float | None, unit: str = "m") -> str:
    return "?" if v is None else f"{v:.2f} {unit}"


def summary_text(m: Measurements) -> str:
    """A short factual text of the measurements (also the text part real LMMs receive)."""
    if m.floor_z is None:
        return f"Point cloud of {m.n_points} points; {'; '.join(m.notes) or 'nothing measurable'}."
    parts = [f"Measured from {m.n_points} lidar points (heights above the floor)."]
    if m.extent:
        parts.append(f"Area seen: {m.extent.size_x:.1f} x {m.extent.size_y:.1f} m.")
    if m.room_height is not None:
        parts.append(f"Ceiling {m.room_height:.2f} m above the floor.")
    else:
        parts.append("No ceiling seen.")
    parts.append(f"Floor seen {m.floor_area_seen_m2:.1f} m2, free of objects {m.free_floor_area_m2:.1f} m2.")
    here = [o for o in m.objects if o.in_node_area]
    beyond = len(m.objects) - len(here)
    if here:
        desc = []
        for o in sorted(here, key=lambda o: -o.n_points)[:5]:
            tag = ", person-sized" if o.person_sized else ""
            desc.append(f"{o.shape} {o.length:.2f}x{o.width:.2f} m, {o.height:.2f} m high ({o.posture}{tag})")
        more = f" (+{len(here) - 5} more)" if len(here) > 5 else ""
        parts.append(f"{len(here)} object(s) on the floor here: " + "; ".join(desc) + more + ".")
    else:
        parts.append("No objects on the floor here.")
    if beyond:
        parts.append(f"{beyond} more seen beyond walls or door openings, or nearer another place.")
    if m.clearance_m is not None:
        verdict = "passable" if m.passable else "too narrow"
        parts.append(
            f"Narrowest gap on the way through: {m.clearance_m:.2f} m ({verdict} for a {m.robot_width_m:.2f} m robot)."
        )
    text = " ".join(parts)
    return text if len(text) <= 800 else text[:797] + "..."


# --------------------------------------------------------------------------------------------------
# Question vocabulary

_NUM = r"(\d+(?:[.,]\d+)?)\s*(mm|cm|m|metres?|meters?)\b"
_UNITS = {"mm": 0.001, "cm": 0.01}

# (pattern, description): matched in this order, case-insensitive; the README prints this table.
VOCABULARY: list[tuple[str, str]] = [
    (
        r"\b(colou?rs?|red|green|blue|yellow|orange|white|black|text|signs?|labels?|read|writ\w*|materials?|"
        r"made of|temperature|hot|cold|smell\w*|sounds?|brand|open|closed|damaged?|leak\w*|fire|smoke|lights?)\b",
        "not answerable from geometry (colour, text, material, state): found=None and the measurements",
    ),
    (
        r"\b(person|persons|people|human|body|bodies|casualt\w*|victims?|someone|somebody|injured|man|woman)\b",
        "person-sized objects: lying (length 1.3-2.2 m, width 0.25-0.9 m, height 0.12-0.65 m) or standing "
        "(height 1.5-2.05 m, footprint 0.3-0.85 x >= 0.2 m, free-standing); 'lying'/'floor' or 'standing' narrows it",
    ),
    (
        r"\bceilings?\b",
        "ceiling height above the floor; 'ceiling lower/higher than X m' compares (found=None if no ceiling seen)",
    ),
    (
        r"(taller|higher|bigger|larger|wider|longer|shorter|lower|smaller|narrower|over|above|under|below|"
        r"more than|less than|exceed\w*)\s+(than\s+)?" + _NUM,
        "objects compared by size: taller/higher (height), wider/longer (footprint length), "
        "bigger/larger (largest dimension); shorter/lower/smaller/narrower for the reverse",
    ),
    (
        r"\bpassable|\bpass\b|get through|drive through|go through|traversable|blocked|block|obstruct|clearance|"
        r"gap|narrow|fit through|wide enough",
        "narrowest gap on the widest path through the area and whether a robot of the configured width passes",
    ),
    (
        r"\b(cylinder|column|pole|pillar|post|pipe|tank|bottle|barrel|box|boxes|crate|cube)s?\b",
        "objects of that SHAPE (vertical cylinder-like, box-like); identity (gas cylinder vs pipe) is not verifiable",
    ),
    (
        r"\b(obstacles?|objects?|things?|items?|clutter|debris|anything|something|stuff|how many|count|furniture)\b",
        "objects standing on the floor (not walls): whether there are any and how many, with sizes",
    ),
    (
        r"\b(rooms?|floor area|area|space|size|how big|how large|dimensions?|extent|floor)\b",
        "size of the area seen (x/y extent), floor area seen and free, ceiling height",
    ),
]

CANNOT_ANSWER = (
    "colour, text and signs, material, temperature, open/closed or damaged states, and object identity "
    "(it can say 'vertical cylinder-like object 1.40 m high, 0.25 m across' but not whether it is a gas "
    "cylinder or a pipe); objects merge when they touch, and lidar sees only the sensor-facing side"
)

_COMPILED = [re.compile(p, re.IGNORECASE) for p, _ in VOCABULARY]


def _metres(value: str, unit: str) -> float:
    return float(value.replace(",", ".")) * _UNITS.get(unit.lower(), 1.0)


def _obj_line(o: ObjectInfo) -> str:
    x, y, _ = o.centre
    return (
        f"object {o.id} at ({x:.1f}, {y:.1f}): {o.shape}, {o.length:.2f} x {o.width:.2f} m footprint, "
        f"{o.height:.2f} m high, {o.posture}{', person-sized' if o.person_sized else ''}"
    )


def answer_question(question: str, m: Measurements) -> tuple[str, bool | None, dict[str, Any]]:
    """Answer ``question`` from the measurements: (text, found, details). See ``VOCABULARY``."""
    q = question.strip()
    summary = summary_text(m)
    if m.floor_z is None:
        return f"Cannot measure this node: {summary}", None, {"topic": "unmeasurable"}
    hit = next((i for i, rx in enumerate(_COMPILED) if rx.search(q)), None)
    topic = (
        [
            "unanswerable",
            "person",
            "ceiling",
            "size",
            "clearance",
            "shape",
            "objects",
            "room",
        ][hit]
        if hit is not None
        else None
    )

    if topic in (None, "unanswerable"):
        why = "that is not measurable from geometry" if topic else "the question is outside its vocabulary"
        return (
            f"The builtin analyst can only answer geometric questions ({why}). Measurements: {summary}",
            None,
            {"topic": topic or "unknown"},
        )

    objs = [o for o in m.objects if o.in_node_area]  # beyond walls / through doors: another node's
    beyond = [o for o in m.objects if not o.in_node_area]
    if topic == "person":
        ql = q.lower()
        want = (
            "lying"
            if re.search(r"lying|lie|floor|ground|down|fallen", ql)
            else ("standing" if re.search(r"standing|stand|upright", ql) else None)
        )
        hits = [o for o in objs if o.person_sized and (want is None or o.posture == want)]
        ids = [o.id for o in hits]
        if hits:
            text = (
                f"{len(hits)} person-sized object(s): "
                + "; ".join(_obj_line(o) for o in hits)
                + ". Geometry only: it has the size and posture of a person, identity is not verifiable."
            )
        else:
            text = f"No person-sized object{' ' + want if want else ''} measured among {len(objs)} object(s) here."
        far = [o for o in beyond if o.person_sized and (want is None or o.posture == want)]
        if far:
            text += (
                " Seen nearby but counted elsewhere: "
                + "; ".join(
                    _obj_line(o)
                    + (
                        f" (nearer node {o.nearer_node})"
                        if o.nearer_node is not None
                        else " (beyond a wall or door opening)"
                    )
                    for o in far
                )
                + "."
            )
        return text, bool(hits), {"topic": topic, "posture": want, "object_ids": ids, "beyond_ids": [o.id for o in far]}

    if topic == "ceiling":
        cmp = re.search(r"(lower|less|below|under|smaller|higher|more|above|over|greater)\s+(than\s+)?" + _NUM, q, re.I)
        if m.room_height is None:
            return "No ceiling was seen in this node's points, so its height is unknown.", None, {"topic": topic}
        if cmp:
            limit = _metres(cmp.group(3), cmp.group(4))
            lower = cmp.group(1).lower() in ("lower", "less", "below", "under", "smaller")
            res = m.room_height < limit if lower else m.room_height > limit
            return (
                f"The ceiling is {m.room_height:.2f} m above the floor: "
                f"{'yes' if res else 'no'}, it is {'' if res else 'not '}{'lower' if lower else 'higher'} than {limit:.2f} m.",
                bool(res),
                {"topic": topic, "room_height": m.room_height, "limit_m": limit},
            )
        return (
            f"The ceiling is {m.room_height:.2f} m above the floor.",
            True,
            {"topic": topic, "room_height": m.room_height},
        )

    if topic == "size":
        mt = _COMPILED[3].search(q)
        word = mt.group(1).lower()
        limit = _metres(mt.group(3), mt.group(4))
        smaller = word in ("shorter", "lower", "smaller", "narrower", "under", "below", "less than")
        if word in ("taller", "higher", "shorter", "lower", "over", "above", "under", "below"):
            dim = "height"
        elif word in ("wider", "longer", "narrower"):
            dim = "length"
        else:
            dim = "largest dimension"

        def value(o: ObjectInfo) -> float:
            return o.height if dim == "height" else o.length if dim == "length" else max(o.height, o.length)

        hits = [o for o in objs if (value(o) < limit if smaller else value(o) > limit)]
        rel = "smaller" if smaller else "larger"
        if hits:
            text = (
                f"{len(hits)} object(s) with {dim} {rel} than {limit:.2f} m: "
                + "; ".join(_obj_line(o) for o in hits)
                + "."
            )
        else:
            text = f"No object with {dim} {rel} than {limit:.2f} m among {len(objs)} object(s)."
        return (
            text,
            bool(hits),
            {"topic": topic, "dimension": dim, "limit_m": limit, "object_ids": [o.id for o in hits]},
        )

    if topic == "clearance":
        if m.clearance_m is None:
            return "Too little floor was seen to measure a clearance here. " + summary, None, {"topic": topic}
        asks_blocked = bool(re.search(r"block|obstruct", q, re.I))
        asks_gap = bool(re.search(r"gap|narrow|clearance", q, re.I)) and not re.search(
            r"pass|fit|through|enough", q, re.I
        )
        at = f" at ({m.clearance_at[0]:.1f}, {m.clearance_at[1]:.1f})" if m.clearance_at else ""
        text = (
            f"The narrowest gap on the widest path through the area is {m.clearance_m:.2f} m{at}; a robot "
            f"{m.robot_width_m:.2f} m wide {'can' if m.passable else 'cannot'} pass."
        )
        found = True if asks_gap else (not m.passable if asks_blocked else m.passable)
        return text, bool(found), {"topic": topic, "clearance_m": m.clearance_m, "passable": m.passable}

    if topic == "shape":
        ql = q.lower()
        if re.search(r"box|crate|cube", ql):
            hits = [o for o in objs if "box" in o.shape]
            kind = "box-like"
        else:
            hits = [o for o in objs if o.shape == "vertical cylinder-like"]
            kind = "vertical cylinder-like"
        if hits:
            text = (
                f"{len(hits)} {kind} object(s): "
                + "; ".join(_obj_line(o) for o in hits)
                + ". Shape only: what the objects are (e.g. gas cylinder or pipe) is not verifiable from geometry."
            )
        else:
            text = f"No {kind} object measured among {len(objs)} object(s)."
        return text, bool(hits), {"topic": topic, "shape": kind, "object_ids": [o.id for o in hits]}

    if topic == "objects":
        if objs:
            text = (
                f"{len(objs)} object(s) on the floor: "
                + "; ".join(_obj_line(o) for o in objs[:8])
                + (f" (+{len(objs) - 8} more)." if len(objs) > 8 else ".")
            )
        else:
            text = "No objects on the floor here (walls excluded)."
        if beyond:
            text += f" {len(beyond)} more seen beyond walls or door openings (not counted)."
        return (
            text,
            bool(objs),
            {
                "topic": topic,
                "count": len(objs),
                "object_ids": [o.id for o in objs],
                "beyond_ids": [o.id for o in beyond],
            },
        )

    # room
    e = m.extent
    text = (
        f"The area seen is {e.size_x:.1f} x {e.size_y:.1f} m; floor seen {m.floor_area_seen_m2:.1f} m2 "
        f"({m.free_floor_area_m2:.1f} m2 free); "
        + (f"ceiling {m.room_height:.2f} m high." if m.room_height is not None else "no ceiling seen.")
    )
    return text, True, {"topic": "room", "size_x": e.size_x, "size_y": e.size_y, "floor_area_m2": m.floor_area_seen_m2}


# --------------------------------------------------------------------------------------------------
# Backend


class BuiltinBackend:
    """Offline backend: answers each node from ``measure`` + ``answer_question``. Deterministic."""

    name = "builtin"
    model = "geometric-analyst-1"
    prompt_version = "1"

    def __init__(self, model: str = "geometric-analyst-1", robot_width: float = 0.6, robot_height: float = 1.2):
        self.model = model
        self.robot_width = float(robot_width)
        self.robot_height = float(robot_height)
        self._cache: dict[str, Measurements] = {}

    def measure(self, snapshot: NodeSnapshot) -> Measurements:
        key = snapshot.content_hash
        if key and key in self._cache:
            return self._cache[key]
        m = measure(
            snapshot.points,
            snapshot.position,
            robot_width=self.robot_width,
            robot_height=self.robot_height,
            other_nodes=snapshot.extra.get("nearby_nodes"),
        )
        if key:
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = m
        return m

    def answer(self, snapshot: NodeSnapshot, question: str) -> Answer:
        m = self.measure(snapshot)
        text, found, details = answer_question(question, m)
        return Answer(
            answer=text,
            found=found,
            backend=self.name,
            model=self.model,
            details={**details, "measurements": m.model_dump()},
        )
