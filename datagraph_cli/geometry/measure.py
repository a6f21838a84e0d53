"""Measuring a node's cloud: what a point cloud can show, in numbers.

``measure`` never guesses semantics. It measures what a point cloud can show - floor and ceiling
heights, the extent of the area, free floor, objects standing on the floor (size, posture, shape), and
the narrowest gap a robot's path through the area offers. ``summary_text`` says it in a few sentences:
the text the builtin analyst answers beside and the text an LMM reads with the node's views.

The steps of ``measure``:
  1. Drop non-finite points and isolated outliers (``geometry.cloud``).
  2. The floor plane and the ceiling (``geometry.floor``: the lowest wide horizontal surface, and the
     highest one >= 1.6 m above it with nothing above); heights are measured from that plane.
  3. Grid the points in a height band above the floor (5 cm cells); remove structure: cells whose
     column reaches wall height, long straight lines (Hough), thin fragments beside them.
  4. Label the remaining cells into objects and measure each (footprint, height, posture, shape);
     cut what a wall's remnant would swallow by column height (a shelf and the drum against it);
     split rows of touching columns; mark objects outside the node's own rooms/corridor (the one its
     position is in, and those the robot stood in for its scans; beyond walls, through door openings)
     as ``in_node_area=False``: answers count only the node's own; mark a low
     object of a body's width that runs into floor not seen (``end_unseen``: a body seen in part).
  5. Clearance: the widest path across the observed floor along its main axis (largest disc that
     travels from one end to the other without touching an obstacle point); passable if >= robot width.
     Unknown (``clearance_unknown`` says why) where the floor plane is unreliable (more than 5 % of the
     points lie over 10 cm below it), where less than half the area within 3 m of the node position
     was observed (``geometry.clearance.observed_fraction``), or where too little floor was seen.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from pydantic import BaseModel, Field
from scipy import ndimage

from datagraph_cli.geometry.clearance import MIN_OBSERVED, VIEW_RADIUS, clearance, observed_fraction
from datagraph_cli.geometry.cloud import finite_points, remove_outliers
from datagraph_cli.geometry.floor import FLOOR_BAND, estimate_floor
from datagraph_cli.geometry.grid import (
    CELL,
    close,
    dilate,
    disk_dilate,
    erode,
    fill_holes,
    label,
    neighbour_count,
)
from datagraph_cli.geometry.objects import (
    LYING_HIDES_FLOOR,
    ObjectInfo,
    floor_under,
    kind_of,
    may_be_part_of_a_body,
    measure_object,
    split_at_gaps,
    split_columns,
    split_drum_row,
)
from datagraph_cli.geometry.walls import LOW_COLUMN, hough_walls, nearest_wall_direction, wall_band

__all__ = ["Extent", "Measurements", "ObjectInfo", "measure", "summary_text"]

WALL_HEIGHT = 2.1  # m above the floor: a column reaching this high is structure, not an object
WALL_MIN_LENGTH = 2.4  # m: straight runs at least this long are walls (a lying person is <= 2.1 m)
THIN = 0.25  # m: thin sparse footprints beside structure are wall remnants
REMNANT_HEIGHT = 1.9  # m: ... as is anything this high there
PANEL_WIDTH = 0.3  # m: thin, >= 0.9 m long and >= 1 m high footprints are wall segments
# (a box taller than the sensor shows only its facing side: a thin footprint alone is no wall)
WALL_BAND = 0.22  # m either side of a fitted wall line: wall (thickened by noise and drift)
WALL_EXTEND = 0.4  # m: wall lines are prolonged this far past their ends (corners, jambs)
LEAF_REACH = 0.5  # m: a thin panel's centre this close to a wall piece stands beside that wall
BOUNDARY = 0.3  # m: components with most cells this close to never-observed space are walls
BOUNDARY_WIDTH = 0.35  # m: ... if they are this thin (what hides the space behind a box is the box)
AREA_CUT = 0.55  # m: openings narrower than 2 x this (doors) separate the node's area from the next
BELOW_FLOOR = 0.10  # m under the floor plane: a point this low says the plane is no floor ...
MAX_BELOW_FLOOR = 0.05  # ... when more than this share of the points are there (the sample: none; a
# sloping yard whose plane is a raised surface: 14 %): gaps measured from that plane mean nothing
FLOOR_SEEN = 0.05  # m either side of the floor plane: a cell holding such a point is observed floor
# (tighter than FLOOR_BAND: low clutter beside the floor is not floor the robot has seen)

MAX_LIFT = 0.2  # m: a floor seen thicker than this is noise no lying person stands out of (a body is
# 0.2-0.35 m high); the cap keeps such a person an object


def floor_lift(h: np.ndarray) -> float:
    """How high above the floor plane a point must lie to be more than the floor's own spread: the
    depth that 0.5 % of the points just under the plane reach (range noise, and the tilt a vibrating
    platform leaves in each sweep, which lifts whole lidar rings on the floor as far as it lowers
    others), mirrored above it; at least ``FLOOR_BAND``, at most ``MAX_LIFT``. Ring fragments lifted
    off the floor are no objects: counted, they join a body to the beds beside it or to the wall."""
    under = -h[(h < 0) & (h > -2 * MAX_LIFT)]
    if len(under) < 50:
        return FLOOR_BAND
    return float(np.clip(np.percentile(under, 99.5), FLOOR_BAND, MAX_LIFT))


# --------------------------------------------------------------------------------------------------
# Measurement model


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
    observed_near: float | None = None  # share of the area within 3 m of the position observed (None: no position)
    clearance_unknown: str | None = None  # why clearance_m is None (the floor around the robot not seen ...)
    floor_unreliable: str | None = None  # why the floor plane is no floor (then every height is unknown)
    passable: bool | None = None
    robot_width_m: float = 0.6
    same_space: list[int] = Field(default_factory=list)  # the nearby places that compete for its objects
    notes: list[str] = Field(default_factory=list)


# --------------------------------------------------------------------------------------------------
# Steps 3-4: door leaves are structure; the node's own room or corridor


def _door_leaf(o: ObjectInfo, touches: bool, wall_dir: float | None, along: float | None) -> bool:
    """A thin panel >= 0.5 m long and >= 0.9 m high standing out from a wall at right angles (an open
    door leaf, a wall stub): structure. ``along``: the direction of the wall piece beside it (degrees
    mod 180, None: none found); a thin run along that wall is a row of things standing against it
    (cylinders side by side, seen as their front arcs), not a leaf."""
    if not touches or wall_dir is None or o.width > PANEL_WIDTH or o.length < 0.5 or o.height < 0.9:
        return False
    dev = abs((o.yaw_deg - wall_dir + 45) % 90 - 45)  # yaw vs the wall normals (mod 90)
    if along is not None and abs((o.yaw_deg - along + 90) % 180 - 90) <= 15:
        return False
    return dev <= 15


def _set_touches(o: ObjectInfo, touches: bool) -> None:
    """Record whether the object touches structure; its class follows (round classes stand free)."""
    o.touches_structure = touches
    o.kind = kind_of(o)


END_REACH = 0.4  # m past each end of an object's long side where the floor tells whether it ends there
END_SEEN = 0.1  # ... the share of those cells that must hold a return (floor or something standing there):
# floor seen between lidar rings fills 0.3-0.7 of them, the shadow past a body's hidden end 0.01-0.03


def _an_end_unseen(o: ObjectInfo, seen: np.ndarray, origin: np.ndarray) -> bool:
    """Whether past one end of ``o``'s long side (``END_REACH``, across the middle half of its width)
    less than ``END_SEEN`` of the cells hold a return (``seen``: floor or occupied cells): the object
    may go on there, hidden. The middle half: a body narrows past its torso (legs 0.3-0.4 m across),
    and beside its hidden legs the floor shows."""
    a = np.radians(o.yaw_deg)
    u, n = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    along = np.arange(o.length / 2 + CELL, o.length / 2 + END_REACH + 1e-9, CELL)
    across = np.arange(-o.width / 4, o.width / 4 + 1e-9, CELL)
    H, W = seen.shape
    for sign in (-1.0, 1.0):
        xy = np.asarray(o.centre[:2]) + sign * along[:, None, None] * u + across[None, :, None] * n
        ij = np.floor((xy.reshape(-1, 2) - origin) / CELL).astype(np.int64)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
        hit = np.zeros(len(ij), dtype=bool)
        hit[inside] = seen[ij[inside, 1], ij[inside, 0]]
        if hit.mean() < END_SEEN:
            return True
    return False


STOOD_MIN = 5  # scans (1 s at 5 Hz): the robot stood in a room this long for the place's scans, so the
# room is the place's own too (a place's pose is one scan's: at a room's door it lies outside the room)
STOOD_REACH = 0.3  # m: a scan position this near a room's or corridor's core stands in it


def _node_area(
    known: np.ndarray, structure: np.ndarray, origin: np.ndarray, position, stood_at: np.ndarray | None = None
) -> np.ndarray | None:
    """The room/corridor part the node stands in: the observed area minus walls, cut at openings
    narrower than ~1.1 m (doors) by an erosion of 0.55 m, the part holding the node position grown back;
    with ``stood_at`` ((K,2) where the robot stood for the node's scans), every part it stood in for
    ``STOOD_MIN`` scans or more too."""
    if position is None:
        return None
    region = known & ~dilate(structure, 1)
    core = erode(region, AREA_CUT / CELL)
    if not core.any():
        return None
    lab = label(core)
    px, py = np.floor((np.asarray(position[:2]) - origin) / CELL).astype(int)
    cy, cx = np.nonzero(core)
    d2 = (cx - px) ** 2 + (cy - py) ** 2
    k = int(np.argmin(d2))
    if d2[k] * CELL * CELL > 1.0:
        return None  # the node is not on the observed floor
    own = {int(lab[cy[k], cx[k]])}
    if stood_at is not None and len(stood_at):
        ij = np.floor((np.asarray(stood_at, dtype=float)[:, :2] - origin) / CELL).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < core.shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < core.shape[0])
        # each cell within reach of a core takes its label (-1: none within reach)
        spread = ndimage.grey_dilation(np.where(core, lab, -1), size=2 * round(STOOD_REACH / CELL) + 1)
        at = spread[ij[ok, 1], ij[ok, 0]]
        counts = np.bincount(at[at >= 0])
        own |= {int(s) for s in np.flatnonzero(counts >= STOOD_MIN)}
    return disk_dilate(np.isin(lab, list(own)), (AREA_CUT + 0.1) / CELL) & region


def _split_with_other_nodes(objects, area: np.ndarray | None, origin: np.ndarray, pos, other_nodes) -> list[int]:
    """Hand objects nearer another place of the same open space to that place (duplicate detections);
    the places that compete, returned.

    The places that compete are those standing in the node's own area; without an area (no room or
    corridor cut out: outdoors, or the node's floor unseen) every nearby place does, a plain Voronoi
    split, so that an object between two places is counted by exactly one. Each place judges from the
    centre it measures itself: ``hand_over`` decides the near-boundary cases with the rivals' own
    measurements."""
    rivals = []
    for nid, xyz in other_nodes.items():
        cx, cy = np.floor((np.asarray(xyz[:2], dtype=float) - origin) / CELL).astype(int)
        if area is None or (0 <= cx < area.shape[1] and 0 <= cy < area.shape[0] and area[cy, cx]):
            rivals.append((int(nid), np.asarray(xyz[:2], dtype=float)))
    if not rivals:
        return []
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
    return sorted(r[0] for r in rivals)


APART_HEIGHT = 1.1  # m: where shelf-high and barrel-high furniture merge into one footprint, the
# columns under this are one part and the rest another
APART_LENGTH = 1.5  # m: ... in a footprint at least this long (one object's two heights stay one)
APART_CELLS = 8  # ... each part at least this many cells (0.02 m2)


def _tall_apart_from_low(lab: np.ndarray, colmax: np.ndarray, near_structure: np.ndarray) -> np.ndarray:
    """``lab`` (component labels, -1 outside) with each component that would be taken for a remnant of
    the wall (``REMNANT_HEIGHT`` high, touching ``near_structure``) and joins tall columns to low ones
    over ``APART_LENGTH`` or more cut in two by column height (``APART_HEIGHT``), each part labelled
    apart. A shelf along a wall, a drum and a crate against its end are one footprint once a vibrating
    sensor smears the 10 cm between them shut, and all of it was wall. The low cells beside tall ones
    go with the tall part: a shelf's end whose top is unseen is the shelf's, not a column of its own."""
    out = lab.copy()
    nxt = int(lab.max()) + 1
    for comp in np.flatnonzero(np.bincount(lab[lab >= 0])):
        mask = lab == comp
        ys, xs = np.nonzero(mask)
        if max(int(np.ptp(xs)), int(np.ptp(ys))) * CELL < APART_LENGTH:
            continue
        if colmax[mask].max() < REMNANT_HEIGHT or not (mask & near_structure).any():
            continue  # measured whole, as it is
        tall = mask & (colmax >= APART_HEIGHT)
        tall |= mask & dilate(tall, 1)
        low = mask & ~tall
        if tall.sum() < APART_CELLS or low.sum() < APART_CELLS:
            continue
        for part in (tall, low):
            sub = np.where(part, label(dilate(part, 2)), -1)
            for k in np.flatnonzero(np.bincount(sub[sub >= 0])):
                out[sub == k] = nxt
                nxt += 1
    return out


CONTEST = 1.5  # m: an object whose centre is this much nearer this place than a rival's is this place's
# without asking the rival. No more than the reach of ``_one_object``, so that the rival, judging from
# its own centre of the object, cannot think it its own (the two centres are at most that far apart).


def _in_own_space(o: ObjectInfo) -> bool:
    """In the place's own room or corridor (counted there, or handed to a place of the same space)."""
    return o.in_node_area or o.nearer_node is not None


def _one_object(a: ObjectInfo, b: ObjectInfo) -> bool:
    """Two places' measurements of one object: centres nearer than half the longer one's length (at
    least 0.5 m: a column's centre moves with the side seen; at most ``CONTEST``). What each takes it
    for may differ (a jamb from one side, a free-standing column from the other): the place nearer it
    describes it."""
    reach = min(max(0.5, max(a.length, b.length) / 2), CONTEST)
    return float(np.hypot(a.centre[0] - b.centre[0], a.centre[1] - b.centre[1])) < reach


def _its_measurement(o: ObjectInfo, other: Measurements | None) -> ObjectInfo | None:
    """The object of another place's own space that is ``o`` (``_one_object``; the nearest if several)."""
    same = [t for t in (other.objects if other is not None else []) if _in_own_space(t) and _one_object(o, t)]
    return min(same, key=lambda t: float(np.hypot(t.centre[0] - o.centre[0], t.centre[1] - o.centre[1])), default=None)


def hand_over(
    m: Measurements,
    places: dict[int, Any],
    measured_at: Callable[[int], Measurements | None],
) -> Measurements:
    """``m`` with each of its own objects' owner decided with the places it competes with
    (``m.same_space``, positions in ``places``), from what they measure themselves (``measured_at(id)``:
    that place's ``measure``, None when it cannot be read).

    An object goes to a rival that measures it too (``_one_object``) and stands nearer the mean of the two
    places' centres of it. Both places compute the same mean, so they decide alike: exactly one of
    them counts it, where each judging from its own centre may both count it (or neither). An object
    nearer (by this place's centre) a place that measures no object there stays that place's, as
    ``measure`` decided: its nearer view takes the points for no object (a wall's end, a jamb, the floor)."""
    out = m.model_copy(deep=True)
    rivals = [(n, np.asarray(places[n][:2], dtype=float)) for n in out.same_space if n in places]
    if out.position is None or not rivals:
        return out
    here = np.asarray(out.position[:2], dtype=float)
    theirs: dict[int, Measurements | None] = {}
    for o in out.objects:
        if not _in_own_space(o):
            continue  # beyond a wall or a door opening: not this place's to hand over
        c = np.asarray(o.centre[:2], dtype=float)
        owner, owner_d, measuring = None, 0.0, set()
        for nid, at in rivals:
            if float(np.linalg.norm(c - at) - np.linalg.norm(c - here)) >= CONTEST:
                continue
            if nid not in theirs:
                theirs[nid] = measured_at(nid)
            t = _its_measurement(o, theirs[nid])
            if t is None:
                continue
            measuring.add(nid)
            mid = (c + np.asarray(t.centre[:2], dtype=float)) / 2
            d = float(np.linalg.norm(mid - at))
            if d < float(np.linalg.norm(mid - here)) and (owner is None or d < owner_d):
                owner, owner_d = nid, d
        if owner is None and o.nearer_node is not None and o.nearer_node not in measuring:
            owner = o.nearer_node
        o.in_node_area, o.nearer_node = owner is None, owner
    return out


# --------------------------------------------------------------------------------------------------
# measure


def measure(
    points: np.ndarray,
    position: np.ndarray | None = None,
    *,
    robot_width: float = 0.6,
    robot_height: float = 1.2,
    other_nodes: dict[int, Any] | None = None,
    stood_at: np.ndarray | None = None,
) -> Measurements:
    """Measure a node's cloud ((N,3) odometry frame, z up). Deterministic: the same points give the same numbers.

    ``stood_at`` ((K,2)): where the robot stood for the node's scans; the rooms it stood in are the
    node's own area with the one its position is in (``_node_area``).

    ``other_nodes`` ({id: position}) are the datagraph's other places nearby. Snapshots overlap, so an
    object near the boundary of two places in the same open space (a corridor) is seen by both; it is
    counted only by the place it is nearest to (a Voronoi split), the other reports it as
    ``nearer_node``. Places beyond walls (not in this node's area) do not compete; where no area is cut
    out (outdoors, no walls or doors), every place in ``other_nodes`` does. The places that compete are
    ``same_space``. Each place judges here from the centre it measures itself; ``hand_over`` decides
    again from what the competing places measure, so that two places decide alike.
    """
    p = finite_points(points)
    pos = None if position is None else [float(v) for v in np.asarray(position, dtype=float).ravel()[:3]]
    m = Measurements(n_points=int(len(p)), position=pos, robot_width_m=robot_width)
    if len(p) < 50:
        m.notes.append("too few points to measure")
        return m
    p = remove_outliers(p)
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

    # Horizontal surfaces: the floor plane and the ceiling (geometry.floor).
    floor = estimate_floor(p, pos)
    if floor is None:
        m.notes.append("no horizontal floor surface found")
        return m
    floor_z_at = floor.z_at
    m.floor_z = round(floor.z, 3)
    m.floor_tilt_deg = round(floor.tilt_deg, 2)
    if floor.ceiling_z is not None and floor.room_height is not None:
        m.ceiling_z = round(floor.ceiling_z, 3)
        m.room_height = round(floor.room_height, 3)
    h = floor.heights_above(p)
    ceil_h = m.room_height

    # Grid (5 cm) of the area.
    origin = p[:, :2].min(axis=0) - 2 * CELL
    ij = np.floor((p[:, :2] - origin) / CELL).astype(np.int64)
    W, H = int(ij[:, 0].max()) + 3, int(ij[:, 1].max()) + 3

    def grid(sel: np.ndarray) -> np.ndarray:
        g = np.zeros((H, W), dtype=bool)
        g[ij[sel, 1], ij[sel, 0]] = True
        return g

    floor_seen = grid(np.abs(h) <= FLOOR_SEEN)
    wall_h = WALL_HEIGHT if ceil_h is None else min(WALL_HEIGHT, ceil_h - 0.3)
    top_band = 2.5 if ceil_h is None else ceil_h - 0.15
    band = (h >= FLOOR_BAND) & (h <= top_band)
    # A cell holds an object where its points rise above the floor by more than the floor's own
    # spread; the lower points of such a cell are the object's too.
    lift = floor_lift(h)
    occupied = grid(band & (h >= lift))
    colmax = np.full((H, W), -np.inf)
    np.maximum.at(colmax, (ij[band, 1], ij[band, 0]), h[band])
    tall = occupied & (colmax >= wall_h)

    # Structure: tall columns, long straight runs, thin fragments beside them.
    cy, cx = np.nonzero(occupied)
    centres, column = np.c_[cx, cy] * CELL, colmax[cy, cx]
    structure = tall.copy()
    on_line, lines, wall_dir, openings = hough_walls(centres, column, WALL_MIN_LENGTH, WALL_BAND)
    structure[cy[on_line], cx[on_line]] = True
    # Walls are seen 10-20 cm thick (range noise, drift between visits) and broken at corners and
    # door jambs: everything within WALL_BAND of a wall line (extended WALL_EXTEND past its ends,
    # through corners) is wall too.
    towards = None if pos is None else np.asarray(pos[:2]) - origin  # the node, in the cells' frame
    band_cells = wall_band(
        centres, lines, WALL_BAND, WALL_EXTEND, column < LOW_COLUMN, towards, column < wall_h, openings
    )
    structure[cy[band_cells], cx[band_cells]] = True
    candidates = occupied & ~structure
    lab = label(dilate(candidates, 2)) if candidates.any() else np.full((H, W), -1)  # gaps <= 0.2 m
    near_structure = dilate(structure, 2)
    lab = _tall_apart_from_low(np.where(candidates, lab, -1), colmax, near_structure)
    # Never-observed space: beyond the walls. Cells next to it are the boundary of the observed area.
    known = fill_holes(close(floor_seen | occupied, 0.6))
    near_unknown = disk_dilate(~known, BOUNDARY / CELL)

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
        obj = measure_object(0, p[sel], h[sel], floor_z_at)
        if obj.height < 0.12:
            continue  # floor bump, cable, noise
        comp_mask = lab == comp
        touches = bool((comp_mask & near_structure).any())
        thin_bit = obj.width <= THIN and (obj.n_points < 60 or obj.height >= 1.8)
        if touches and (obj.height >= REMNANT_HEIGHT or thin_bit):
            structure |= comp_mask  # a remnant of the wall beside it (door jamb, sparse wall bit)
            continue

        def split(idx: np.ndarray, o: ObjectInfo) -> list[np.ndarray] | None:
            if o.height < 0.8 or o.length < 0.45:
                return None
            # Context: band points >= 0.3 m high within 0.6 m of the object's box, not its own.
            (x0, y0), (x1, y1) = p[idx, :2].min(axis=0) - 0.6, p[idx, :2].max(axis=0) + 0.6
            ctx = ctx_pool[(ctx_x >= x0) & (ctx_x <= x1) & (ctx_y >= y0) & (ctx_y <= y1)]
            ctx = ctx[~np.isin(ctx, idx)]
            viewer = None if pos is None else np.asarray(pos[:2])
            return split_columns(p[idx], h[idx], p[ctx], viewer) or split_drum_row(p[idx], h[idx], viewer)

        boundary = near_unknown[comp_mask].mean() >= 0.5 and obj.height >= 1.0 and obj.width <= BOUNDARY_WIDTH
        along = nearest_wall_direction(np.asarray(obj.centre[:2]) - origin, lines, LEAF_REACH)
        if boundary or _door_leaf(obj, touches, wall_dir, along):
            structure |= comp_mask  # the outer boundary of what was observed (walls), or a door leaf
            continue
        parts = split(np.flatnonzero(sel), obj)
        if parts is None and obj.height < 0.8 and not obj.person_sized:
            # boxes in a row, 0.1-0.2 m apart (not a body: seen from its feet, its neck is such a gap)
            parts = split_at_gaps(p[sel])
        if parts is not None:  # a row of columns standing close together (cylinders, posts)
            todo, depth = [np.flatnonzero(sel)[k] for k in parts], 0
            while todo and depth < 4:  # parts may be rows themselves (the first cut was across them)
                nxt: list[np.ndarray] = []
                for idx in todo:
                    part = measure_object(0, p[idx], h[idx], floor_z_at)
                    sub = split(idx, part)
                    if sub is not None and depth < 3:
                        nxt.extend(idx[k] for k in sub)
                        continue
                    part_touches = bool(near_structure[ij[idx, 1], ij[idx, 0]].any())
                    part.person_sized = part.person_sized and not (part_touches and part.posture == "standing")
                    _set_touches(part, part_touches)
                    objects.append(part)
                todo, depth = nxt, depth + 1
            continue
        if obj.width <= PANEL_WIDTH and obj.length >= 0.9 and obj.height >= 1.0:
            structure |= comp_mask  # a wall segment too short for the line finder (between doors)
            continue
        if obj.posture == "standing" and touches:
            obj.person_sized = False  # door jambs, pilasters, pipes and panels on walls look the same
        _set_touches(obj, touches)
        objects.append(obj)
    objects.sort(key=lambda o: (round(o.centre[0], 1), round(o.centre[1], 1)))
    for o in objects:
        if o.person_sized and o.posture == "lying" and floor_under(o, p, h) >= LYING_HIDES_FLOOR:
            o.person_sized = False  # the floor is seen through it: floor spread upwards, not a body
    area = _node_area(known, structure, origin, pos, stood_at)
    for i, o in enumerate(objects):
        o.id = i
        if area is not None:
            cx_, cy_ = np.floor((np.asarray(o.centre[:2]) - origin) / CELL).astype(int)
            y0, y1, x0, x1 = max(cy_ - 2, 0), cy_ + 3, max(cx_ - 2, 0), cx_ + 3
            o.in_node_area = bool(area[y0:y1, x0:x1].any())
    partial = [o for o in objects if may_be_part_of_a_body(o)]
    if partial:
        seen = floor_seen | occupied
        for o in partial:
            o.end_unseen = _an_end_unseen(o, seen, origin)
    if pos is not None and other_nodes:
        m.same_space = _split_with_other_nodes(objects, area, origin, pos, other_nodes)
    m.objects = objects
    m.structure_cells_m2 = round(float(structure.sum()) * CELL * CELL, 2)

    # Floor area and clearance (obstacles: anything up to robot height).
    filled = close(floor_seen, 0.2)  # lidar ring gaps up to 0.4 m
    # Obstacles for the robot: cells with points up to robot height; lone points (stray returns) skipped.
    low = (h >= FLOOR_BAND) & (h <= robot_height)
    counts = np.zeros((H, W), dtype=np.int64)
    np.add.at(counts, (ij[low, 1], ij[low, 0]), 1)
    obstacle = counts > 0
    obstacle &= (counts >= 2) | (neighbour_count(obstacle) >= 1)
    m.floor_area_seen_m2 = round(float(filled.sum()) * CELL * CELL, 2)
    m.free_floor_area_m2 = round(float((filled & ~dilate(obstacle, 1)).sum()) * CELL * CELL, 2)
    if pos is not None:
        m.observed_near = round(observed_fraction(floor_seen, obstacle, origin + CELL / 2, pos), 3)
    below = float(np.mean(h < -BELOW_FLOOR))
    if below > MAX_BELOW_FLOOR:
        m.floor_unreliable = f"{100 * below:.0f}% of the points lie more than {100 * BELOW_FLOOR:.0f} cm below it"
        m.clearance_unknown = f"the floor estimate is unreliable ({m.floor_unreliable})"
    elif m.observed_near is not None and m.observed_near < MIN_OBSERVED:
        m.clearance_unknown = (
            "the floor around the robot is not seen well enough to measure a gap "
            f"({100 * m.observed_near:.0f}% of the area within {VIEW_RADIUS:g} m observed)"
        )
    else:
        gap, where, axis_deg = clearance(floor_seen, obstacle, origin + CELL / 2, pos)
        m.clearance_m, m.clearance_at, m.clearance_axis_deg = gap, where, axis_deg
        if gap is not None:
            m.passable = bool(gap >= robot_width)
        else:
            m.clearance_unknown = "too little floor was seen to measure a gap"
    if m.clearance_unknown is not None:
        m.notes.append(f"clearance unknown: {m.clearance_unknown}")
    if ceil_h is None:
        m.notes.append("no ceiling seen")
    return m


# --------------------------------------------------------------------------------------------------
# Text


def summary_text(m: Measurements, describe_objects: bool = True) -> str:
    """A short factual text of the measurements (also the text part real LMMs receive).
    ``describe_objects=False``: the objects here are counted, not described (a caller lists them)."""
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
    if here and not describe_objects:
        parts.append(f"{len(here)} object(s) on the floor here (the nearest listed below).")
    elif here:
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
    elif m.clearance_unknown is not None:
        parts.append(f"Clearance unknown: {m.clearance_unknown}.")
    text = " ".join(parts)
    return text if len(text) <= 800 else text[:797] + "..."
