"""Walls in the floor plan: straight runs of occupied cells found by a Hough transform."""

from __future__ import annotations

import numpy as np

from datagraph_cli.geometry.grid import CELL

LOW_COLUMN = 1.0  # m: no wall is seen lower than this next to a wall seen higher; a lower column is
# what lies or stands against the wall (a body, a crate, a barrel)
AGAINST_RUN = 0.7  # m: what stands against a wall lower than it is this short along it (a pair of gas
# cylinders, a cabinet); a longer run is the wall seen doubled
LOW_TAIL = 0.7  # m: ends of a wall piece past a wall crossing it, this short and low, are what lies
# there (a body is 0.5 m wide), not the wall going on
IN_LINE_GAP = 0.12  # m: what stands in a wall's line is no wall (something left in a door opening: a
# cylinder 0.15-0.25 m from each jamb, nearer than the 0.25 m a wall's run bridges): a stretch that gaps
# wider than this part from the wall at both ends ...
IN_LINE_RUN = (0.2, 0.7)  # m: ... this long ...
IN_LINE_WALL = 0.5  # m: ... where the wall runs on unbroken this far past both gaps (a wall seen sparsely
# breaks all along)
IN_LINE_LOWER = 0.3  # m: or, where no gap parts it (a drum or a crate filling the opening to its jambs), a
# stretch whose columns all stand this much lower than the wall's beside both its ends (the median column
# of the wall's slices within ``IN_LINE_FLANK``, at least ``LOW_COLUMN``) ...
IN_LINE_FLANK = 0.3  # m
IN_LINE_BOX = (0.3, 0.75)  # m: ... this long (a drum, a crate), with the wall going on ``IN_LINE_WALL`` past
# both ends, its columns at least ``IN_LINE_TOP`` high (what stands there, not the floor's smear). A cabinet
# or a radiator on a wall is no such stretch: lidar sees the wall above it as high as beside it.
IN_LINE_TOP = 0.3  # m
IN_LINE_STEP = 0.15  # m: a stretch lower than ``IN_LINE_FOOT`` (a crate's) ends short of its end slices
# that stand this much above its median column: lidar sees a jamb's edge 0.6-0.7 m high, lower than the
# wall, higher than a crate beside it (and lower than a drum, whose end slices are its own flanks)
IN_LINE_FOOT = 0.6  # m


def hough_walls(
    cells: np.ndarray, heights: np.ndarray, min_length: float, thickness: float
) -> tuple[np.ndarray, list, float | None, list]:
    """Boolean per cell (centres (K,2) m, column heights (K,)): on a wall line; the wall pieces found,
    each (cos, sin, rho, s_lo, s_hi): points with x cos + y sin = rho, s = -x sin + y cos; the
    walls' main direction (normal angle mod 90, degrees; None without walls); and the stretches of the
    pieces where something stands in the wall's line (``standing_in_line``), each given as a piece is.
    ``thickness``: how far either side of its line a wall is seen (range noise, drift between visits).

    A wall line is a straight run >= ``min_length`` (gaps <= 0.25 m), or pieces >= 0.6 m on one line
    whose columns stand >= 0.8 m high (median), with door-sized gaps (<= 1.2 m) between them."""
    on_wall = np.zeros(len(cells), dtype=bool)
    in_line = np.zeros(len(cells), dtype=bool)  # cells of those stretches: no wall's, this one's or another's
    lines: list[tuple[float, float, float, float, float]] = []
    openings: list[tuple[float, float, float, float, float]] = []
    if len(cells) < min_length / CELL * 0.5:
        return on_wall, lines, None, openings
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
    # per piece: angle index, pieces across gaps?, cells, its stretches where something stands in line
    meta: list[tuple[int, bool, np.ndarray, list[tuple[float, float, float, float, float]]]] = []
    wall_angle = np.zeros(len(cells), dtype=np.int64)  # per cell on a wall: that wall's angle index
    for _ in range(60):
        free = ~(on_wall | in_line)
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
        starts, ends = _runs(s, 0.25)
        first_s, last_s = s[starts], s[ends - 1]
        g_first = np.flatnonzero(first_s - np.append(-np.inf, last_s[:-1]) > 1.2)  # first run of each group
        g_last = np.append(g_first[1:], len(starts)) - 1
        long_cells = np.where(last_s - first_s >= 0.6, ends - starts, 0)  # runs that can be wall pieces
        taken: list[np.ndarray] = []  # cells put on a wall now (all of them free before)
        across = np.abs((wall_angle - t + 90) % 180 - 90) >= 45  # walls at right angles to this line
        crossing = on_wall & across & (np.abs(cells[:, 0] * cos[t] + cells[:, 1] * sin[t] - r0) <= 0.08)
        s_cross = -cells[crossing, 0] * sin[t] + cells[crossing, 1] * cos[t]
        for g0, g1 in zip(g_first, g_last):
            span = last_s[g1] - first_s[g0]
            if span < min_length:
                continue
            if g1 > g0 and long_cells[g0 : g1 + 1].sum() * CELL < 0.5 * min_length:
                continue  # too few cells in runs long enough to count: no wall, whatever their heights
            runs = [(s[a:b], near[a:b]) for a, b in zip(starts[g0 : g1 + 1], ends[g0 : g1 + 1])]
            if len(runs) > 1:
                pieces = [(gs, gi) for gs, gi in runs if gs[-1] - gs[0] >= 0.6 and np.median(heights[gi]) >= 0.8]
            else:
                pieces = runs
            covered = sum(len(gs) for gs, _ in pieces) * CELL
            if pieces and covered >= 0.5 * min_length:
                # within a piece or between two (in a door gap): what stands in the line is no wall. Every
                # cell of the wall as seen, however thick, counts (any piece's)
                along = -cells[:, 0] * sin[t] + cells[:, 1] * cos[t]
                seen = np.flatnonzero((np.abs(d) <= thickness) & (along >= first_s[g0]) & (along <= last_s[g1]))
                seen = seen[np.argsort(along[seen])]
                stretches = standing_in_line(along[seen], heights[seen])
                given = stretches
                for gs, gi in pieces:
                    gs, gi = _trim_low_tails(gs, gi, s_cross, heights)
                    if len(gs) and len(gs) * CELL / max(gs[-1] - gs[0], CELL) >= 0.5:
                        standing = np.zeros(len(gs), dtype=bool)
                        for lo, hi in stretches:
                            standing |= (gs >= lo) & (gs <= hi)
                        on_wall[gi[~standing]] = True
                        in_line[gi[standing]] = True
                        wall_angle[gi] = t
                        taken.append(gi)
                        rho = float(np.median(cells[gi, 0] * cos[t] + cells[gi, 1] * sin[t]))
                        lines.append((float(cos[t]), float(sin[t]), rho, float(gs[0]), float(gs[-1])))
                        meta.append((t, len(runs) > 1, gi, [(*lines[-1][:3], lo, hi) for lo, hi in given]))
                        given = []  # the group's stretches go with its first piece
        if taken:
            acc -= np.bincount(flat_all[np.concatenate(taken)].ravel(), minlength=T * nr)
        else:
            acc[best] = 0  # no wall on this line: do not try it again
    if not lines:
        return on_wall, lines, None, openings
    # Walls of a building run along two perpendicular directions. Pieces joined across gaps on a line
    # off those directions are rows of objects (cylinders, chairs) lined up by chance, not a wall.
    lengths = np.array([ln[4] - ln[3] for ln in lines])
    ang = np.array([mt[0] for mt in meta]) % 90
    votes = np.bincount(ang, weights=lengths, minlength=90)
    votes = votes + np.roll(votes, 1) + np.roll(votes, -1)
    dom = int(np.argmax(votes))
    keep = []
    for k, (t, grouped, gi, standing_at) in enumerate(meta):
        dev = abs((t - dom + 45) % 90 - 45)
        # off-axis lines: joined pieces, or a shallow diagonal through thick walls and a corner
        if dev > 4 and (grouped or dev < 20):
            on_wall[gi] = False
        else:
            keep.append(lines[k])
            openings.extend(standing_at)
    return on_wall, keep, float(dom), openings


def standing_in_line(s: np.ndarray, h: np.ndarray) -> list[tuple[float, float]]:
    """The stretches (first, last position) of a wall line, over a group of its pieces and the door gaps
    between them, where something stands in the line, in an opening of the wall. ``s``, ``h``: the
    positions along the line (sorted, from the group's first cell to its last) and the column heights of
    every cell near the line, whichever piece it went to: a wall
    seen doubled (two passes a little apart) has no gap where one of its copies does, nor a low column
    where one of them is seen higher. A stretch is parted from the wall by gaps (``IN_LINE_GAP``), or
    else lower than the wall beside it (``IN_LINE_LOWER``)."""
    starts, ends = _runs(s, IN_LINE_GAP)
    length = s[ends - 1] - s[starts] + CELL
    parted = [
        (float(s[starts[r]]), float(s[ends[r] - 1]))
        for r in range(1, len(starts) - 1)
        if IN_LINE_RUN[0] <= length[r] <= IN_LINE_RUN[1] and min(length[r - 1], length[r + 1]) >= IN_LINE_WALL
    ]
    # where gaps part a stretch, they bound it: lower slices past them are the jambs' ends
    lower = [(lo, hi) for lo, hi in _lower_than_the_wall(s, h) if not any(lo <= b and a <= hi for a, b in parted)]
    return parted + lower


def _lower_than_the_wall(s: np.ndarray, h: np.ndarray) -> list[tuple[float, float]]:
    """The stretches of ``standing_in_line`` whose columns stand ``IN_LINE_LOWER`` under the wall's on
    both sides, over the 5 cm slices along the line that hold cells (each slice: its highest column)."""
    k = np.floor((s - s[0]) / CELL).astype(np.int64)
    highest_in = np.full(int(k[-1]) + 1, np.nan)
    np.fmax.at(highest_in, k, h)
    held = np.flatnonzero(~np.isnan(highest_in))
    at, top = held * CELL, highest_in[held]

    def wall_top(sel: np.ndarray) -> float:  # the wall's column beside a stretch (0: no wall there)
        return float(np.median(top[sel])) if sel.any() else 0.0

    def jamb_foot(end: int, a: int, b: int) -> bool:  # an end slice of slices a..b (``IN_LINE_STEP``)
        middle = float(np.median(top[a : b + 1]))
        return middle < IN_LINE_FOOT and top[end] > middle + IN_LINE_STEP

    out: list[tuple[float, float]] = []
    i = 0
    while i < len(held):
        before = wall_top((at >= at[i] - IN_LINE_FLANK) & (at < at[i]))
        if before < LOW_COLUMN or top[i] > before - IN_LINE_LOWER:
            i += 1
            continue
        j = i
        while j + 1 < len(held) and top[j + 1] <= before - IN_LINE_LOWER:
            j += 1
        a, b = i, j  # without the jambs' feet
        while b > a and jamb_foot(a, a, b):
            a += 1
        while b > a and jamb_foot(b, a, b):
            b -= 1
        after = wall_top((at > at[j]) & (at <= at[j] + IN_LINE_FLANK))
        lo, hi = float(s[k == held[a]].min()), float(s[k == held[b]].max())
        highest = float(top[a : b + 1].max())
        if (
            after >= LOW_COLUMN
            and highest <= after - IN_LINE_LOWER
            and highest >= IN_LINE_TOP
            and IN_LINE_BOX[0] <= hi - lo + CELL <= IN_LINE_BOX[1]
            and min(lo - s[0], s[-1] - hi) >= IN_LINE_WALL
        ):
            out.append((lo, hi))
        i = j + 1
    return out


def _runs(s: np.ndarray, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """The runs of sorted positions ``s`` broken where they jump by more than ``gap``: each run's first
    index and the index past its last."""
    starts = np.flatnonzero(np.diff(s, prepend=-np.inf) > gap)
    return starts, np.append(starts[1:], len(s))


def _trim_low_tails(gs: np.ndarray, gi: np.ndarray, s_cross: np.ndarray, heights: np.ndarray):
    """A wall piece (cells ``gi`` at positions ``gs`` along its line, sorted) without its ends past a
    wall crossing it (at ``s_cross``) that are short (<= ``LOW_TAIL``) and low (every column under
    ``LOW_COLUMN``): a partition meeting a corridor wall from the room behind it ends at that wall,
    and what lies in line with it on the corridor's side (a body along the corridor wall) is no more
    of the partition. A long run past the crossing is the wall going on (seen low near the sensor)."""
    inside = s_cross[(s_cross > gs[0]) & (s_cross < gs[-1])]
    if len(inside) == 0:
        return gs, gi
    keep = np.ones(len(gs), dtype=bool)
    head, tail = gs < inside.min(), gs > inside.max()
    for end in (head, tail):
        if end.any() and np.ptp(gs[end]) <= LOW_TAIL and (heights[gi[end]] < LOW_COLUMN).all():
            keep &= ~end
    return gs[keep], gi[keep]


def wall_band(
    xy: np.ndarray,
    lines: list,
    tol: float,
    extend: float,
    low: np.ndarray,
    towards: np.ndarray | None,
    short: np.ndarray | None = None,
    openings: list | None = None,
) -> np.ndarray:
    """Boolean per cell centre (K,2): wall, within ``tol`` of a wall piece (``hough_walls``) prolonged
    by ``extend`` past its ends, except what stands against a wall or past its end:

    - past a piece's ends the prolongation takes only columns that rise to ``LOW_COLUMN`` or more
      (``low``: lower than that). It is there to join a wall broken at a corner or a door jamb,
      and runs on through whatever lies beyond the end: a partition meeting a corridor wall from the
      room behind it would cut a body lying along the corridor wall in two;
    - on the side of each wall facing ``towards`` (the node's position, None: no side), low cells more than one
      cell in front of the wall's face are what lies or stands against the wall (a body, a crate, a
      barrel). The face is where the wall's other cells end on that side (their 90th percentile);
    - and so are ``short`` cells (their column stops under the wall's height: a gas cylinder, a
      cabinet) more than two cells in front of the face as ``_face`` finds it, in runs along the
      wall that go on out of the band and are short along it (``_short_runs``);
    - within ``tol`` of an opening (``hough_walls``), beside the stretch of the line it holds, is what
      stands in that opening, not a wall's."""
    out = np.zeros(len(xy), dtype=bool)
    for c, s_, rho, lo, hi in lines:
        d = xy[:, 0] * c + xy[:, 1] * s_ - rho
        sv = -xy[:, 0] * s_ + xy[:, 1] * c
        near = (np.abs(d) <= tol) & (sv >= lo - extend) & (sv <= hi + extend)
        near &= ((sv >= lo) & (sv <= hi)) | ~low
        if towards is None:
            out |= near
            continue
        front = d if towards[0] * c + towards[1] * s_ - rho >= 0 else -d
        wall = near & ~low
        face = float(np.percentile(front[wall], 90)) if wall.sum() >= 5 else 0.0
        standing_against = near & (front > face + CELL) & low
        if short is not None:
            # Cells that are not low: the wall's face found slice by slice, for a row of them does not
            # move it; a wall seen low near the sensor is short too: clear of its noisy face.
            standing = short & ~low
            in_front = near & (front > _face(front, sv, wall) + 2 * CELL) & standing
            out_of_band = standing & (front > tol) & (front <= tol + 2 * CELL) & (sv >= lo) & (sv <= hi)
            standing_against |= _short_runs(in_front, sv, out_of_band)
        out |= near & ~standing_against
    for c, s_, rho, lo, hi in openings or []:
        sv = -xy[:, 0] * s_ + xy[:, 1] * c
        out &= ~((np.abs(xy[:, 0] * c + xy[:, 1] * s_ - rho) <= tol) & (sv >= lo) & (sv <= hi))
    return out


def _short_runs(cells: np.ndarray, along: np.ndarray, beyond: np.ndarray) -> np.ndarray:
    """The ``cells`` (boolean per cell) in runs along a wall (gaps <= two cells) that go on out of
    the wall's band (a cell of ``beyond``, as high, beside the run) and are no longer than
    ``AGAINST_RUN``: what stands against the wall. A run held inside the band, or a longer one, is
    the wall itself, smeared or seen twice a little apart (drift between two visits)."""
    out = np.zeros(len(cells), dtype=bool)
    idx = np.flatnonzero(cells)
    if len(idx) == 0 or not beyond.any():
        return out
    idx = idx[np.argsort(along[idx])]
    s = along[idx]
    s_out = along[beyond]
    for a, b in zip(*_runs(s, 2 * CELL)):
        lo, hi = s[a], s[b - 1]
        if hi - lo <= AGAINST_RUN and ((s_out >= lo - CELL) & (s_out <= hi + CELL)).any():
            out[idx[a:b]] = True
    return out


def _face(front: np.ndarray, along: np.ndarray, wall: np.ndarray) -> float:
    """Where a wall's face lies on its front side: per cell-wide slice along the wall, the front-most of
    its ``wall`` cells; the median of those over the slices. What stands against the wall (a row of
    cylinders, a shelf) stands out of a minority of the slices and does not move it; 0 (the wall's
    line) with fewer than five cells."""
    if wall.sum() < 5:
        return 0.0
    k = np.floor(along[wall] / CELL).astype(np.int64)
    k -= k.min()
    front_most = np.full(int(k.max()) + 1, -np.inf)
    np.maximum.at(front_most, k, front[wall])
    return float(np.median(front_most[np.isfinite(front_most)]))


def nearest_wall_direction(xy, lines: list, reach: float) -> float | None:
    """The direction (degrees from +x, mod 180) of the wall piece (``hough_walls``) nearest the point
    ``xy`` (cells' frame), if one lies within ``reach`` of it (beside the piece, not past its ends)."""
    best, best_d = None, reach
    for c, s_, rho, lo, hi in lines:
        d = abs(xy[0] * c + xy[1] * s_ - rho)
        sv = -xy[0] * s_ + xy[1] * c
        if lo <= sv <= hi and d <= best_d:
            best, best_d = float(np.degrees(np.arctan2(c, -s_)) % 180.0), d
    return best
