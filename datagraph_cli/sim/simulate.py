"""A deterministic simulator of a ground robot with a 16-beam lidar driving through an office building.

``simulate_log("out.mcap", rooms=8, seed=7)`` writes a ROS 2 MCAP with ``sensor_msgs/msg/PointCloud2``
scans on ``/velodyne_points`` (the Velodyne driver's layout), and beside it ``<stem>_gt.tum`` (the
ground-truth sensor pose at every scan's header stamp, in the first scan's sensor frame) and
``<stem>_scene.json`` (every labelled object and room, in that frame and in the world frame).

The building: a corridor along +x with rooms off both sides; doorways with frames and open door leaves;
furniture (tables, desks, chairs, shelves, cabinets, bins, crates), fixtures (lights, pipes, radiators,
panels, pilasters) so the corridor is not degenerate for ICP; a person lying on the corridor floor,
gas cylinders standing in one room, and empty rooms.

The lidar (per the shared notes on simulated-lidar pitfalls): random azimuth phase per scan, angular and range noise, chassis
pitch/roll vibration, and per-point fire times with the sensor pose interpolated per point, so scans
carry real motion distortion. Rays are cast analytically (floor/ceiling planes, axis-aligned boxes,
vertical cylinders); boxes are grouped into tiles (one per room, one per corridor bay) that are
traversed front to back, so cost follows what the sensor can see, not the size of the building.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from datagraph_cli.errors import InputError
from datagraph_cli.io.trajectory import write_tum

TOPIC = "/velodyne_points"
FRAME_ID = "velodyne"
POINT_STEP = 22
START_NS = 1_700_000_000_000_000_000  # header stamp of the first scan (2023-11-14T22:13:20Z)

# building geometry (metres)
CEILING_Z = 2.8
WALL = 0.15
CORRIDOR_HALF = 1.2
ROOM_W = 4.0  # along the corridor
ROOM_D = 5.0  # away from the corridor
DOOR_W = 1.0
DOOR_H = 2.1
END_MARGIN = 1.0  # corridor beyond the first/last room
LANE_Y = 0.3  # the robot drives a little north of the corridor centre line

# intensities (Velodyne-style 0..255, integers)
I_FLOOR, I_CEIL, I_WALL = 12, 38, 45


# ----------------------------------------------------------------------------------------------
# Scene
# ----------------------------------------------------------------------------------------------


@dataclass
class SceneObject:
    label: str
    center: tuple[float, float, float]  # world frame, centre of the bounding box
    size: tuple[float, float, float]  # world axis-aligned extent
    room: int | None  # room index, None for the corridor


class Scene:
    """Axis-aligned boxes and vertical cylinders, grouped into tiles, plus the labels and rooms."""

    def __init__(self) -> None:
        self._bmin: list[tuple[float, float, float]] = []
        self._bmax: list[tuple[float, float, float]] = []
        self._bint: list[int] = []
        self._btile: list[int] = []
        self._cyl: list[tuple[float, float, float, float, float]] = []  # cx, cy, r, z0, z1
        self._cint: list[int] = []
        self.objects: list[SceneObject] = []
        self.rooms: list[dict] = []
        self.tile = 0

    def box(self, lo, hi, intensity: int = I_WALL) -> None:
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        self._bmin.append(tuple(float(v) for v in lo))
        self._bmax.append(tuple(float(v) for v in hi))
        self._bint.append(int(intensity))
        self._btile.append(self.tile)

    def cylinder(self, cx, cy, r, z0, z1, intensity: int) -> None:
        self._cyl.append((float(cx), float(cy), float(r), float(z0), float(z1)))
        self._cint.append(int(intensity))

    def label(self, label: str, lo, hi, room: int | None) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.objects.append(SceneObject(label, tuple(np.round((lo + hi) / 2, 4)), tuple(np.round(hi - lo, 4)), room))

    def freeze(self) -> None:
        self.bmin = np.array(self._bmin, dtype=np.float64).reshape(-1, 3)
        self.bmax = np.array(self._bmax, dtype=np.float64).reshape(-1, 3)
        self.bint = np.array(self._bint, dtype=np.int32)
        btile = np.array(self._btile, dtype=np.int64)
        order = np.argsort(btile, kind="stable")
        self.bmin, self.bmax, self.bint, btile = self.bmin[order], self.bmax[order], self.bint[order], btile[order]
        n_tiles = int(btile.max()) + 1 if len(btile) else 0
        self.tile_start = np.searchsorted(btile, np.arange(n_tiles + 1))
        self.tmin = np.array([self.bmin[a:b].min(axis=0) for a, b in zip(self.tile_start[:-1], self.tile_start[1:])])
        self.tmax = np.array([self.bmax[a:b].max(axis=0) for a, b in zip(self.tile_start[:-1], self.tile_start[1:])])
        self.cyl = np.array(self._cyl, dtype=np.float64).reshape(-1, 5)
        self.cint = np.array(self._cint, dtype=np.int32)


def _room_geometry(index: int, n_side: int) -> tuple[int, float, float, float, float]:
    """Room ``index`` -> (side +1 north / -1 south, x0, x1, y_near, y_far) interior bounds."""
    side = 1 if index < n_side else -1
    i = index % n_side
    x0 = END_MARGIN + i * ROOM_W + WALL / 2
    x1 = END_MARGIN + (i + 1) * ROOM_W - WALL / 2
    y_near = side * (CORRIDOR_HALF + WALL)
    y_far = side * (CORRIDOR_HALF + WALL + ROOM_D)
    return side, x0, x1, y_near, y_far


@dataclass
class _Plan:
    n_side: int
    cylinder_room: int
    empty_rooms: set[int]
    visited: set[int]
    person_x: float
    doors: dict[int, float] = field(default_factory=dict)
    loops: dict[int, tuple[float, float, float]] = field(
        default_factory=dict
    )  # room -> (x, y, _) of the turn-round point


def _plan_building(rooms: int, rng: np.random.Generator) -> _Plan:
    if rooms < 6:
        raise InputError(f"rooms={rooms} is too few: the building needs at least 6 rooms (3 per side)")
    n_side = (rooms + 1) // 2
    # north room 1 holds the gas cylinders, south room 2 is empty (plus ~1 in 8 others); the person lies
    # in the corridor by the south wall just past the empty room.
    cylinder_room = 1
    empty = {n_side + 2} | {i for i in range(rooms) if i not in (cylinder_room, n_side + 2) and rng.random() < 0.12}
    person_x = END_MARGIN + min(3, n_side - 1) * ROOM_W  # on the partition between south rooms 2 and 3
    visited = {cylinder_room, n_side + 2, n_side - 1}  # + the north room at the east end
    # bigger buildings: also every fourth room further east, on both sides
    visited |= {i for i in range(rooms) if i % n_side >= 6 and i % n_side % 4 == 2 and i not in empty}
    return _Plan(n_side, cylinder_room, empty, visited, person_x)


def _add_box_label(scene: Scene, label: str, lo, hi, room, intensity) -> None:
    scene.box(lo, hi, intensity)
    scene.label(label, lo, hi, room)


def _furnish(scene: Scene, plan: _Plan, room: int, rng: np.random.Generator) -> None:
    """Furniture along the walls and in the corners of a room, clear of the robot's loop and approach."""
    side, x0, x1, yn, yf = _room_geometry(room, plan.n_side)
    ylo, yhi = min(yn, yf), max(yn, yf)
    taken: list[tuple[float, float, float, float]] = []
    keep_out = []
    door_x = plan.doors[room]
    keep_out.append((door_x - 0.8, door_x + 0.8, yn - side * 0.1, yn + side * 1.4))  # door approach
    if room in plan.loops:
        cx, cy, r = plan.loops[room]
        keep_out.append((cx - 0.8, cx + 0.8, min(yn, cy) - 0.8, max(yn, cy) + 0.8))  # drive in, turn on the spot

    def free(ax0, ax1, ay0, ay1) -> bool:
        if ax0 < x0 + 0.02 or ax1 > x1 - 0.02 or ay0 < ylo + 0.02 or ay1 > yhi - 0.02:
            return False
        for bx0, bx1, by0, by1 in taken + keep_out:
            if ax0 < bx1 + 0.1 and ax1 > bx0 - 0.1 and ay0 < by1 + 0.1 and ay1 > by0 - 0.1:
                return False
        return True

    def place(w, d, against_wall: bool):
        """A w (along x) by d (along y) footprint; against a wall or free-standing."""
        for _ in range(40):
            swap = against_wall and rng.random() < 0.5  # against a side wall: rotate the footprint
            fw, fd = (d, w) if swap else (w, d)
            if against_wall:
                if swap:
                    ax0 = x0 + 0.03 if rng.random() < 0.5 else x1 - 0.03 - fw
                    ay0 = rng.uniform(ylo + 0.1, yhi - 0.1 - fd)
                else:
                    ax0 = rng.uniform(x0 + 0.05, x1 - 0.05 - fw)
                    ay0 = yf + 0.03 if side < 0 else yf - 0.03 - fd  # the back wall
            else:
                ax0 = rng.uniform(x0 + 0.3, x1 - 0.3 - fw)
                ay0 = rng.uniform(ylo + 0.3, yhi - 0.3 - fd)
            if free(ax0, ax0 + fw, ay0, ay0 + fd):
                taken.append((ax0, ax0 + fw, ay0, ay0 + fd))
                return ax0, ax0 + fw, ay0, ay0 + fd
        return None

    if room == plan.cylinder_room:
        # three gas cylinders in a row along the back wall, and a shelf beside them
        cyl_x0 = x0 + 0.6 + rng.uniform(0.0, 0.6)
        cy = yf - side * 0.35
        for k in range(3):
            cx = cyl_x0 + 0.32 * k
            scene.cylinder(cx, cy, 0.12, 0.0, 1.4, 140)
            scene.cylinder(cx, cy, 0.035, 1.4, 1.52, 160)  # valve
            scene.label("gas_cylinder", (cx - 0.12, cy - 0.12, 0.0), (cx + 0.12, cy + 0.12, 1.52), room)
            taken.append((cx - 0.15, cx + 0.15, cy - 0.15, cy + 0.15))

    n_items = int(rng.integers(4, 8))
    for _ in range(n_items):
        kind = rng.choice(
            ["table", "desk", "shelf", "cabinet", "chair", "bin", "crate"], p=[0.18, 0.14, 0.2, 0.16, 0.16, 0.08, 0.08]
        )
        if kind in ("table", "desk"):
            w, d = rng.uniform(1.2, 1.8), rng.uniform(0.7, 0.9)
            fp = place(w, d, against_wall=rng.random() < 0.6)
            if fp is None:
                continue
            ax0, ax1, ay0, ay1 = fp
            top = rng.uniform(0.72, 0.76)
            scene.box((ax0, ay0, top - 0.04), (ax1, ay1, top), 70)
            for lx, ly in ((ax0, ay0), (ax1 - 0.05, ay0), (ax0, ay1 - 0.05), (ax1 - 0.05, ay1 - 0.05)):
                scene.box((lx, ly, 0.0), (lx + 0.05, ly + 0.05, top - 0.04), 90)
            if kind == "desk":  # a drawer block under one end
                scene.box((ax0 + 0.05, ay0 + 0.05, 0.0), (ax0 + 0.45, ay1 - 0.05, top - 0.1), 60)
            scene.label(str(kind), (ax0, ay0, 0.0), (ax1, ay1, top), room)
        elif kind == "shelf":
            w, d, h = rng.uniform(0.8, 1.8), rng.uniform(0.35, 0.45), rng.uniform(1.6, 2.2)
            fp = place(w, d, against_wall=True)
            if fp is None:
                continue
            ax0, ax1, ay0, ay1 = fp
            t = 0.03
            scene.box((ax0, ay0, 0.0), (ax0 + t, ay1, h), 55)
            scene.box((ax1 - t, ay0, 0.0), (ax1, ay1, h), 55)
            for z in np.linspace(0.05, h - t, int(rng.integers(4, 7))):
                scene.box((ax0, ay0, z), (ax1, ay1, z + t), 55)
            # books / boxes on some boards
            for z in np.linspace(0.05, h - t, 5)[:-1]:
                if rng.random() < 0.6:
                    bw = rng.uniform(0.2, (ax1 - ax0) * 0.7)
                    bx = rng.uniform(ax0 + t, ax1 - t - bw)
                    scene.box((bx, ay0 + 0.03, z + t), (bx + bw, ay1 - 0.03, z + t + rng.uniform(0.15, 0.3)), 80)
            scene.label("shelf", (ax0, ay0, 0.0), (ax1, ay1, h), room)
        elif kind == "cabinet":
            w, d, h = rng.uniform(0.6, 1.2), 0.5, rng.uniform(0.9, 1.3)
            fp = place(w, d, against_wall=True)
            if fp is None:
                continue
            ax0, ax1, ay0, ay1 = fp
            _add_box_label(scene, "cabinet", (ax0, ay0, 0.0), (ax1, ay1, h), room, 100)
        elif kind == "chair":
            fp = place(0.5, 0.5, against_wall=False)
            if fp is None:
                continue
            ax0, ax1, ay0, ay1 = fp
            scene.box((ax0, ay0, 0.42), (ax1, ay1, 0.47), 35)
            scene.box((ax0 + 0.22, ay0 + 0.22, 0.0), (ax0 + 0.28, ay0 + 0.28, 0.42), 120)
            scene.box((ax0 + 0.05, ay0 + 0.05, 0.0), (ax1 - 0.05, ay1 - 0.05, 0.04), 120)  # star base
            if rng.random() < 0.5:
                scene.box((ax0, ay0, 0.47), (ax1, ay0 + 0.05, 0.95), 35)
            else:
                scene.box((ax0, ay0, 0.47), (ax0 + 0.05, ay1, 0.95), 35)
            scene.label("chair", (ax0, ay0, 0.0), (ax1, ay1, 0.95), room)
        elif kind == "bin":
            fp = place(0.4, 0.4, against_wall=rng.random() < 0.5)
            if fp is None:
                continue
            ax0, ax1, ay0, ay1 = fp
            h = rng.uniform(0.4, 0.7)
            scene.cylinder((ax0 + ax1) / 2, (ay0 + ay1) / 2, 0.18, 0.0, h, 75)
            scene.label("bin", (ax0 + 0.02, ay0 + 0.02, 0.0), (ax1 - 0.02, ay1 - 0.02, h), room)
        else:
            s = rng.uniform(0.3, 0.6)
            fp = place(s, s * rng.uniform(0.7, 1.0), against_wall=rng.random() < 0.5)
            if fp is None:
                continue
            ax0, ax1, ay0, ay1 = fp
            _add_box_label(scene, "crate", (ax0, ay0, 0.0), (ax1, ay1, s), room, 65)

    # fixtures: a ceiling light and a radiator under the back wall
    lx = rng.uniform(x0 + 1.0, x1 - 2.2)
    ly = (yn + yf) / 2 + rng.uniform(-0.8, 0.8)
    _add_box_label(
        scene, "light_fixture", (lx, ly - 0.15, CEILING_Z - 0.08), (lx + 1.2, ly + 0.15, CEILING_Z), room, 150
    )
    rx = rng.uniform(x0 + 0.2, x1 - 1.4)
    ry = yf - side * 0.12
    rlo, rhi = (rx, min(ry, yf), 0.15), (rx + 1.2, max(ry, yf), 0.75)
    if free(rx, rx + 1.2, min(ry, yf), max(ry, yf)):
        _add_box_label(scene, "radiator", rlo, rhi, room, 110)


def build_scene(rooms: int, rng: np.random.Generator) -> tuple[Scene, _Plan]:
    """The building (world frame: x along the corridor, z up, floor z = 0)."""
    plan = _plan_building(rooms, rng)
    n_side = plan.n_side
    length = 2 * END_MARGIN + n_side * ROOM_W
    scene = Scene()

    # door positions (world x of the door centre); keep the person's stretch of wall free of doors,
    # and keep visited rooms' doors near the room centre so the robot's loop fits
    for room in range(rooms):
        _, x0, x1, _, _ = _room_geometry(room, n_side)
        cx = (x0 + x1) / 2
        span = 0.4 if room in plan.visited else 1.0
        for _ in range(50):
            dx = cx + rng.uniform(-span, span)
            if not (room >= n_side and abs(dx - plan.person_x) < 1.5):
                break
        plan.doors[room] = dx
        if room in plan.visited:
            side, _, _, yn, yf = _room_geometry(room, n_side)
            plan.loops[room] = (dx, yn + side * 2.0, 0.0)  # the turn-round point

    # rooms: each room and the corridor bay in front of it is one tile
    for room in range(rooms):
        scene.tile = room
        side, x0, x1, yn, yf = _room_geometry(room, n_side)
        door = plan.doors[room]
        ywall0, ywall1 = side * CORRIDOR_HALF, yn  # the corridor wall on this side
        # the corridor wall with its door gap and lintel
        scene.box((x0 - WALL / 2, ywall0, 0), (door - DOOR_W / 2, ywall1, CEILING_Z), I_WALL)
        scene.box((door + DOOR_W / 2, ywall0, 0), (x1 + WALL / 2, ywall1, CEILING_Z), I_WALL)
        scene.box((door - DOOR_W / 2, ywall0, DOOR_H), (door + DOOR_W / 2, ywall1, CEILING_Z), I_WALL)
        # the door frame: jambs and head trim proud of both wall faces, and the open door leaf
        fy0, fy1 = min(ywall0, ywall1) - 0.03, max(ywall0, ywall1) + 0.03
        scene.box((door - DOOR_W / 2, fy0, 0), (door - DOOR_W / 2 + 0.06, fy1, DOOR_H + 0.06), 90)
        scene.box((door + DOOR_W / 2 - 0.06, fy0, 0), (door + DOOR_W / 2, fy1, DOOR_H + 0.06), 90)
        scene.box((door - DOOR_W / 2 - 0.05, fy0, DOOR_H - 0.02), (door + DOOR_W / 2 + 0.05, fy1, DOOR_H + 0.1), 90)
        scene.label(
            "door_frame", (door - DOOR_W / 2 - 0.05, fy0, 0), (door + DOOR_W / 2 + 0.05, fy1, DOOR_H + 0.1), None
        )
        hinge_left = rng.random() < 0.5
        lx = door - DOOR_W / 2 + 0.06 if hinge_left else door + DOOR_W / 2 - 0.1
        scene.box((lx, yn, 0.01), (lx + 0.04, yn + side * 0.86, DOOR_H - 0.05), 85)
        scene.label(
            "door", (lx, min(yn, yn + side * 0.86), 0.01), (lx + 0.04, max(yn, yn + side * 0.86), DOOR_H - 0.05), room
        )
        # partition walls on both sides and the back wall
        scene.box((x0 - WALL, yn, 0), (x0, yf, CEILING_Z), I_WALL)
        scene.box((x1, yn, 0), (x1 + WALL, yf, CEILING_Z), I_WALL)
        scene.box((x0 - WALL, yf, 0), (x1 + WALL, yf + side * WALL, CEILING_Z), I_WALL)
        empty = room in plan.empty_rooms
        if not empty:
            _furnish(scene, plan, room, rng)
        scene.rooms.append(
            {
                "index": room,
                "name": f"{'N' if side > 0 else 'S'}{room % n_side}",
                "side": "north" if side > 0 else "south",
                "empty": empty,
                "gas_cylinders": room == plan.cylinder_room,
                "visited": room in plan.visited,
                "door_x": round(door, 4),
                "world_min": [round(x0, 4), round(min(yn, yf), 4), 0.0],
                "world_max": [round(x1, 4), round(max(yn, yf), 4), CEILING_Z],
            }
        )

    if rooms % 2:  # an odd count leaves the last south slot without a room: plain corridor wall there
        scene.tile = rooms
        _, x0, x1, yn, _ = _room_geometry(2 * n_side - 1, n_side)
        scene.box((x0 - WALL / 2, yn, 0), (x1 + WALL / 2, -CORRIDOR_HALF, CEILING_Z), I_WALL)

    # the corridor: clutter per bay (tile = bay, numbered after the rooms)
    n_bays = n_side + 2
    for bay in range(n_bays):
        scene.tile = rooms + bay
        bx0 = 0.0 if bay == 0 else END_MARGIN + (bay - 1) * ROOM_W
        bx1 = END_MARGIN if bay == 0 else (length if bay == n_bays - 1 else END_MARGIN + bay * ROOM_W)
        if bay == 0:
            scene.box((-WALL, -CORRIDOR_HALF - WALL, 0), (0, CORRIDOR_HALF + WALL, CEILING_Z), I_WALL)
            for s in (1, -1):  # corridor walls of the end margins
                scene.box((0, s * CORRIDOR_HALF, 0), (END_MARGIN, s * (CORRIDOR_HALF + WALL), CEILING_Z), I_WALL)
        if bay == n_bays - 1:
            scene.box((length, -CORRIDOR_HALF - WALL, 0), (length + WALL, CORRIDOR_HALF + WALL, CEILING_Z), I_WALL)
            for s in (1, -1):
                scene.box(
                    (length - END_MARGIN, s * CORRIDOR_HALF, 0), (length, s * (CORRIDOR_HALF + WALL), CEILING_Z), I_WALL
                )
            # a fire-hose cabinet and a notice board on the end wall
            _add_box_label(scene, "wall_cabinet", (length - 0.18, -0.9, 0.9), (length, -0.2, 1.6), None, 130)
            continue
        if bay == 0:
            _add_box_label(scene, "bench", (0.02, -1.15, 0.0), (0.5, -0.2, 0.45), None, 60)
            continue
        # ceiling light (jittered), a pipe run along the north wall with hangers, and wall fixtures
        lx = rng.uniform(bx0 + 0.3, bx1 - 1.5)
        _add_box_label(scene, "light_fixture", (lx, -0.2, CEILING_Z - 0.1), (lx + 1.2, 0.2, CEILING_Z), None, 150)
        pz = 2.45
        scene.box((bx0, CORRIDOR_HALF - 0.25, pz), (bx1, CORRIDOR_HALF - 0.13, pz + 0.12), 100)
        scene.label("pipe", (bx0, CORRIDOR_HALF - 0.25, pz), (bx1, CORRIDOR_HALF - 0.13, pz + 0.12), None)
        hx = rng.uniform(bx0 + 0.2, bx1 - 0.2)
        scene.box((hx, CORRIDOR_HALF - 0.28, pz - 0.04), (hx + 0.04, CORRIDOR_HALF, CEILING_Z), 100)
        for s in (1, -1):
            room = (bay - 1) + (0 if s > 0 else n_side)
            door = plan.doors.get(room)
            if door is None:
                continue
            # a pilaster in the wall, clear of the door
            for _ in range(10):
                px = rng.uniform(bx0 + 0.1, bx1 - 0.4)
                if abs(px + 0.15 - door) > DOOR_W / 2 + 0.4:
                    scene.box((px, s * (CORRIDOR_HALF - 0.12), 0), (px + 0.3, s * CORRIDOR_HALF, CEILING_Z), I_WALL + 5)
                    break
            # a wall fixture (panel / extinguisher cabinet / radiator), clear of the door and the person
            kind = rng.choice(["electrical_panel", "extinguisher_cabinet", "radiator", "notice_board"])
            w, d, z0, h = {
                "electrical_panel": (0.5, 0.15, 1.2, 0.7),
                "extinguisher_cabinet": (0.45, 0.22, 0.6, 0.8),
                "radiator": (1.2, 0.1, 0.15, 0.6),
                "notice_board": (1.0, 0.04, 1.0, 0.8),
            }[str(kind)]
            for _ in range(10):
                fx = rng.uniform(bx0 + 0.1, bx1 - 0.1 - w)
                clear_door = fx > door + DOOR_W / 2 + 0.15 or fx + w < door - DOOR_W / 2 - 0.15
                clear_person = s > 0 or fx > plan.person_x + 1.1 or fx + w < plan.person_x - 1.1
                if clear_door and clear_person:
                    lo = (fx, s * (CORRIDOR_HALF - d), z0)
                    hi = (fx + w, s * CORRIDOR_HALF, z0 + h)
                    _add_box_label(scene, str(kind), lo, hi, None, 120)
                    break

    # the person lying on the corridor floor by the south wall, head towards +x (own tile)
    scene.tile = rooms + n_bays
    px0 = plan.person_x - 0.875
    py = -CORRIDOR_HALF + 0.45
    scene.box((px0, py - 0.18, 0.0), (px0 + 0.85, py + 0.18, 0.2), 30)  # legs
    scene.box((px0 + 0.85, py - 0.25, 0.0), (px0 + 1.5, py + 0.25, 0.3), 30)  # torso with arms
    scene.box((px0 + 1.53, py - 0.1, 0.0), (px0 + 1.75, py + 0.1, 0.21), 25)  # head
    scene.label("person_lying", (px0, py - 0.25, 0.0), (px0 + 1.75, py + 0.25, 0.3), None)
    scene.freeze()
    return scene, plan


# ----------------------------------------------------------------------------------------------
# Route and drive
# ----------------------------------------------------------------------------------------------


def _room_visit(
    plan: _Plan, room: int, heading_east: bool, leave_east: bool | None = None
) -> list[tuple[float, float]]:
    """Turn into the room, drive 2 m in, turn round on the spot, drive out and carry on along the corridor."""
    side, _, _, yn, _ = _room_geometry(room, plan.n_side)
    door = plan.doors[room]
    _, tip_y, _ = plan.loops[room]
    lane = LANE_Y
    pre = door - 0.9 if heading_east else door + 0.9
    leave_east = heading_east if leave_east is None else leave_east
    post = door + 0.9 if leave_east else door - 0.9
    inward = [(door, lane + side * 0.45), (door, yn - side * 0.1), (door, yn + side * 0.6), (door, tip_y)]
    return [(pre, lane)] + inward + inward[-2::-1] + [(post, lane)]


def plan_route(plan: _Plan, laps: int = 1) -> list[tuple[float, float]]:
    """Waypoints: east along the corridor visiting rooms, back west visiting others, ``laps`` times."""
    n_side = plan.n_side

    def x_of(room):
        return plan.doors[room]

    visited = sorted(plan.visited, key=x_of)
    # outbound: the special rooms and north rooms; return: south rooms not yet visited and the far west
    outbound = [r for r in visited if r < n_side or r in plan.empty_rooms]
    back = [r for r in visited if r not in outbound]
    east_end = max(visited, key=x_of)
    if east_end not in outbound:
        outbound.append(east_end)
        back.remove(east_end)
    outbound.sort(key=x_of)
    back.sort(key=x_of, reverse=True)
    start = (END_MARGIN + 0.2, LANE_Y)
    pts = [start, (start[0] + 0.6, LANE_Y)]
    for _ in range(laps):
        for room in outbound:
            last = room == outbound[-1]
            pts += _room_visit(plan, room, heading_east=True, leave_east=not last)
        # turn back: the last outbound room's exit already points into the corridor; go west
        for room in back:
            pts += _room_visit(plan, room, heading_east=False)
        pts += [(END_MARGIN + 0.8, LANE_Y), (END_MARGIN + 0.2, LANE_Y)]  # next lap: turn round on the spot
    return pts


def _densify(pts: list[tuple[float, float]], step: float = 0.05) -> np.ndarray:
    out = [np.asarray(pts[0], float)]
    for b in pts[1:]:
        a, b = out[-1], np.asarray(b, float)
        n = int(math.ceil(np.linalg.norm(b - a) / step))
        out.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return np.array(out)


def _turn_ahead(path: np.ndarray, horizon: int) -> np.ndarray:
    """For every path point, the largest heading change within the next ``horizon`` points (rad)."""
    seg = np.diff(path, axis=0)
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    heading = np.append(heading, heading[-1])
    worst = np.zeros(len(path))
    for k in range(1, horizon + 1):
        ahead = heading[np.minimum(np.arange(len(path)) + k, len(path) - 1)]
        worst = np.maximum(worst, np.abs((ahead - heading + np.pi) % (2 * np.pi) - np.pi))
    return worst


@dataclass
class Drive:
    """The robot's planar motion sampled at ``1/dt`` Hz; the sensor pose at any time by interpolation."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray  # unwrapped
    v: np.ndarray
    w: np.ndarray


def drive_path(waypoints, v_max=1.0, w_max=0.6, a_max=0.6, alpha_max=1.2, lookahead=0.5, dt=0.01, rest_s=1.2) -> Drive:
    """Pure-pursuit unicycle along the waypoints: bounded speed, yaw rate and accelerations; starts and ends at rest.

    The robot slows before sharp turns of the path and its look-ahead shrinks with speed, so it
    turns through doorways instead of cutting the corner; at a turn-round it turns on the spot.
    """
    path = _densify(waypoints)
    turn = _turn_ahead(path, horizon=16)  # 0.8 m ahead
    remaining = np.concatenate([np.cumsum(np.linalg.norm(np.diff(path[::-1], axis=0), axis=1))[::-1], [0.0]])
    x, y = path[0]
    d = path[min(len(path) - 1, 4)] - path[0]
    yaw = math.atan2(d[1], d[0])
    v = w = 0.0
    idx = 0
    rows = []
    t = 0.0
    n_rest = int(round(rest_s / dt))
    for _ in range(n_rest):
        rows.append((t, x, y, yaw, 0.0, 0.0))
        t += dt
    for _ in range(10_000_000):
        window = path[idx : idx + 8]  # short window: never skip ahead across a turn-round
        idx += int(np.argmin(np.hypot(window[:, 0] - x, window[:, 1] - y)))
        to_end = math.hypot(path[-1][0] - x, path[-1][1] - y)
        if idx >= len(path) - 2 and to_end < 0.05 and abs(v) < 0.02:
            break
        la = max(2, int(round((0.15 + (lookahead - 0.15) * abs(v) / v_max) / 0.05)))
        target = path[min(len(path) - 1, idx + la)]
        err = math.atan2(target[1] - y, target[0] - x) - yaw
        err = (err + math.pi) % (2 * math.pi) - math.pi
        w_des = max(-w_max, min(w_max, 2.5 * err))
        v_des = v_max * max(0.0, math.cos(err)) ** 3 if abs(err) < math.radians(60) else 0.0
        v_des = min(v_des, v_max * max(0.4, math.cos(min(turn[idx], math.pi / 2)) ** 2))
        v_des = min(v_des, math.sqrt(max(0.0, 2 * a_max * 0.8 * (remaining[idx] + to_end * (idx >= len(path) - 2)))))
        v += max(-a_max * dt, min(a_max * dt, v_des - v))
        w += max(-alpha_max * dt, min(alpha_max * dt, w_des - w))
        x += v * math.cos(yaw) * dt
        y += v * math.sin(yaw) * dt
        yaw += w * dt
        t += dt
        rows.append((t, x, y, yaw, v, w))
    for _ in range(n_rest):
        t += dt
        rows.append((t, x, y, yaw, 0.0, 0.0))
    a = np.array(rows)
    return Drive(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5])


class SensorMotion:
    """Sensor pose (position, yaw, pitch, roll) at arbitrary times: the drive plus mount tilt and vibration."""

    def __init__(self, drive: Drive, height: float, rng: np.random.Generator, v_max: float, w_max: float) -> None:
        self.drive = drive
        self.height = height
        self.mount_pitch = math.radians(rng.uniform(0.2, 0.5))
        self.mount_roll = math.radians(rng.uniform(-0.3, 0.3))
        self.freqs = rng.uniform(1.5, 7.0, size=(3, 4))  # pitch, roll, z: 4 sinusoids each
        self.phases = rng.uniform(0, 2 * np.pi, size=(3, 4))
        self.amps = (
            np.array([math.radians(0.25), math.radians(0.2), 0.004])[:, None] * rng.uniform(0.3, 1.0, size=(3, 4)) / 2
        )
        self.v_max, self.w_max = v_max, w_max

    def at(self, t: np.ndarray):
        d = self.drive
        t = np.asarray(t, dtype=np.float64)
        x = np.interp(t, d.t, d.x)
        y = np.interp(t, d.t, d.y)
        yaw = np.interp(t, d.t, d.yaw)
        level = np.clip(
            np.abs(np.interp(t, d.t, d.v)) / self.v_max + 0.5 * np.abs(np.interp(t, d.t, d.w)) / self.w_max, 0, 1
        )
        osc = (
            self.amps[:, :, None]
            * np.sin(2 * np.pi * self.freqs[:, :, None] * t[None, None, :] + self.phases[:, :, None])
        ).sum(axis=1)
        pitch = self.mount_pitch + level * osc[0]
        roll = self.mount_roll + level * osc[1]
        z = self.height + level * osc[2]
        return np.stack([x, y, z], axis=-1), yaw, pitch, roll


def _rotations(yaw, pitch, roll) -> np.ndarray:
    """(N,3,3) rotations Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    R = np.empty(np.shape(yaw) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def _pose_matrix(position, yaw, pitch, roll) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rotations(np.asarray(yaw), np.asarray(pitch), np.asarray(roll))
    T[:3, 3] = position
    return T


# ----------------------------------------------------------------------------------------------
# Ray casting
# ----------------------------------------------------------------------------------------------


def _slab(o, inv, lo, hi):
    """Ray/box entry and exit distances; broadcasting over leading axes (elementwise: faster than reductions)."""
    tn = tf = None
    for ax in range(3):
        a = (lo[..., ax] - o[..., ax]) * inv[..., ax]
        b = (hi[..., ax] - o[..., ax]) * inv[..., ax]
        near, far = np.minimum(a, b), np.maximum(a, b)
        tn = near if tn is None else np.maximum(tn, near)
        tf = far if tf is None else np.minimum(tf, far)
    return tn, tf


def cast_rays(scene: Scene, origins: np.ndarray, dirs: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the first surface along each unit ray (inf if none within ``max_range``) and its intensity."""
    n = len(origins)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(dirs == 0.0, 1e-12, dirs)
    best = np.full(n, np.inf)
    inten = np.zeros(n, dtype=np.int32)
    # floor and ceiling planes
    dz = dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(dz < 0, (0.0 - origins[:, 2]) / dz, np.inf)
        t_ceil = np.where(dz > 0, (CEILING_Z - origins[:, 2]) / dz, np.inf)
    best = np.minimum(t_floor, t_ceil)
    inten = np.where(t_floor < t_ceil, I_FLOOR, I_CEIL).astype(np.int32)
    best[best > max_range] = np.inf

    # tiles near the sensor, then the rays' tile entries, traversed nearest first
    centre = origins.mean(axis=0)
    gap = np.maximum(0.0, np.maximum(scene.tmin[:, :2] - centre[:2], centre[:2] - scene.tmax[:, :2]))
    near = np.nonzero(np.hypot(gap[:, 0], gap[:, 1]) < max_range + 1.0)[0]
    if len(near):
        tn, tf = _slab(origins[:, None, :], inv[:, None, :], scene.tmin[near][None], scene.tmax[near][None])
        tn = np.maximum(tn, 0.0)
        ri, ti = np.nonzero((tn <= tf) & (tn < best[:, None]))
        te = tn[ri, ti]
        order = np.lexsort((te, ri))
        ri, ti, te = ri[order], near[ti[order]], te[order]
        first = np.r_[0, np.flatnonzero(np.diff(ri)) + 1]
        rank = np.arange(len(ri)) - np.repeat(first, np.diff(np.r_[first, len(ri)]))
        for r in range(int(rank.max()) + 1 if len(rank) else 0):
            sel = rank == r
            pr, pt, pe = ri[sel], ti[sel], te[sel]
            keep = pe < best[pr]
            pr, pt = pr[keep], pt[keep]
            if not len(pr):
                break
            counts = scene.tile_start[pt + 1] - scene.tile_start[pt]
            rr = np.repeat(pr, counts)
            starts = np.repeat(scene.tile_start[pt], counts)
            bi = starts + np.arange(len(rr)) - np.repeat(np.cumsum(counts) - counts, counts)
            bn, bf = _slab(origins[rr], inv[rr], scene.bmin[bi], scene.bmax[bi])
            hit = (bn <= bf) & (bn > 1e-6)
            rr, bn, bi = rr[hit], bn[hit], bi[hit]
            if not len(rr):
                continue
            o2 = np.lexsort((bn, rr))
            rr, bn, bi = rr[o2], bn[o2], bi[o2]
            u = np.r_[True, rr[1:] != rr[:-1]]
            rr, bn, bi = rr[u], bn[u], bi[u]
            better = bn < best[rr]
            best[rr[better]] = bn[better]
            inten[rr[better]] = scene.bint[bi[better]]

    # vertical cylinders (few): side and top cap
    if len(scene.cyl):
        c = scene.cyl
        gapc = np.hypot(c[:, 0] - centre[0], c[:, 1] - centre[1]) - c[:, 2]
        for k in np.nonzero(gapc < max_range)[0]:
            cx, cy, r, z0, z1 = c[k]
            ox, oy = origins[:, 0] - cx, origins[:, 1] - cy
            a = dirs[:, 0] ** 2 + dirs[:, 1] ** 2
            b = 2 * (ox * dirs[:, 0] + oy * dirs[:, 1])
            cc = ox**2 + oy**2 - r * r
            disc = b * b - 4 * a * cc
            with np.errstate(invalid="ignore", divide="ignore"):
                t = (-b - np.sqrt(disc)) / (2 * a)
                zt = origins[:, 2] + t * dirs[:, 2]
                ok = (disc > 0) & (t > 1e-6) & (zt >= z0) & (zt <= z1) & (t < best)
                best = np.where(ok, t, best)
                inten = np.where(ok, scene.cint[k], inten)
                tc = (z1 - origins[:, 2]) / dirs[:, 2]
                ok = (dirs[:, 2] < 0) & (tc > 1e-6) & (tc < best)
                ok &= (ox + tc * dirs[:, 0]) ** 2 + (oy + tc * dirs[:, 1]) ** 2 <= r * r
                best = np.where(ok, tc, best)
                inten = np.where(ok, scene.cint[k], inten)
    return best, inten


# ----------------------------------------------------------------------------------------------
# Lidar model and PointCloud2 encoding
# ----------------------------------------------------------------------------------------------

# VLP-16 firing order: laser id -> elevation (deg); ring = index in increasing elevation
_VLP16_ELEV = np.array([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15], dtype=np.float64)
_VLP16_RING = ((_VLP16_ELEV + 15) // 2).astype(np.uint16)
_FIRING_US = 2.304


@dataclass(frozen=True)
class Lidar:
    rate_hz: float = 5.0
    columns: int = 150  # firings per revolution
    max_range: float = 100.0
    min_range: float = 0.3
    range_noise: float = 0.015  # m, 1 sigma
    angle_noise_deg: float = 0.03  # 1 sigma, azimuth and elevation


_FIELDS = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("time", 18, 7)]
_CLOUD_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "ring", "time"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
        "offsets": [0, 4, 8, 12, 16, 18],
        "itemsize": POINT_STEP,
    }
)

POINTCLOUD2_MSGDEF = """\
# This message holds a collection of N-dimensional points
std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool    is_bigendian
uint32  point_step
uint32  row_step
uint8[] data
bool is_dense
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""


def pointcloud2_message(stamp_ns: int, frame_id: str, cloud: np.ndarray) -> dict:
    """A dense, height-1 ``sensor_msgs/msg/PointCloud2`` (as a dict for the ROS 2 encoder) in the Velodyne layout."""
    return {
        "header": {
            "stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000},
            "frame_id": frame_id,
        },
        "height": 1,
        "width": len(cloud),
        "fields": [{"name": n, "offset": o, "datatype": d, "count": 1} for n, o, d in _FIELDS],
        "is_bigendian": False,
        "point_step": POINT_STEP,
        "row_step": POINT_STEP * len(cloud),
        "data": cloud.tobytes(),
        "is_dense": True,
    }


def scan_points(scene: Scene, motion: SensorMotion, lidar: Lidar, t0: float, rng: np.random.Generator) -> np.ndarray:
    """One revolution starting at drive time ``t0``: a structured array in the Velodyne layout (sensor frame at fire time)."""
    period = 1.0 / lidar.rate_hz
    cols = lidar.columns
    phase = rng.uniform(0, 2 * np.pi)
    col = np.repeat(np.arange(cols), 16)
    laser = np.tile(np.arange(16), cols)
    rel_t = col * (period / cols) + laser * _FIRING_US * 1e-6
    # nominal (reported) directions: the head spins clockwise seen from above
    az = phase - 2 * np.pi * col / cols
    el = np.radians(_VLP16_ELEV[laser])
    nominal = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    # the true beam deviates a little from the calibrated one
    sig = math.radians(lidar.angle_noise_deg)
    az_t = az + rng.normal(0, sig, len(az))
    el_t = el + rng.normal(0, sig, len(el))
    true_local = np.stack([np.cos(el_t) * np.cos(az_t), np.cos(el_t) * np.sin(az_t), np.sin(el_t)], axis=-1)
    # the sensor pose at every firing: real motion distortion
    pos, yaw, pitch, roll = motion.at(t0 + rel_t)
    R = _rotations(yaw, pitch, roll)
    dirs = np.einsum("nij,nj->ni", R, true_local)
    rng_true, inten = cast_rays(scene, pos, dirs, lidar.max_range)
    meas = rng_true + rng.normal(0, lidar.range_noise, len(rng_true))
    ok = np.isfinite(rng_true) & (meas >= lidar.min_range) & (meas <= lidar.max_range)
    pts = nominal[ok] * meas[ok, None]
    cloud = np.empty(int(ok.sum()), dtype=_CLOUD_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    cloud["intensity"] = np.clip(inten[ok] + rng.integers(-2, 3, int(ok.sum())), 0, 255)
    cloud["ring"] = _VLP16_RING[laser[ok]]
    cloud["time"] = rel_t[ok]
    return cloud


# ----------------------------------------------------------------------------------------------
# The log
# ----------------------------------------------------------------------------------------------


@dataclass
class SimulationResult:
    log_path: Path
    gt_path: Path
    scene_path: Path
    scans: int
    points: int
    duration_s: float
    path_length_m: float
    bytes: int
    rooms: int
    seconds: float  # wall-clock generation time

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}


def _transform(T: np.ndarray, p) -> list[float]:
    return [round(float(v), 4) for v in (T[:3, :3] @ np.asarray(p, float) + T[:3, 3])]


def simulate_log(
    out_path,
    rooms: int = 8,
    seed: int = 7,
    laps: int = 1,
    rate_hz: float = 5.0,
    columns: int = 150,
    max_range: float = 100.0,
    speed: float = 1.0,
    sensor_height: float = 0.6,
    max_scans: int | None = None,
    progress=None,
) -> SimulationResult:
    """Simulate a drive through a ``rooms``-room building and write the MCAP, ``<stem>_gt.tum`` and ``<stem>_scene.json``."""
    if not 1.0 <= rate_hz <= 20.0:
        raise InputError(f"rate_hz={rate_hz} is out of range: use 1-20 Hz (Velodyne spins at 5-20 Hz)")
    if not 30 <= columns <= 4000:
        raise InputError(f"columns={columns} is out of range: use 30-4000 firings per revolution")
    if laps < 1:
        raise InputError(f"laps={laps}: use 1 or more")
    started = time.perf_counter()
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    gt_path = out.with_name(out.stem + "_gt.tum")
    scene_path = out.with_name(out.stem + "_scene.json")
    rng = np.random.default_rng(seed)
    scene, plan = build_scene(rooms, np.random.default_rng([seed, 1]))
    w_max = 0.6
    drive = drive_path(plan_route(plan, laps), v_max=speed, w_max=w_max)
    motion = SensorMotion(drive, sensor_height, np.random.default_rng([seed, 2]), speed, w_max)
    lidar = Lidar(rate_hz=rate_hz, columns=columns, max_range=max_range)
    period_ns = int(round(1e9 / rate_hz))
    n_scans = int((drive.t[-1] - 1.0 / rate_hz) * rate_hz) + 1
    if max_scans is not None:
        n_scans = max(1, min(n_scans, int(max_scans)))

    # frames: world -> first scan's sensor pose (at its header stamp)
    p0, y0, pi0, r0 = motion.at(np.array([0.0]))
    T_w_first = _pose_matrix(p0[0], y0[0], pi0[0], r0[0])
    T_first_w = np.linalg.inv(T_w_first)

    stamps, poses = [], []
    n_points = 0
    with open(out, "wb") as fh:
        writer = Ros2Writer(fh, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
        schema = writer.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        for k in range(n_scans):
            t0 = k * period_ns / 1e9
            stamp = START_NS + k * period_ns
            cloud = scan_points(scene, motion, lidar, t0, rng)
            n_points += len(cloud)
            log_time = stamp + period_ns + int(rng.integers(8_000_000, 25_000_000))  # driver latency
            msg = pointcloud2_message(stamp, FRAME_ID, cloud)
            writer.write_message(TOPIC, schema, msg, log_time=log_time, publish_time=log_time, sequence=k)
            p, yw, pt, rl = motion.at(np.array([t0]))
            stamps.append(stamp)
            poses.append(T_first_w @ _pose_matrix(p[0], yw[0], pt[0], rl[0]))
            if progress is not None:
                progress(k + 1, n_scans)
        writer.finish()
    write_tum(gt_path, stamps, np.array(poses))

    xy = np.array([p[:3, 3] for p in poses])
    path_length = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0
    yaw_first = round(float(-y0[0]), 6)  # world axes -> first-scan axes, about z
    objects = []
    for obj in scene.objects:
        objects.append(
            {
                "label": obj.label,
                "room": obj.room,
                "center": _transform(T_first_w, obj.center),
                "size": [round(float(v), 4) for v in obj.size],
                "yaw": yaw_first,
                "world_center": [round(float(v), 4) for v in obj.center],
                "world_size": [round(float(v), 4) for v in obj.size],
            }
        )

    def local_bounds(lo, hi) -> dict:
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        local = corners @ T_first_w[:3, :3].T + T_first_w[:3, 3]
        return {
            "min": [round(float(v), 4) for v in local.min(axis=0)],
            "max": [round(float(v), 4) for v in local.max(axis=0)],
        }

    rooms_out = [room | local_bounds(room["world_min"], room["world_max"]) for room in scene.rooms]
    corridor_lo = [0.0, -CORRIDOR_HALF, 0.0]
    corridor_hi = [2 * END_MARGIN + plan.n_side * ROOM_W, CORRIDOR_HALF, CEILING_Z]
    result = SimulationResult(
        out, gt_path, scene_path, n_scans, n_points, n_scans / rate_hz, path_length, out.stat().st_size, rooms, 0.0
    )
    result.seconds = round(time.perf_counter() - started, 2)
    doc = {
        "generator": "datagraph_cli.sim.simulate",
        "parameters": {
            "rooms": rooms,
            "seed": seed,
            "laps": laps,
            "rate_hz": rate_hz,
            "columns": columns,
            "max_range": max_range,
            "speed": speed,
            "sensor_height": sensor_height,
            "max_scans": max_scans,
        },
        "frames": {
            "note": "'center'/'min'/'max' are in the first scan's sensor frame (= KISS-ICP's odometry frame); 'world_*' in the building frame (x along the corridor, z up, floor z=0); sizes are world-axis extents, 'yaw' rotates them into the first-scan frame",
            "T_world_first_scan": np.round(T_w_first, 9).tolist(),
        },
        "floor_z": {"world": 0.0, "first_scan": round(float(-T_w_first[2, 3]), 4)},
        "ceiling_z": {"world": CEILING_Z, "first_scan": round(float(CEILING_Z - T_w_first[2, 3]), 4)},
        "sensor_height": sensor_height,
        "lidar": asdict(lidar)
        | {"model": "VLP-16-like", "rings": 16, "vertical_fov_deg": [-15, 15], "topic": TOPIC, "frame_id": FRAME_ID},
        "corridor": {"world_min": corridor_lo, "world_max": corridor_hi} | local_bounds(corridor_lo, corridor_hi),
        "rooms": rooms_out,
        "objects": objects,
        "summary": {
            "log": out.name,
            "scans": n_scans,
            "points": n_points,
            "duration_s": result.duration_s,
            "path_length_m": round(path_length, 3),
            "bytes": result.bytes,
        },
    }
    scene_path.write_text(json.dumps(doc, indent=1) + "\n")
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m datagraph_cli.sim.simulate",
        description="Simulate a lidar drive through a building into a ROS 2 MCAP.",
    )
    ap.add_argument("out", help="output .mcap path; <stem>_gt.tum and <stem>_scene.json are written beside it")
    ap.add_argument("--rooms", type=int, default=8, help="number of rooms (both sides of the corridor), >= 6")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--laps", type=int, default=1, help="times round the route (revisits)")
    ap.add_argument("--rate", type=float, default=5.0, help="scan rate, Hz")
    ap.add_argument("--columns", type=int, default=150, help="firings per revolution")
    ap.add_argument("--max-range", type=float, default=100.0)
    ap.add_argument("--speed", type=float, default=1.0, help="top speed, m/s")
    ap.add_argument("--max-scans", type=int, default=None, help="stop after this many scans (default: the whole route)")
    args = ap.parse_args(argv)

    def progress(k, n):
        if k % 100 == 0 or k == n:
            print(f"{k}/{n} scans", file=sys.stderr, flush=True)

    try:
        res = simulate_log(
            args.out,
            rooms=args.rooms,
            seed=args.seed,
            laps=args.laps,
            rate_hz=args.rate,
            columns=args.columns,
            max_range=args.max_range,
            speed=args.speed,
            max_scans=args.max_scans,
            progress=progress,
        )
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return err.exit_code
    print(json.dumps(res.to_dict(), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
