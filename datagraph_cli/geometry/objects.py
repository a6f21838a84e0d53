"""One object standing on the floor: its footprint, height, posture and shape, measured from its
points, whether it has a person's size, and the classes it can be told as by size and shape alone (a
gas cylinder, a barrel, a crate); rows of touching columns split into their columns.

Round or square is told from the horizontal cross-section of the object's middle band: a circle
fitted to it (Kasa's algebraic fit) against the sides of its footprint rectangle. Lidar sees the
sensor-facing side, so an arc of a round object and one or two faces of a box: the arc lies off the
rectangle's sides (up to 0.29 r at 45 degrees), the faces on them.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel

from datagraph_cli.geometry.floor import FLOOR_BAND
from datagraph_cli.geometry.grid import CELL

# Person-sized footprints (slightly wider than a body's, partial lidar views shrink them).
PERSON_LYING = {"length": (1.3, 2.2), "width": (0.25, 0.9), "height": (0.12, 0.5)}
# A lying body's height is its top surface's: the height under which 95 % of its points lie. A few
# points above it (range noise, a pass registered a little apart, a hand) do not make it higher, and a
# body on its back or side is at most ~0.5 m high where a fallen cabinet, a mattress or a pile of debris
# shows a top at 0.55-0.6 m (measured: bodies 0.29-0.36, those 0.54-0.58; bench/RESULTS.md).
LYING_TOP_PERCENTILE = 95
# Standing: free-standing (not touching a wall) and >= 0.2 m deep: a 1.4 m gas cylinder, a door jamb,
# an open door leaf or a pipe are not one.
PERSON_STANDING = {"height": (1.5, 2.05), "length": (0.3, 0.85), "width": (0.2, 0.85)}
LYING_HIDES_FLOOR = 0.4  # a body lying on the floor hides the floor under it: when this share of the returns
# within its footprint (5 cm in from its edges) is floor, it is floor (spread upwards by a vibrating sensor or
# by passes registered a little apart), not a body. Bodies measure 0.11-0.33, a patch of such floor 0.5.
LYING_SUPPORT = 0.5  # of a lying person's length, 5 cm slices whose lowest point is within 0.25 m of the
# floor: a body lies on the floor; a shelf board, a bed's mattress or a bench seat is held above it

# Classes told by size and shape (the object must be round for the first two, square and solid for
# crates). Ranges are inclusive and allow for partial views (lidar sees a side, sizes are lower bounds).
GAS_CYLINDER = {"diameter": (0.14, 0.40), "height": (1.0, 2.0)}  # industrial cylinders: 0.2-0.3 m, 1.0-1.7 m
BARREL = {"diameter": (0.42, 0.75), "height": (0.6, 1.15)}  # a 200-litre drum: 0.58 m across, 0.88 m high
CRATE = {"length": (0.25, 0.8), "height": (0.2, 0.8)}  # crates: 0.3-0.7 m boxes
CRATE_ASPECT = 0.55  # a crate's footprint: its short side at least this share of its long side
CRATE_SOLID = 0.75  # ... seen solid from the floor to its top (a chair is a stem under a seat)
ROUND_STANDS = 0.55  # m: a cylinder or a drum stands on the floor: its lowest returns lie this near it (a
# lidar 0.6 m up sees a cylinder 1 m away from 0.33 m up, a drum behind a crate from 0.47 m; a box on a
# wall starts 0.6 m up or more)
ROUND_MAX_RMS = 0.05  # m: a round object's cross-section stays this close to its circle (range noise 1-2 cm,
# and a node's cloud holds scans from several passes, each a little off)
ROUND_GAIN = 0.8  # ... and closer than this share of its distance to the best rectangle's sides
GAP_BAND = 0.05  # m: a band along a low object's side with none of its points parts two objects ...
GAP_PART = 0.25  # ... when each side is at least this long (a crate's side)
BOX_CORNER = 0.5  # an arc of a drum's size whose residuals follow the angle round its circle this much
# (``sector_share``) is a box's corner: drums seen by a 16-beam lidar measure 0.1-0.45, boxes against a wall
# (a bedside cabinet) 0.55-0.67. Narrower arcs hold too few points per sector to tell (0.3-0.57 on cylinders).
SLICE = 0.025  # m: the slices a row is cut into along its long side (half a grid cell)
DRUM_ROW_TOP = (0.8, 1.0)  # m: how high a row of drums is seen (a 200-litre drum stands 0.88 m)
DRUM_PART = 0.4  # m: drums in a row are split into parts this long at least (0.58 m across, seen 0.6-0.7)
DRUM_VALLEY = 0.08  # m: between two drums the surface recedes this far behind it on both sides
ON_FLOOR = 0.15  # m: a row's part whose lowest points are this close to the floor stands on it (a crate
# beside a barrel is its own object; a monitor on a desk is held above the floor)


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
    diameter: float | None = None  # m: the circle fitted to its cross-section, when it is round
    round: bool = False  # its cross-section is a circle's arc, not a box's faces
    solid: float = 0.0  # share of its 5 cm height levels whose points run along a side of its box (``solidity``)
    density: float = 0.0  # points per m2 of its sensor-facing surface (footprint + front face)
    top_surface: float | None = None  # m: the height under which 95 % of its points lie (a lying body's height)
    bottom: float | None = None  # m: the height over which 95 % of its points lie (what stands on the floor starts low)
    end_unseen: bool = False  # a body's width and height but shorter than one, and the floor beyond an end of
    # its long side was not seen: it may go on there (a body seen in part, its far half in its own shadow)
    touches_structure: bool = False  # it touches a wall (or what was taken as structure)
    kind: str | None = None  # the class its size and shape tell: "gas cylinder", "barrel", "crate", or None
    box_size: list[float] | None = None  # [length, width] m of the rectangle its points lie closest to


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


def _top(h: np.ndarray) -> float:
    """How high points reach: the third-highest of ``h`` (robust to a stray point or two)."""
    return float(np.sort(h)[-min(3, len(h))])


def _long_axis(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centre, axes, positions along the long side, positions across it) of points' footprint: the
    axes are the columns of ``v`` (``v[:, 1]`` along, ``v[:, 0]`` across)."""
    mu = pts[:, :2].mean(axis=0)
    xy = pts[:, :2] - mu
    _, v = np.linalg.eigh(np.cov(xy.T))
    return mu, v, xy @ v[:, 1], xy @ v[:, 0]


def _slices(s: np.ndarray) -> tuple[np.ndarray, int]:
    """The ``SLICE`` m slice each position ``s`` along a long side falls in (from its first), and how many."""
    b = np.floor((s - s.min()) / SLICE).astype(np.int64)
    return b, int(b.max()) + 1


def _front_sign(t: np.ndarray, mu: np.ndarray, v: np.ndarray, viewer: np.ndarray | None) -> float:
    """+1 or -1: the side across the footprint (``t``, along ``v[:, 0]``) the sensor saw it from, the
    side of ``viewer`` (an (x, y)); without it, the side most of the points lie on (arcs bulge towards
    the sensor: a shallow arc's cap)."""
    if viewer is not None:
        return 1.0 if float((np.asarray(viewer[:2]) - mu) @ v[:, 0]) >= 0 else -1.0
    return 1.0 if np.median(t) > 0.5 * (t.min() + t.max()) else -1.0


def split_columns(
    pts: np.ndarray, h: np.ndarray, context: np.ndarray | None = None, viewer: np.ndarray | None = None
) -> list[np.ndarray] | None:
    """Split a tall object along its long side into >= 2 similar columns (a row of cylinders), else None.

    Cuts where the surface facing the sensor recedes by >= 8 cm between two bulges (the gap between
    round columns; ``context`` (M,2): other points around the object, e.g. the wall seen through the
    gaps, count for the surface) or where >= 5 cm along the side holds (almost) no points. The sensor's
    side is the side of ``viewer`` (an (x, y) the object was seen from); without it, the side most of
    the points lie on (a shallow arc's cap), which a row seen whole, flanks and all, can turn round.
    """
    mu, v, s, t = _long_axis(pts)
    b, nb = _slices(s)
    hist = np.bincount(b, minlength=nb)
    med = np.median(hist[hist > 0])
    _ds, dt, db = s, t, b
    if context is not None and len(context):
        cxy = context[:, :2] - mu
        cs, ct = cxy @ v[:, 1], cxy @ v[:, 0]
        ok_c = (cs >= s.min()) & (cs < s.min() + nb * SLICE) & (ct >= t.min() - 0.6) & (ct <= t.max() + 0.6)
        cb = np.floor((cs[ok_c] - s.min()) / SLICE).astype(np.int64)
        dt, db = np.r_[t, ct[ok_c]], np.r_[b, cb]
    # The surface a bin shows: the object's own where it holds points there (a sparse bin of its own
    # beside the wall's many returns is still its surface), else what is seen through (the wall).
    own_any = _bin_medians(b, t, nb, min_count=1)
    own_depth = np.where(hist >= 3, own_any, np.nan)  # where 3 or more of its own points say it
    depth = np.where(np.isfinite(own_any), own_any, _bin_medians(db, dt, nb, min_count=3))
    ok = np.isfinite(depth)
    if ok.sum() < 6:
        return None
    front = _front_sign(t, mu, v, viewer)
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
        ks = np.arange(2, nb - 2)
        cut[ks] = ok[ks] & (rec[ks] >= 0.08) & (rec[ks] >= peak[ks - 2]) & (back[ks] < 0.03) & (back[ks + 7] < 0.03)
    # See-through gaps: (almost) none of the object's own points, and what is seen there (a wall) lies
    # >= 15 cm behind the surface on both sides: separate objects standing side by side.
    see_through = np.zeros(nb, dtype=bool)
    top = _top(h)
    tall_row = top >= 1.2  # columns, not chairs (see between their legs)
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
    # No cut where the upper half runs on at the front: a person's legs part under a torso that does
    # not (columns side by side part from the floor to their tops).
    upper = h >= 0.5 * top
    up = front * _bin_medians(b[upper], t[upper], nb, min_count=3)
    for k in np.flatnonzero(cut):
        around = np.r_[up[max(0, k - 4) : k], up[k + 1 : k + 5]]
        if np.isfinite(up[k]) and np.isfinite(around).any() and np.nanmedian(around) - up[k] < 0.04:
            cut[k] = False
    if not cut.any():
        return None
    seg = np.cumsum(cut)  # segment index per bin; cut bins belong to no segment
    spans: list[tuple[int, int, bool]] = []  # (first bin, last bin, low) of each part along the side
    for g in np.unique(seg[~cut]):
        bins = np.flatnonzero((seg == g) & ~cut)
        idx = np.flatnonzero((b >= bins[0]) & (b <= bins[-1]))  # a segment's bins are consecutive
        if len(idx) < 10 or len(bins) * SLICE < 0.08:
            continue
        low_part = _top(h[idx]) < 0.6 * top
        if low_part and not see_through.any() and np.percentile(h[idx], 2) > ON_FLOOR:
            return None  # a lower part held above the floor: one object (a desk with a monitor)
        if low_part and spans and spans[-1][2]:
            spans[-1] = (spans[-1][0], int(bins[-1]), True)  # the cuts are for gaps between columns:
            continue  # low parts side by side are one low thing (a body beside a column is one body)
        spans.append((int(bins[0]), int(bins[-1]), low_part))
    parts = [np.flatnonzero((b >= first) & (b <= last)) for first, last, _ in spans]
    if len(parts) < 2 or _arcs_of_one_circle(pts, h, parts):
        return None
    return parts


def split_at_gaps(pts: np.ndarray) -> list[np.ndarray] | None:
    """Split a low object along its long side where a band ``GAP_BAND`` m wide, across the whole
    footprint and at every height, holds none of its points, into parts each at least ``GAP_PART`` m
    long (boxes in a row along a wall, 0.1-0.2 m apart, lie within the grouping's reach); else None."""
    s = _long_axis(pts)[2]
    b, _ = _slices(s)
    empty = np.bincount(b) == 0
    need = int(round(GAP_BAND / SLICE))
    cuts, run = [], 0
    for k, e in enumerate(empty):
        run = run + 1 if e else 0
        if run == need:
            cuts.append(k)
    if not cuts:
        return None
    edges = [0] + cuts + [len(empty)]
    parts = [np.flatnonzero((b >= lo) & (b < hi)) for lo, hi in zip(edges[:-1], edges[1:])]
    parts = [q for q in parts if len(q)]
    if len(parts) < 2 or any(np.ptp(s[q]) + CELL < GAP_PART for q in parts):
        return None
    return parts


def split_drum_row(pts: np.ndarray, h: np.ndarray, viewer: np.ndarray | None) -> list[np.ndarray] | None:
    """Split a drum-high object (top ``DRUM_ROW_TOP``) along its long side between drums standing in a
    row, each part at least ``DRUM_PART`` m long, when a part is round and drum-sized; else None.

    Between two drums (or a drum and a crate) the surface facing the sensor recedes by
    ``DRUM_VALLEY`` m or more from where it comes forward on either side, ``DRUM_PART`` m away at most:
    a drum's arc comes back to its front only at its middle, 0.3 m from the valley or more once passes
    smear it (``split_columns`` cuts thin columns, whose fronts lie within 0.15 m of the gap between
    them). ``viewer``: an (x, y) it was seen from.
    """
    top = _top(h)
    if not DRUM_ROW_TOP[0] <= top <= DRUM_ROW_TOP[1]:
        return None
    mu, v, s, t = _long_axis(pts)
    part = int(round(DRUM_PART / SLICE))
    b, nb = _slices(s)
    if nb < 2 * part:
        return None
    front = _front_sign(t, mu, v, viewer)
    depth = _bin_medians(b, t, nb, min_count=1)
    rec = np.nanmax(front * depth) - front * depth  # how far behind the row's front the surface lies
    valleys: list[tuple[float, int]] = []
    for k in range(part, nb - part):
        if not np.isfinite(rec[k]) or rec[k] < np.nanmax(rec[max(0, k - 2) : k + 3]):
            continue
        left, right = rec[k - part : k], rec[k + 1 : k + 1 + part]
        if np.isfinite(left).any() and np.isfinite(right).any():
            valleys.append((rec[k] - max(np.nanmin(left), np.nanmin(right)), k))
    hist = np.bincount(b, minlength=nb)
    cuts: list[int] = []
    for depth_k, k in sorted(valleys, reverse=True):  # the deepest first, a drum's length apart
        if depth_k < DRUM_VALLEY or any(abs(k - c) < part for c in cuts):
            continue
        # The two sides meet where the valley holds the fewest points (between the drums' flanks).
        floor_ = rec[k] - depth_k / 2
        lo = hi = k
        while lo > 0 and not rec[lo - 1] < floor_:  # NaN (no points) is in the valley
            lo -= 1
        while hi < nb - 1 and not rec[hi + 1] < floor_:
            hi += 1
        cuts.append(lo + int(np.argmin(hist[lo : hi + 1])))
    if not cuts:
        return None
    edges = sorted(cuts)
    parts = [np.flatnonzero(b < edges[0])]
    parts += [np.flatnonzero((b > a) & (b < c)) for a, c in zip(edges[:-1], edges[1:])]
    parts += [np.flatnonzero(b > edges[-1])]

    def a_drum(q: np.ndarray) -> bool:
        d = round_diameter(pts[q], h[q], _top(h[q]), float(np.ptp(s[q])) + CELL)
        return d is not None and BARREL["diameter"][0] <= d <= BARREL["diameter"][1]

    if not any(a_drum(q) for q in parts) or _arcs_of_one_circle(pts, h, parts):
        return None
    return parts


def _arcs_of_one_circle(pts: np.ndarray, h: np.ndarray, parts: list[np.ndarray]) -> bool:
    """Whether the parts are arcs of one round object (a barrel cut where a sparse lidar ring left a
    gap): the circle fitted to each part's middle band fits it (``ROUND_MAX_RMS``) and all the circles'
    centres lie within a quarter of their diameter of each other. Side by side, two cylinders' centres
    are a diameter apart."""
    ref = pts[:, :2].mean(axis=0)
    top = _top(h)
    centres, radii = [], []
    for idx in parts:
        band = idx[(h[idx] >= 0.2 * top) & (h[idx] <= 0.8 * top)]
        if len(band) < 12:
            return False
        xy = pts[band, :2] - ref
        fit = _kasa(xy)
        if fit is None:
            return False
        c, r = fit
        if np.sqrt(np.mean((np.hypot(*(xy - c).T) - r) ** 2)) > ROUND_MAX_RMS:
            return False
        centres.append(c)
        radii.append(r)
    spread = max(float(np.hypot(*(a - b))) for a in centres for b in centres)
    return spread <= 0.5 * float(np.mean(radii))


def _kasa(xy: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Centre and radius of the circle fitted to (N,2) points, None if degenerate: the algebraic fit
    (Kasa), then a few Gauss-Newton steps of the geometric fit (the algebraic one comes out small on
    a noisy arc, which is all lidar sees of a cylinder)."""
    A = np.c_[2 * xy, np.ones(len(xy))]
    b = (xy**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    r2 = sol[2] + c @ c
    if not np.isfinite(r2) or r2 <= 0:
        return None
    r = float(np.sqrt(r2))
    for _ in range(10):
        d = xy - c
        dist = np.hypot(d[:, 0], d[:, 1])
        if (dist < 1e-9).any():
            break
        J = np.c_[-d / dist[:, None], -np.ones(len(xy))]
        step, *_ = np.linalg.lstsq(J, -(dist - r), rcond=None)
        c, r = c + step[:2], r + float(step[2])
        if not (np.isfinite(r) and r > 0) or r > 10.0:
            return None
        if np.abs(step).max() < 1e-5:
            break
    return c, float(r)


def best_rectangle(xy: np.ndarray) -> tuple[float, float, float, float]:
    """The rectangle whose sides the (N,2) points lie closest to, over orientations in 5 degree steps:
    (yaw of its long side in degrees, rms distance of the points to its nearest side, its length, its
    width). A box seen from a corner shows two faces at right angles; the principal axes of those points
    run diagonally."""
    best = (0.0, float("inf"), 0.0, 0.0)
    for deg in range(0, 90, 5):
        a = np.radians(deg)
        uv = xy @ np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        lo, hi = np.percentile(uv, [2, 98], axis=0)
        d = np.minimum(np.abs(uv - lo), np.abs(uv - hi)).min(axis=1)
        rms = float(np.sqrt(np.mean(np.minimum(d, 0.3) ** 2)))
        if rms < best[1]:
            ext = hi - lo + CELL
            long_yaw = deg if ext[0] >= ext[1] else (deg + 90) % 180
            best = (float(long_yaw), rms, float(ext.max()), float(ext.min()))
    return best


def cross_section(pts: np.ndarray, h: np.ndarray, top: float) -> tuple[float | None, float, float, float]:
    """(diameter of the fitted circle or None, its rms residual, the rms distance to the best
    rectangle's nearest side, the residuals' share that follows the angle round the circle
    (``sector_share``)) of the points in the middle band (20-80 % of the height)."""
    band = (h >= 0.2 * top) & (h <= 0.8 * top)
    xy = pts[band, :2]
    if len(xy) < 12:
        return None, float("inf"), 0.0, 0.0
    xy = xy - xy.mean(axis=0)
    rect_rms = best_rectangle(xy)[1]
    fit = _kasa(xy)
    if fit is None:
        return None, float("inf"), rect_rms, 0.0
    c, r = fit
    d = xy - c
    res = np.hypot(*d.T) - r
    return 2 * r, float(np.sqrt(np.mean(res**2))), rect_rms, sector_share(res, np.arctan2(d[:, 1], d[:, 0]))


def round_diameter(pts: np.ndarray, h: np.ndarray, top: float, length: float) -> float | None:
    """The diameter of an object ``length`` m long whose points reach ``top`` if its cross-section is
    round (a cylinder's or a drum's arc, not the flat faces of a jamb, a shelf's upright or a box's
    corner), else None."""
    diameter, circle_rms, rect_rms, sectors = cross_section(pts, h, top)
    if (
        diameter is not None
        and circle_rms <= ROUND_MAX_RMS
        and circle_rms <= ROUND_GAIN * rect_rms
        and 0.5 * length <= diameter <= 1.6 * length
        and (diameter < BARREL["diameter"][0] or sectors <= BOX_CORNER)
    ):
        return diameter
    return None


def sector_share(res: np.ndarray, angle: np.ndarray) -> float:
    """The rms of the mean residual per 15 degree sector round a fitted circle (sectors of 5 points or
    more) over the rms of all the residuals: how much of the points' distance from the circle follows
    the angle. Range noise and smear scatter about a drum's circle; the faces of a box seen from its
    corner do not (its corner stands out of the circle, the middles of its faces fall inside)."""
    sector = np.floor(np.degrees(angle) / 15.0).astype(np.int64)
    sector -= sector.min()
    n = np.bincount(sector)
    mean = np.bincount(sector, weights=res) / np.maximum(n, 1)
    total = float(np.sqrt(np.mean(res**2)))
    if total == 0.0 or not (n >= 5).any():
        return 0.0
    return float(np.sqrt(np.mean(mean[n >= 5] ** 2))) / total


def solidity(pts: np.ndarray, h: np.ndarray, top: float, yaw_deg: float, length: float, width: float) -> float:
    """Share of the 5 cm height levels from 0.1 m to 0.1 m under ``top`` whose points run on along a side
    of the object's rectangle (``yaw_deg`` its long side's direction, ``length`` x ``width``) over at least
    60 % of that side with no gap over 0.15 m: a box's faces do, the stem or legs under a chair's seat do
    not. Either side will do: lidar may see a box by one face, the long one or the short one. Only the
    levels holding two of its points or more count (a 16-beam lidar's rings lie 10 cm apart 3 m away);
    0 when none does."""
    levels = np.arange(0.1, top - 0.1, 0.05)
    if len(levels) == 0:
        return 1.0
    a = np.radians(yaw_deg)
    along = pts[:, :2] @ np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    full = seen = 0
    for z in levels:
        level = along[(h >= z) & (h < z + 0.05)]
        if len(level) < 2:
            continue
        seen += 1
        if any(_runs_on(level[:, k], side) for k, side in ((0, length), (1, width))):
            full += 1
    return full / seen if seen else 0.0


def _runs_on(s: np.ndarray, side: float) -> bool:
    """Whether positions ``s`` along a side ``side`` m long cover 60 % of it with no gap over 0.15 m."""
    s = np.sort(s)
    return len(s) >= 2 and s[-1] - s[0] >= 0.6 * side - CELL and float(np.diff(s).max()) <= 0.15


def kind_of(o: ObjectInfo) -> str | None:
    """The class an object's size and shape tell (``GAS_CYLINDER``, ``BARREL``, ``CRATE``), else None.
    Round classes need a round cross-section: an arc standing out of the wall behind it (a cylinder or
    a barrel may stand against a wall), not the flat faces of a jamb, a door leaf or a shelf's upright;
    crates a solid box."""

    def within(rng, v):
        return rng[0] <= v <= rng[1]

    if o.round and o.diameter is not None:
        if o.bottom is not None and o.bottom > ROUND_STANDS:
            return None  # held above the floor: a box on the wall, a lamp, a pipe's bend
        if within(GAS_CYLINDER["diameter"], o.diameter) and within(GAS_CYLINDER["height"], o.height):
            return "gas cylinder"
        if within(BARREL["diameter"], o.diameter) and within(BARREL["height"], o.height):
            return "barrel"
        return None
    length, width = o.box_size or (o.length, o.width)
    if (
        within(CRATE["length"], length)
        and width >= CRATE_ASPECT * length
        and within(CRATE["height"], o.height)
        and o.solid >= CRATE_SOLID
    ):
        return "crate"
    return None


def describe(length: float, width: float, height: float, surface: float) -> tuple[str, str, bool]:
    """(posture, shape, person-sized) of a footprint ``length`` x ``width`` whose points reach ``height``;
    ``surface`` is the top surface a lying person is measured by (``LYING_TOP_PERCENTILE``)."""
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
        and within(PERSON_LYING["height"], surface)
    ) or (
        posture == "standing"
        and within(PERSON_STANDING["height"], height)
        and within(PERSON_STANDING["length"], length)
        and within(PERSON_STANDING["width"], width)
    )
    return posture, shape, bool(person)


def measure_object(oid: int, pts: np.ndarray, h: np.ndarray, floor_z_at) -> ObjectInfo:
    xy = pts[:, :2]
    mu = xy.mean(axis=0)
    c = np.cov((xy - mu).T) if len(xy) > 2 else np.eye(2)
    w, v = np.linalg.eigh(c)
    major = v[:, 1]
    rot = np.array([[major[0], -major[1]], [major[1], major[0]]])  # columns: major axis, its normal
    uv = (xy - mu) @ rot
    lo, hi = np.percentile(uv, [1, 99], axis=0)  # robust to a few stray points
    length, width = float(hi[0] - lo[0] + CELL), float(hi[1] - lo[1] + CELL)
    if width > length:
        length, width = width, length
    top = _top(h)
    mid_uv = 0.5 * (lo + hi)
    cxy = mu + rot @ mid_uv
    surface = float(np.percentile(h, LYING_TOP_PERCENTILE))
    posture, shape, person = describe(length, width, top, surface)
    if person and posture == "lying":
        # support: along its length, the 5 cm slices (holding points) whose lowest point is near the floor
        s = np.clip(np.floor((uv[:, 0] - lo[0]) / CELL).astype(np.int64), 0, None)
        lowest = np.full(int(s.max()) + 1, np.inf)
        np.minimum.at(lowest, s, h)
        held = lowest[np.isfinite(lowest)]
        person = bool(np.mean(held <= 0.25) >= LYING_SUPPORT)
    yaw = float(np.degrees(np.arctan2(major[1], major[0])) % 180.0)
    cz = float(floor_z_at(cxy[None, :])[0] + top / 2)
    diameter = round_diameter(pts, h, top, length)
    facing = length * width + length * top
    box_yaw, _, box_l, box_w = best_rectangle(xy - mu)
    o = ObjectInfo(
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
        diameter=None if diameter is None else round(float(diameter), 3),
        round=diameter is not None,
        solid=round(solidity(pts, h, top, box_yaw, box_l, box_w), 3),
        box_size=[round(box_l, 3), round(box_w, 3)],
        density=round(len(pts) / max(facing, 1e-6), 1),
        top_surface=round(surface, 3),
        bottom=round(float(np.percentile(h, 5)), 3),
    )
    o.kind = kind_of(o)
    return o


def may_be_part_of_a_body(o: ObjectInfo) -> bool:
    """A low object of a lying body's width and top surface, at least half a body long but shorter than
    ``PERSON_LYING`` allows: what a place sees of a body whose far part is hidden."""
    shortest = PERSON_LYING["length"][0]
    return (
        not o.person_sized
        and o.posture == "lying"
        and 0.5 * shortest <= o.length < shortest
        and PERSON_LYING["width"][0] <= o.width <= PERSON_LYING["width"][1]
        and o.top_surface is not None
        and PERSON_LYING["height"][0] <= o.top_surface <= PERSON_LYING["height"][1]
    )


def floor_under(o: ObjectInfo, points: np.ndarray, heights: np.ndarray) -> float:
    """The share of floor returns (within 0.15 m below ``FLOOR_BAND``) among the returns up to the object's
    top inside its footprint, 5 cm in from its edges: what is seen through it. ``points`` (N,3) and their
    ``heights`` above the floor: the whole cloud."""
    a = np.radians(o.yaw_deg)
    d = points[:, :2] - np.asarray(o.centre[:2])
    along, across = d @ np.array([np.cos(a), np.sin(a)]), d @ np.array([-np.sin(a), np.cos(a)])
    foot = (np.abs(along) <= o.length / 2 - 0.05) & (np.abs(across) <= o.width / 2 - 0.05)
    floor = foot & (heights > -0.15) & (heights < FLOOR_BAND)
    body = foot & (heights >= FLOOR_BAND) & (heights <= o.height + 0.05)
    n = int(floor.sum() + body.sum())
    return float(floor.sum()) / n if n else 0.0
