"""The floor and the ceiling of a point cloud: the one estimator the analyst, the renderer and the
segmenter share, so that the heights an LMM sees in a node's views are the heights its summary states.

Rules (``estimate_floor``):
  1. The floor and the ceiling are wide horizontal surfaces: peaks of the z histogram (3 cm bins,
     smoothed 1-2-1) holding at least 2 % of the points (and 15), whose points (within 5 cm of the
     peak) spread over at least 0.4 m along x and y (10th-90th percentile) and ten 20 cm cells.
     A table top is as flat as a floor, hence the spread; a wall's foot is no surface, hence the cells.
  2. Walls put points at every height and would fill the histogram between the surfaces: points in
     wall-like 10 cm columns (at least three occupied 10 cm levels strictly inside their span) are
     left out, unless fewer than 100 points remain.
  3. The floor is the lowest such surface, fitted as a plane z = a x + b y + c through its points
     (three passes, each dropping residuals beyond max(2 cm, 2.5 sigma)): odometry frames tilt a
     little and drift, so over a 10 m snapshot the floor's z changes by centimetres. A fit steeper
     than ``MAX_TILT_DEG`` is no floor (a ramp, stairs): the floor is then flat at the surface's median.
  4. The ceiling is the highest surface at least ``MIN_ROOM_HEIGHT`` above the floor with (almost)
     nothing above it (at most 2 % of the points more than 15 cm higher: not a shelf under a roof).
     Outdoors, or with beams that never reach the ceiling, there is none.

Heights are measured from the floor plane; points less than ``FLOOR_BAND`` above it are the floor.
The cloud should be cleaned first (``geometry.cloud``): the histogram counts points, and so would
count stray returns.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from datagraph_cli.geometry.cloud import finite_points, remove_outliers

FLOOR_BAND = 0.08  # m: points lower than this above the floor plane are floor (range noise of 1-2 cm,
# what a plane leaves of a sagging or drifting floor, mats and cables); objects begin above it
MIN_ROOM_HEIGHT = 1.6  # m: a ceiling is at least this far above the floor; wide surfaces lower than
# that are furniture (tables 0.75 m, counters 0.9 m) and the lowest rooms people stand in are ~2 m
MAX_TILT_DEG = 4.0  # degrees: odometry tilts a floor by a degree or two; steeper is a ramp, not drift
MIN_POINTS = 50  # points: fewer show no surface worth the name

LEVEL_BIN = 0.03  # m: z histogram bin (range noise is 1-2 cm)
LEVEL_SLAB = 0.05  # m either side of a peak: the points of that surface
LEVEL_MERGE = 0.06  # m: peaks closer than this are one surface's plateau (the fuller one stays)
MIN_LEVEL_FRACTION = 0.02  # of the points, and at least MIN_LEVEL_POINTS, for a peak to be a surface
MIN_LEVEL_POINTS = 15
MIN_LEVEL_SPREAD = 0.4  # m: 10th-90th percentile span of a surface along x and y
LEVEL_CELL = 0.2  # m: a surface covers at least MIN_LEVEL_CELLS cells of this size
MIN_LEVEL_CELLS = 10
COLUMN_CELL = 0.10  # m: the columns told apart as wall-like or open
COLUMN_LEVEL = 0.10  # m: the height levels counted in a column
PLANE_BAND = 0.06  # m either side of the floor surface: the points the plane is fitted to
CEILING_CLEAR = 0.15  # m above a ceiling: at most CEILING_CLEAR_FRACTION of the points are higher
CEILING_CLEAR_FRACTION = 0.02


@dataclass(frozen=True)
class Floor:
    """A floor plane z = a x + b y + c, and the ceiling level above it if one was seen.

    ``z`` is the floor's height at the reference point ``estimate_floor`` was given (the node position,
    else the cloud's centre); ``room_height`` is the ceiling's height above the floor there."""

    a: float
    b: float
    c: float
    z: float
    ceiling_z: float | None = None
    room_height: float | None = None

    @property
    def tilt_deg(self) -> float:
        """The plane's tilt from horizontal, degrees."""
        return float(np.degrees(np.arctan(np.hypot(self.a, self.b))))

    def z_at(self, xy: np.ndarray) -> np.ndarray:
        """The floor's z under (N,2) points."""
        return xy[:, 0] * self.a + xy[:, 1] * self.b + self.c

    def heights_above(self, points: np.ndarray) -> np.ndarray:
        """Heights (m) of (N,3) points above the floor plane."""
        return points[:, 2] - self.z_at(points[:, :2])


def estimate_floor(points: np.ndarray, at: Sequence[float] | np.ndarray | None = None) -> Floor | None:
    """The floor (and ceiling) of a cleaned (N,3) cloud, z up; None without a wide horizontal surface.

    ``at`` (x, y[, z]): where ``Floor.z`` and ``Floor.room_height`` are reported (default: the centre
    of the points). See the module docstring for the rules."""
    p = points
    if len(p) < MIN_POINTS:
        return None
    open_pts = p[_open_columns(p)]
    surfaces = open_pts if len(open_pts) >= 100 else p
    levels = _horizontal_levels(surfaces)
    if not levels:
        return None
    a, b, c = (float(v) for v in _fit_plane(surfaces, levels[0][0]))
    plane = Floor(a, b, c, 0.0)
    if at is None:
        ref = p[:, :2].mean(axis=0, keepdims=True)
    else:
        ref = np.asarray(at, dtype=float).ravel()[None, :2]
    z = float(plane.z_at(ref)[0])
    h = plane.heights_above(p)
    for zc, _n in reversed(levels[1:]):
        above = zc - z
        if above < MIN_ROOM_HEIGHT:
            break
        if np.mean(h > above + CEILING_CLEAR) <= CEILING_CLEAR_FRACTION:
            return Floor(a, b, c, z, float(zc), float(above))
    return Floor(a, b, c, z)


def floor_or_lowest(points: np.ndarray, at: Sequence[float] | np.ndarray | None = None) -> Floor:
    """The floor to measure heights from, whatever the cloud: ``estimate_floor`` of the cleaned
    points, else (no wide horizontal surface) flat at the lowest points: the 2nd percentile of z, so
    that a stray return below the floor does not set it (0 without points)."""
    floor = estimate_floor(remove_outliers(finite_points(points)), at)
    if floor is not None:
        return floor
    z = finite_points(points)[:, 2]
    lowest = float(np.percentile(z, 2)) if len(z) else 0.0
    return Floor(0.0, 0.0, lowest, lowest)


def _open_columns(p: np.ndarray) -> np.ndarray:
    """True for points in 10 cm columns that are NOT wall-like (rule 2)."""
    c = np.floor(p[:, :2] / COLUMN_CELL).astype(np.int64)
    c -= c.min(axis=0)
    cid = c[:, 0] * (c[:, 1].max() + 1) + c[:, 1]
    lev = np.floor(p[:, 2] / COLUMN_LEVEL).astype(np.int64)
    lev -= lev.min()
    span = int(lev.max()) + 1
    # The occupied (column, level) pairs, sorted by column then level: a column's first and last
    # pair hold its lowest and highest level.
    pc, pl = np.divmod(np.unique(cid * span + lev), span)
    first = np.flatnonzero(np.diff(pc, prepend=-1))
    size = np.diff(first, append=len(pc))
    lowest, highest = np.repeat(pl[first], size), np.repeat(pl[first + size - 1], size)
    inner = (pl >= lowest + 2) & (pl <= highest - 2)
    levels = np.bincount(pc[inner], minlength=int(cid.max()) + 1)
    return levels[cid] < 3


def _distinct_cells(ij: np.ndarray) -> int:
    """The number of distinct rows of an (N,2) int array: ``len(np.unique(ij, axis=0))`` through one
    int key per row (``unique`` on rows sorts structured items instead of ints)."""
    if len(ij) == 0:
        return 0
    lo = ij.min(axis=0)
    span = int(ij[:, 1].max() - lo[1]) + 1
    return len(np.unique((ij[:, 0] - lo[0]) * span + (ij[:, 1] - lo[1])))


def _horizontal_levels(p: np.ndarray) -> list[tuple[float, int]]:
    """Heights of wide horizontal surfaces (z, points), lowest first (rule 1)."""
    z = p[:, 2]
    lo, hi = np.floor(z.min() / LEVEL_BIN) * LEVEL_BIN, z.max() + LEVEL_BIN
    hist, edges = np.histogram(z, bins=np.arange(lo, hi + LEVEL_BIN, LEVEL_BIN))
    if len(hist) < 3:
        return [(float(np.median(z)), len(z))]
    sm = np.convolve(hist, [1, 2, 1], mode="same") / 4.0
    thr = max(float(MIN_LEVEL_POINTS), MIN_LEVEL_FRACTION * len(z))
    out: list[tuple[float, int]] = []
    for i in range(len(sm)):
        if sm[i] < thr or sm[i] < sm[max(i - 1, 0)] or sm[i] < sm[min(i + 1, len(sm) - 1)]:
            continue
        z0 = 0.5 * (edges[i] + edges[i + 1])
        slab = p[np.abs(z - z0) <= LEVEL_SLAB]
        if len(slab) < thr:
            continue
        q = np.percentile(slab[:, :2], [10, 90], axis=0)
        cells = _distinct_cells(np.floor(slab[:, :2] / LEVEL_CELL).astype(np.int64))
        if (q[1] - q[0]).min() < MIN_LEVEL_SPREAD or cells < MIN_LEVEL_CELLS:
            continue
        zm = float(np.median(slab[:, 2]))
        if out and abs(out[-1][0] - zm) < LEVEL_MERGE:  # plateau of one surface
            if len(slab) > out[-1][1]:
                out[-1] = (zm, len(slab))
            continue
        out.append((zm, len(slab)))
    return out


def _fit_plane(p: np.ndarray, z0: float) -> np.ndarray:
    """[a, b, c] of the plane z = a x + b y + c through the points near ``z0`` (rule 3)."""
    sel = p[np.abs(p[:, 2] - z0) <= PLANE_BAND]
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
    if np.degrees(np.arctan(np.hypot(coef[0], coef[1]))) > MAX_TILT_DEG:
        return np.array([0.0, 0.0, float(np.median(sel[:, 2]))])
    return coef
