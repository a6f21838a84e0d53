"""Segmentation: cut the registered trajectory into places (nodes) and join neighbouring places.

A node is a place: the points of every scan taken there, registered into one cloud, and a pose: that
of the member scan nearest the centre of the member scans (while building, the pose of the scan that
opened the place is the reference for joining it). A scan joins the nearest node within ``node_spacing`` that it can
see (no wall in between in the free-space map); otherwise it starts a new node. Coming back to a place
therefore joins the old node again: a revisit is one node, not two.

Edges: ``traversed`` between places the robot drove between directly (consecutive scans in different
nodes); ``proximity`` between places within ``proximity_radius`` that the robot did not drive between,
only where the free-space map shows a robot-wide, obstacle-free corridor over observed floor.

Node clouds are flushed to their PLY file when the robot leaves the place (and merged again on a
revisit, the revisit's points first laid onto the earlier cloud: build.align), so memory stays flat
however long the log is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from datagraph_cli.build.align import moved, register_onto
from datagraph_cli.build.kiss import voxel_downsample
from datagraph_cli.geometry.cloud import remove_outliers
from datagraph_cli.geometry.floor import FLOOR_BAND, estimate_floor
from datagraph_cli.io.ply import read_ply, write_ply


class SegmentConfig(BaseModel):
    """How the trajectory is cut into places."""

    model_config = ConfigDict(allow_inf_nan=False)  # inf and nan are never a distance or a count

    node_spacing: float = Field(
        default=3.0, gt=0, description="a new node when the robot is farther than this (m) from every node it can see"
    )
    snapshot_radius: float = Field(
        default=5.0,
        gt=0,
        description="a node keeps points within this horizontal distance (m) of the robot while it was there",
    )
    node_voxel: float = Field(default=0.05, gt=0, description="voxel size (m) of the node snapshot")
    max_points_per_node: int = Field(
        default=40000, ge=1000, description="point budget of one node's PLY (coarser voxels when exceeded)"
    )
    proximity_radius: float | None = Field(
        default=None, description="max length (m) of a proximity edge; default 1.5 x node_spacing"
    )
    robot_radius: float = Field(
        default=0.25, gt=0, description="half the robot's width (m): proximity edges need this much clearance"
    )
    robot_height: float = Field(
        default=1.2, gt=0, description="obstacles are points from 0.15 m above the floor up to this height (m)"
    )
    grid_cell: float = Field(default=0.1, gt=0, description="cell size (m) of the 2D free-space map")
    keyframe_distance: float = Field(
        default=0.2,
        ge=0,
        description="a scan adds points once the robot moved this far (m) since the last one that did",
    )
    keyframe_angle: float = Field(default=8.0, ge=0, description="... or turned this much (degrees)")
    saturated_keyframe_factor: float = Field(
        default=2.5,
        ge=1,
        description="keyframe spacing factor in a place that already "
        "holds 4x its point budget (dense lidars: the budget coarsens it anyway)",
    )
    # The map is updated less often than the node clouds: fewer updates confirm fewer stray obstacle
    # cells (a cell counts once two updates saw it), and stray cells block sight lines, splitting rooms
    # and corridors into extra nodes. Walls are still seen often enough that no more nodes reach deep
    # into two rooms and no proximity edge joins two rooms (checked against the 200-room log's ground
    # truth; the figures are in bench/RESULTS.md).
    map_keyframe_distance: float = Field(
        default=0.5,
        ge=0,
        description="a keyframe also updates the free-space map once the "
        "robot moved this far (m) since the last update (0: every keyframe)",
    )
    map_keyframe_angle: float = Field(
        default=30.0,
        ge=0,
        description="... or turned this much (degrees; matters for a lidar that does not see all around)",
    )


def fit_budget(points: np.ndarray, voxel: float, budget: int) -> tuple[np.ndarray, float]:
    """Voxel-downsample, coarsening the voxel until the cloud fits the point budget."""
    out = voxel_downsample(points, voxel)
    while len(out) > budget:
        voxel *= 1.25
        out = voxel_downsample(out, voxel)
    return out, voxel


class FreeSpaceMap:
    """A 2D map of what the robot saw: obstacle cells (points at robot height) and observed floor cells."""

    OBSERVE_RANGE = 5.0  # m: cells are marked from points this close to the sensor
    SIGHT_MARGIN = 0.05  # m: an obstacle blocks sight from this far below the sensor's height up ...
    SIGHT_BAND = 0.3  # m: ... to this far above it (or the robot's height, if higher)

    def __init__(self, cell: float, robot_height: float) -> None:
        self.cell = cell
        self.robot_height = robot_height
        self.occupied: set[int] = set()
        # Cells whose obstacle reaches the sensor's height: these block a sight line. The lidar sees
        # over anything lower (a person lying on the floor, a low box), so those do not split a place.
        self.blocking: set[int] = set()
        self._blocking_once: set[int] = set()
        self.floor: set[int] = set()
        self._seen_once: set[int] = set()
        self._height: float | None = None
        self._sensor_heights: list[float] = []
        self._median, self._median_of = 0.0, 0

    # A cell's key, one int per cell (|ix|, |iy| < 2**31): ix in the high 32 bits and, in the low 32,
    # iy plus ix times an odd constant. A set puts an int in the slot its low bits pick (an int hashes
    # to itself), so with iy alone there every cell of a map row would start in the same slot and set
    # updates and lookups, most of the map's cost, would collide.
    KEY_MIX = 0x9E3779B1

    @staticmethod
    def _key(ix, iy):
        """The cell key of int64 arrays ``ix``, ``iy`` (or of two Python ints: the same value)."""
        return (ix << 32) | ((iy + ix * FreeSpaceMap.KEY_MIX) & 0xFFFFFFFF)

    def sensor_height(self) -> float | None:
        """Height of the sensor above the floor, estimated from the first scans (None: no floor seen)."""
        if self._height is None and self._sensor_heights:
            n = len(self._sensor_heights)
            if self._median_of != n:  # recomputed only when an estimate was added
                self._median, self._median_of = float(np.median(self._sensor_heights)), n
            if n < 20:
                return self._median
            self._height = self._median  # settled: the first 20 floor estimates decide
        return self._height

    def _estimate_floor(self, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray) -> None:
        """From the points' offsets from the sensor: the floor (``geometry.floor``, the analyst's) of
        the points below the sensor near the robot, its height under the sensor."""
        horiz = np.hypot(dx, dy)
        below = (horiz > 0.5) & (horiz < 4.0) & (dz < -0.15)
        if np.count_nonzero(below) < 50:
            return
        floor = estimate_floor(remove_outliers(np.c_[dx[below], dy[below], dz[below]]), at=(0.0, 0.0))
        if floor is not None:
            self._sensor_heights.append(-floor.z)

    def add_scan(self, world_points: np.ndarray, sensor_pos: np.ndarray) -> None:
        x, y = world_points[:, 0], world_points[:, 1]
        dx, dy, rel_z = x - sensor_pos[0], y - sensor_pos[1], world_points[:, 2] - sensor_pos[2]
        if len(self._sensor_heights) < 20:
            self._estimate_floor(dx, dy, rel_z)
        # Only nearby points: far away, a fraction of a degree of pitch error lifts the floor into
        # the obstacle band. And a cell is an obstacle only once two scans agree (noise, stray returns).
        # The tests are masks over all points, and only the points they pick get a cell: cheaper than
        # copying the near points first (the caller has usually cropped to this range already).
        near = dx * dx + dy * dy < self.OBSERVE_RANGE * self.OBSERVE_RANGE
        h = self.sensor_height()
        if h is None:
            obstacle = near & (rel_z > -0.3) & (rel_z < 0.5)
        else:
            above_floor = rel_z + h
            obstacle = near & (above_floor > 0.2) & (above_floor < self.robot_height)
            self.floor.update(self._cells(x, y, near & (np.abs(above_floor) < FLOOR_BAND)))
        cells = self._cells(x, y, obstacle)
        self.occupied.update(self._seen_once.intersection(cells))
        self._seen_once.update(cells)
        if h is None:
            tall = cells
        else:
            top = max(self.robot_height, h + self.SIGHT_BAND)
            tall = self._cells(x, y, near & (above_floor > h - self.SIGHT_MARGIN) & (above_floor < top))
        self.blocking.update(self._blocking_once.intersection(tall))
        self._blocking_once.update(tall)

    def _cells(self, x: np.ndarray, y: np.ndarray, mask: np.ndarray) -> list[int]:
        """The distinct cell keys of the points ``mask`` picks. A wall's beams stack many points in
        one cell: sorted, the duplicates are neighbours and drop out in numpy, before the (costly)
        Python ints are made and hashed."""
        ix = np.floor(np.compress(mask, x) / self.cell).astype(np.int64)
        iy = np.floor(np.compress(mask, y) / self.cell).astype(np.int64)
        keys = self._key(ix, iy)
        if len(keys) < 2:
            return keys.tolist()
        keys.sort()
        keep = np.empty(len(keys), dtype=bool)
        keep[0] = True
        np.not_equal(keys[1:], keys[:-1], out=keep[1:])
        return keys[keep].tolist()

    def mark_traversed(self, xy: np.ndarray) -> None:
        """The robot stood here: floor (plain Python for one point: numpy's per-call cost outweighs the work)."""
        ix, iy = math.floor(float(xy[0]) / self.cell), math.floor(float(xy[1]) / self.cell)
        self.floor.add(self._key(ix, iy))

    def segment_clear(
        self, a: np.ndarray, b: np.ndarray, radius: float, need_floor: float = 0.0, skip_ends: float = 0.0
    ) -> bool:
        """True when a disc of ``radius`` can slide from a to b without touching an obstacle cell and at
        least ``need_floor`` of the way lies over observed floor. ``skip_ends`` metres at either end are
        not checked (robot positions: known free, but maybe a few cm from a door jamb).

        ``radius`` 0 (and no floor asked) is a *sight line*: only obstacles that reach the sensor's
        height block it (``blocking``), as they block the lidar."""
        a, b = np.asarray(a[:2], float), np.asarray(b[:2], float)
        ab = b - a
        length = math.sqrt(ab.dot(ab))  # what np.linalg.norm(ab) computes, without its argument handling
        if length <= 2 * skip_ends:
            return True
        n = max(2, int(math.ceil(length / (self.cell / 2))) + 1)
        f0 = skip_ends / length if length else 0.0
        if radius <= 0 and need_floor <= 0:  # a sight line, asked for every scan: plain Python is faster
            (ax, ay), (abx, aby), c = a.tolist(), ab.tolist(), self.cell
            step = (1.0 - 2 * f0) / (n - 1)
            occupied, mix, floor = self.blocking, self.KEY_MIX, math.floor
            for i in range(n):
                f = f0 + i * step
                ix, iy = floor((ax + abx * f) / c), floor((ay + aby * f) / c)
                if ((ix << 32) | ((iy + ix * mix) & 0xFFFFFFFF)) in occupied:  # _key, inline
                    return False
            return True
        samples = a + (b - a) * np.linspace(f0, 1.0 - f0, n)[:, None]
        r = int(math.ceil(radius / self.cell))
        offs = [
            (dx, dy)
            for dx in range(-r, r + 1)
            for dy in range(-r, r + 1)
            if (dx * dx + dy * dy) * self.cell**2 <= radius**2
        ]
        centre = np.floor(samples / self.cell).astype(np.int64)
        for dx, dy in offs:
            keys = self._key(centre[:, 0] + dx, centre[:, 1] + dy)
            if not self.occupied.isdisjoint(keys.tolist()):
                return False
        if need_floor > 0 and self.floor:
            on_floor = sum(k in self.floor for k in self._key(centre[:, 0], centre[:, 1]).tolist())
            return on_floor >= need_floor * len(centre)
        return True


@dataclass
class Place:
    id: int
    pose: np.ndarray  # 4x4 pose of the scan that created the place
    visits: list[list[int]] = field(default_factory=list)  # [t0_ns, t1_ns] per visit
    scans: int = 0
    poses: list[np.ndarray] = field(default_factory=list)  # every member scan's pose (16 floats each)
    chunks: list[np.ndarray] = field(default_factory=list)  # the points gathered since the last flush
    pending: int = 0  # points in chunks
    on_disk: bool = False
    points: int = 0
    voxel: float = 0.0
    saturated: bool = False  # its cloud is known to exceed the point budget (coarsened to fit)
    # Points of scans taken where the odometry was degraded: the cloud only when no trusted scan saw
    # the place (held apart, thinned, in memory: degraded stretches are short).
    untrusted: list[np.ndarray] = field(default_factory=list)
    trusted_cloud: bool = True  # False: its cloud comes from degraded scans only
    final_pose: np.ndarray | None = None  # set by Segmenter.finish: the medoid member pose

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3, 3]

    def medoid_pose(self) -> np.ndarray:
        """The member scan's pose nearest the centre of all member positions: the place's representative pose."""
        xyz = np.array([p[:3, 3] for p in self.poses])
        return self.poses[int(np.argmin(np.linalg.norm(xyz - xyz.mean(axis=0), axis=1)))]


class Segmenter:
    """Assigns registered scans to places, accumulates their clouds, and derives the edges."""

    KEEP_IN_MEMORY = 3  # places whose clouds stay in memory before the oldest is flushed
    # Two places this near (x node_spacing) are one unless a wall stands between them.
    NEAR_FRACTION = 0.4
    THIN_AT = 4096  # a keyframe with more points near the robot is voxel-thinned as it is added

    def __init__(self, config: SegmentConfig, nodes_dir: Path) -> None:
        self.config = config
        self.nodes_dir = nodes_dir
        self.places: list[Place] = []
        self.traversed: dict[tuple[int, int], int] = {}
        self.map = FreeSpaceMap(config.grid_cell, config.robot_height)
        self._positions: np.ndarray = np.zeros((0, 3))
        self._current: Place | None = None
        self._recent: list[Place] = []
        self._last_key: np.ndarray | None = None  # pose of the last keyframe
        self._last_map: np.ndarray | None = None  # pose of the last free-space map update
        self._key_due = False  # a place was entered on a scan without points: the next one is a keyframe

    def ply_name(self, place_id: int) -> str:
        return f"nodes/{place_id}.ply"

    def _choose_place(self, pos: np.ndarray) -> Place | None:
        if not self.places:
            return None
        d = np.linalg.norm(self._positions[:, :2] - pos[:2], axis=1)
        for i in np.argsort(d, kind="stable"):
            if d[i] > self.config.node_spacing:
                break
            # Near enough to be the same place, unless a wall stands between (a room behind the corridor).
            if self.map.segment_clear(self._positions[i], pos, radius=0.0, skip_ends=0.25):
                return self.places[i]
            # Very near, a blocked sight line may be a door jamb or one stray cell rather than a wall: a
            # wall also blocks the lines beside it, a robot's radius to either side.
            if d[i] <= self.NEAR_FRACTION * self.config.node_spacing and self._sight_beside(self._positions[i], pos):
                return self.places[i]
        return None

    def _sight_beside(self, a: np.ndarray, b: np.ndarray) -> bool:
        """True when a sight line parallel to a-b, offset by the robot's radius to either side, is clear."""
        ab = b[:2] - a[:2]
        n = float(np.hypot(ab[0], ab[1]))
        if n < 1e-9:
            return True
        side = np.array([-ab[1], ab[0]]) / n * self.config.robot_radius
        return any(
            self.map.segment_clear(a[:2] + k * side, b[:2] + k * side, radius=0.0, skip_ends=0.25) for k in (-1.0, 1.0)
        )

    @staticmethod
    def _moved(last: np.ndarray | None, pose: np.ndarray, distance: float, angle_deg: float) -> bool:
        """True when ``pose`` is at least ``distance`` m or ``angle_deg`` degrees from ``last`` (or no last)."""
        if last is None:
            return True
        d = pose[:3, 3] - last[:3, 3]
        if math.sqrt(float(d @ d)) >= distance:
            return True
        cos = (float(np.einsum("ij,ij->", last[:3, :3], pose[:3, :3])) - 1.0) / 2.0  # trace(last^T pose)
        return math.degrees(math.acos(min(1.0, max(-1.0, cos)))) >= angle_deg

    def _is_keyframe(self, pose: np.ndarray, place: Place) -> bool:
        """Consecutive scans overlap almost entirely: only a scan taken after the robot moved or turned
        enough (or the first in a place) adds its points to the node cloud. Once a place holds several
        times its point budget (a dense lidar), or its thinned cloud was already over budget, keyframes
        are spaced ``saturated_keyframe_factor`` times wider: the budget thins the cloud to a coarser
        voxel anyway."""
        budget = self.config.max_points_per_node
        f = self.config.saturated_keyframe_factor if place.saturated or place.pending > 4 * budget else 1.0
        return self._moved(self._last_key, pose, f * self.config.keyframe_distance, f * self.config.keyframe_angle)

    def add(self, stamp_ns: int, pose: np.ndarray, sensor_points: np.ndarray | None, map_trusted: bool = True) -> int:
        """Add one registered scan (points in the sensor frame at ``pose``); returns its node id.

        ``sensor_points`` None: the scan's points were not kept (a replay of spooled keyframes): it
        joins a place, and the next scan with points is a keyframe if this one would have had to be.
        ``map_trusted`` False: the scan's pose is known to be unreliable (a degraded stretch of
        odometry): its points stay out of the free-space map, where a misplaced wall would cut sight
        lines across a corridor, and out of the place's cloud when a trusted scan saw the place too
        (a smeared copy of a room blended with a sharp one): only a place no trusted scan saw is
        built from them."""
        pos = pose[:3, 3]
        self.map.mark_traversed(pos[:2])
        place = self._choose_place(pos)
        if place is None:
            place = Place(id=len(self.places), pose=pose.copy())
            self.places.append(place)
            self._positions = np.vstack([self._positions, pos])
        prev = self._current
        entered = place is not prev
        if entered:
            if prev is not None:
                self.traversed[(min(prev.id, place.id), max(prev.id, place.id))] = 1
            # Keep the last few places in memory (the robot often flips between two at a boundary);
            # flush the one left longest ago to its PLY.
            if place in self._recent:
                self._recent.remove(place)
            self._recent.append(place)
            if len(self._recent) > self.KEEP_IN_MEMORY:
                self._flush(self._recent.pop(0))
            place.visits.append([stamp_ns, stamp_ns])
            self._current = place
        place.visits[-1][1] = stamp_ns
        place.scans += 1
        place.poses.append(pose.copy())
        if sensor_points is None:
            self._key_due |= entered
            return place.id
        entered, self._key_due = entered or self._key_due, False
        if not (entered or self._is_keyframe(pose, place)):
            return place.id
        self._last_key = pose.copy()
        world = np.dot(sensor_points, pose[:3, :3].T)  # np.dot: cheaper than @ on (N,3)x(3,3)
        for k in range(3):  # + pos by column: adding a (3,) to each row runs numpy's inner loop per row
            world[:, k] += pos[k]
        # Only what lies near the robot counts (snapshot and map).
        reach = max(self.config.snapshot_radius, self.map.OBSERVE_RANGE)
        d2 = (world[:, 0] - pos[0]) ** 2 + (world[:, 1] - pos[1]) ** 2
        world = np.compress(d2 <= reach * reach, world, axis=0)  # the rows world[mask] picks, cheaper
        # The free-space map: every 0.5 m by default (see SegmentConfig.map_keyframe_distance).
        update_map = entered or self._moved(
            self._last_map, pose, self.config.map_keyframe_distance, self.config.map_keyframe_angle
        )
        if len(world) > self.THIN_AT:
            # A dense scan is thinned to the node voxel at once: the cloud keeps these same points (one
            # per voxel, the first seen), held and flushed at a third of the size, and the map's 10 cm
            # cells see the same occupancy from fewer points.
            world = voxel_downsample(world, self.config.node_voxel)
        if update_map and map_trusted:
            self._last_map = pose.copy()
            self.map.add_scan(world, pos)
        # What the robot saw around itself while in this place (a room walked through is covered whole).
        if self.config.snapshot_radius < reach:
            world = np.compress(
                np.hypot(world[:, 0] - pos[0], world[:, 1] - pos[1]) <= self.config.snapshot_radius, world, axis=0
            )
        if not map_trusted:
            place.untrusted.append(world)
            if sum(len(c) for c in place.untrusted) > 8 * self.config.max_points_per_node:
                place.untrusted = [voxel_downsample(np.concatenate(place.untrusted), self.config.node_voxel)]
            return place.id
        place.chunks.append(world)
        place.pending += len(world)
        if place.pending > 8 * self.config.max_points_per_node:  # a long stay: thin what is held
            place.chunks = [voxel_downsample(np.concatenate(place.chunks), self.config.node_voxel)]
            place.pending = len(place.chunks[0])
            place.saturated |= place.pending > self.config.max_points_per_node
        return place.id

    def _flush(self, place: Place) -> None:
        """Write the place's cloud to its PLY (merging what an earlier visit wrote) and free the memory."""
        if not place.chunks:
            return
        path = self.nodes_dir.parent / self.ply_name(place.id)
        # A revisit merges with what the earlier visits wrote (theirs first: one point per voxel is
        # kept), laid onto it first; when it does not fit, the larger of the two views is kept (_blend).
        parts = place.chunks
        if place.on_disk:
            parts = self._blend(read_ply(path), np.concatenate(place.chunks))
        cloud, voxel = fit_budget(np.concatenate(parts), self.config.node_voxel, self.config.max_points_per_node)
        write_ply(path, cloud)
        place.on_disk, place.chunks, place.pending = True, [], 0
        place.points, place.voxel = len(cloud), voxel
        place.saturated |= voxel > self.config.node_voxel

    def _blend(self, cloud: np.ndarray, other: np.ndarray) -> list[np.ndarray]:
        """The parts of one place's cloud: ``cloud``, and ``other`` (another visit's view) laid onto it
        when it fits (build.align); when it does not, the larger of the two is kept."""
        move = register_onto(cloud, other)
        if move is None:
            return [cloud] if len(cloud) >= len(other) else [other]
        return [cloud, moved(other, move)]

    def _merge_near(self) -> bool:
        """Places whose settled poses stand within ``NEAR_FRACTION`` x the spacing with no wall between
        become one (the lower id keeps it), and so do two the robot drove between directly; True when
        any did. Joining compares a scan with the places' *anchors*; the
        settled poses are the places' medoids, and on a mission driven several times two visits' places
        can settle side by side in one room: one place, one cloud, one object seen on every lap."""
        near = self.NEAR_FRACTION * self.config.node_spacing
        pairs = []
        for i, a in enumerate(self.places):
            for b in self.places[i + 1 :]:
                assert a.final_pose is not None and b.final_pose is not None
                d = float(np.linalg.norm(a.final_pose[:2, 3] - b.final_pose[:2, 3]))
                if d <= near:
                    pairs.append((d, a.id, b.id))
        gone: dict[int, int] = {}  # merged place id -> the id it went into
        for _, i, j in sorted(pairs):
            if i in gone or j in gone:
                continue
            a, b = self.places[i], self.places[j]
            assert a.final_pose is not None and b.final_pose is not None
            pa, pb = a.final_pose[:3, 3], b.final_pose[:3, 3]
            # The robot drove straight from one to the other, or no wall stands between (a line along a
            # wall at a doorway is blocked on every side, though both places are in one room).
            driven = (i, j) in self.traversed
            if not (driven or self.map.segment_clear(pa, pb, radius=0.0, skip_ends=0.25) or self._sight_beside(pa, pb)):
                continue  # a wall between: two rooms
            self._absorb(a, b)
            gone[j] = i
        if gone:
            self._renumber(gone)
        return bool(gone)

    def _absorb(self, a: Place, b: Place) -> None:
        """Place ``b``'s scans and cloud into place ``a`` (both flushed); ``b``'s PLY is removed."""
        pa, pb = self.nodes_dir.parent / self.ply_name(a.id), self.nodes_dir.parent / self.ply_name(b.id)
        # A cloud from trusted scans is not blended with one from degraded scans only.
        use = [(p, place) for p, place in ((pa, a), (pb, b)) if place.on_disk]
        if any(place.trusted_cloud for _, place in use):
            use = [(p, place) for p, place in use if place.trusted_cloud]
        parts = [read_ply(p) for p, _ in use]
        if len(parts) == 2:
            parts = self._blend(*parts)
        if parts:
            cloud, voxel = fit_budget(np.concatenate(parts), self.config.node_voxel, self.config.max_points_per_node)
            write_ply(pa, cloud)
            a.on_disk, a.points, a.voxel = True, len(cloud), voxel
        pb.unlink(missing_ok=True)
        a.trusted_cloud = a.trusted_cloud or b.trusted_cloud
        a.visits = sorted(a.visits + b.visits)
        a.scans += b.scans
        a.poses += b.poses
        a.final_pose = a.medoid_pose()

    def _renumber(self, gone: dict[int, int]) -> None:
        """Drop the merged places and number the others 0..n-1 again (their PLYs and edges with them)."""

        def root(i: int) -> int:
            while i in gone:
                i = gone[i]
            return i

        keep = [p for p in self.places if p.id not in gone]
        new_id = {p.id: k for k, p in enumerate(keep)}
        for p in keep:  # in id order: a lower new name is free (merged away or already renamed)
            if new_id[p.id] != p.id:
                src = self.nodes_dir.parent / self.ply_name(p.id)
                if src.exists():
                    src.rename(self.nodes_dir.parent / self.ply_name(new_id[p.id]))
        traversed: dict[tuple[int, int], int] = {}
        for u, v in self.traversed:
            nu, nv = new_id[root(u)], new_id[root(v)]
            if nu != nv:
                traversed[(min(nu, nv), max(nu, nv))] = 1
        for p in keep:
            p.id = new_id[p.id]
        self.places, self.traversed = keep, traversed
        self._positions = np.array([p.position for p in keep]).reshape(-1, 3)

    def finish(self) -> list[tuple[int, int, float, str]]:
        """Flush every place, settle each on its representative pose, and return the edges as
        (u, v, distance_m, kind)."""
        for place in self.places:
            self._flush(place)
            if not place.on_disk and place.untrusted:  # no trusted scan saw it: the degraded ones must do
                place.chunks = place.untrusted
                self._flush(place)
                place.trusted_cloud = False
            place.untrusted = []
            place.final_pose = place.medoid_pose()
        while self._merge_near():  # a merged place settles anew: it may now stand near another
            pass
        final = np.array([p.final_pose[:3, 3] for p in self.places if p.final_pose is not None]).reshape(-1, 3)
        edges = []
        for u, v in sorted(self.traversed):
            edges.append((u, v, float(np.linalg.norm(final[u] - final[v])), "traversed"))
        reach = self.config.proximity_radius or 1.5 * self.config.node_spacing
        for u in range(len(self.places)):
            d = np.linalg.norm(final[u + 1 :] - final[u], axis=1)
            for j in np.nonzero(d <= reach)[0]:
                v = u + 1 + int(j)
                if (u, v) in self.traversed:
                    continue
                if self.map.segment_clear(final[u], final[v], self.config.robot_radius, need_floor=0.8, skip_ends=0.25):
                    edges.append((u, v, float(d[j]), "proximity"))
        return edges
