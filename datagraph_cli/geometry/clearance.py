"""Clearance: the gap that the widest path across a node's observed floor offers a robot.

A gap is measured only where the floor around the robot was seen (``observed_fraction``): unobserved
floor is neither free nor blocked, and the widest path's ends along an area that is mostly unobserved
(the blind circle of a roof-mounted sensor, sparse far rings on an open road) are cut by what was not
seen, not by obstacles. There the clearance is unknown, not 0.
"""

from __future__ import annotations

import numpy as np

from datagraph_cli.geometry.grid import CELL, close, fill_holes, label, sq_distance

VIEW_RADIUS = 3.0  # m around the node position: the robot's surroundings a gap is measured in
MIN_OBSERVED = 0.5  # of that disc observed (or hidden behind what was), else the clearance is unknown
# (the sample's rooms and corridors: >= 0.79; a car's lidar on a road: <= 0.06, its blind circle is
# ~3.7 m wide; an Ouster in a yard: 0.13)
RING_GAP = 0.6  # m: lidar ring gaps up to twice this are closed: floor seen between two rings


def observed_fraction(
    floor_seen: np.ndarray, obstacle: np.ndarray, origin: np.ndarray, position, radius: float = VIEW_RADIUS
) -> float:
    """Share of the disc of ``radius`` around ``position`` that was observed: floor or obstacle cells
    (ring gaps up to 1.2 m closed) or cells hidden from the position behind an obstacle cell (the far side
    of walls and objects is unseen, but what hides it was seen). Unobserved holes, even enclosed ones
    such as a blind circle, do not count. ``origin``: the (x, y) of cell (0, 0)'s centre.

    Measured along rays from the position (one per cell of arc at the rim, half-cell steps), each sample
    weighted by its radius so that the share is one of area."""
    seen = close(floor_seen | obstacle, RING_GAP)
    n_a = int(np.ceil(2 * np.pi * radius / CELL))
    n_r = int(np.ceil(radius / (CELL / 2)))
    a = np.linspace(0.0, 2 * np.pi, n_a, endpoint=False)
    r = (np.arange(n_r) + 0.5) * (radius / n_r)
    ix = np.floor((position[0] + np.cos(a)[:, None] * r - origin[0]) / CELL + 0.5).astype(np.int64)
    iy = np.floor((position[1] + np.sin(a)[:, None] * r - origin[1]) / CELL + 0.5).astype(np.int64)
    H, W = seen.shape
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    ix, iy = np.clip(ix, 0, W - 1), np.clip(iy, 0, H - 1)
    blocked = obstacle[iy, ix] & inside
    hidden = np.zeros_like(blocked)
    hidden[:, 1:] = np.logical_or.accumulate(blocked, axis=1)[:, :-1]  # beyond the first obstacle on the ray
    covered = (seen[iy, ix] & inside) | hidden
    return float((covered * r).sum() / (n_a * r.sum()))


def clearance(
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
    known = fill_holes(close(floor_seen | obstacle, RING_GAP))
    if (known & ~obstacle).sum() < 50:
        return None, None, None
    lab0 = label(known)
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
    _, v = np.linalg.eigh(np.cov((xy - mu).T))
    axis = v[:, 1]
    s_grid = np.full(region.shape, np.nan)
    s_grid[iy, ix] = (xy - mu) @ axis
    s_min, s_max = np.percentile(s_grid[iy, ix], [3, 97])
    if s_max - s_min < 1.0:
        return None, None, None

    radii = np.arange(CELL, 2.0 + 1e-9, CELL)
    # Squared distance to the nearest obstacle, once: a disc of radius r fits where it exceeds r^2.
    obstacle_d2 = sq_distance(obstacle, radii[-1] / CELL) if obstacle.any() else np.full(obstacle.shape, np.inf)

    def free_of(radius: float) -> np.ndarray:
        rc = radius / CELL
        return ~(obstacle_d2 <= rc * rc) if int(np.floor(rc)) > 0 else ~obstacle

    def passing(radius: float) -> np.ndarray | None:
        ok = region & free_of(radius)
        if not ok.any():
            return None
        lab = label(ok)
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
        assert comp is not None  # r = radii[lo] passes (the search's invariant)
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
