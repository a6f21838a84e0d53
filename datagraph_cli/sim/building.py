"""The simulated building: a corridor along +x with rooms off both sides, as boxes and cylinders.

Doorways have frames and open door leaves; rooms hold furniture (tables, desks, chairs, shelves,
cabinets, bins, crates) and fixtures (lights, pipes, radiators, panels, pilasters), so the corridor
is not degenerate for ICP; a person lies on the corridor floor, gas cylinders stand in one room, and
some rooms are empty. Every object is labelled (``Scene.objects``) for the ground truth. Boxes are
grouped into tiles (one per room, one per corridor bay) so the ray caster (``sim/lidar.py``) can
traverse them front to back.

World frame: x along the corridor, z up, floor at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datagraph_cli.errors import InputError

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
        self._bmin.append((float(lo[0]), float(lo[1]), float(lo[2])))
        self._bmax.append((float(hi[0]), float(hi[1]), float(hi[2])))
        self._bint.append(int(intensity))
        self._btile.append(self.tile)

    def cylinder(self, cx, cy, r, z0, z1, intensity: int) -> None:
        self._cyl.append((float(cx), float(cy), float(r), float(z0), float(z1)))
        self._cint.append(int(intensity))

    def label(self, label: str, lo, hi, room: int | None) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.objects.append(SceneObject(label, tuple(np.round((lo + hi) / 2, 4)), tuple(np.round(hi - lo, 4)), room))

    def freeze(self) -> None:
        self.bmin: np.ndarray = np.array(self._bmin, dtype=np.float64).reshape(-1, 3)
        self.bmax: np.ndarray = np.array(self._bmax, dtype=np.float64).reshape(-1, 3)
        self.bint = np.array(self._bint, dtype=np.int32)
        btile: np.ndarray = np.array(self._btile, dtype=np.int64)
        order = np.argsort(btile, kind="stable")
        self.bmin, self.bmax, self.bint, btile = self.bmin[order], self.bmax[order], self.bint[order], btile[order]
        n_tiles = int(btile.max()) + 1 if len(btile) else 0
        self.tile_start = np.searchsorted(btile, np.arange(n_tiles + 1))
        self.tmin = np.array([self.bmin[a:b].min(axis=0) for a, b in zip(self.tile_start[:-1], self.tile_start[1:])])
        self.tmax = np.array([self.bmax[a:b].max(axis=0) for a, b in zip(self.tile_start[:-1], self.tile_start[1:])])
        self.cyl = np.array(self._cyl, dtype=np.float64).reshape(-1, 5)
        self.cint = np.array(self._cint, dtype=np.int32)


def room_geometry(index: int, n_side: int) -> tuple[int, float, float, float, float]:
    """Room ``index`` -> (side +1 north / -1 south, x0, x1, y_near, y_far) interior bounds."""
    side = 1 if index < n_side else -1
    i = index % n_side
    x0 = END_MARGIN + i * ROOM_W + WALL / 2
    x1 = END_MARGIN + (i + 1) * ROOM_W - WALL / 2
    y_near = side * (CORRIDOR_HALF + WALL)
    y_far = side * (CORRIDOR_HALF + WALL + ROOM_D)
    return side, x0, x1, y_near, y_far


@dataclass
class Plan:
    n_side: int
    cylinder_room: int
    empty_rooms: set[int]
    visited: set[int]
    person_x: float
    doors: dict[int, float] = field(default_factory=dict)
    loops: dict[int, tuple[float, float, float]] = field(
        default_factory=dict
    )  # room -> (x, y, _) of the turn-round point


def _plan_building(rooms: int, rng: np.random.Generator) -> Plan:
    if rooms < 6:
        raise InputError(f"`rooms` must be at least 6 (3 per side of the corridor), got {rooms}", param="rooms")
    n_side = (rooms + 1) // 2
    # north room 1 holds the gas cylinders, south room 2 is empty (plus ~1 in 8 others); the person lies
    # in the corridor by the south wall just past the empty room.
    cylinder_room = 1
    empty = {n_side + 2} | {i for i in range(rooms) if i not in (cylinder_room, n_side + 2) and rng.random() < 0.12}
    person_x = END_MARGIN + min(3, n_side - 1) * ROOM_W  # on the partition between south rooms 2 and 3
    visited = {cylinder_room, n_side + 2, n_side - 1}  # + the north room at the east end
    # bigger buildings: also every fourth room further east, on both sides
    visited |= {i for i in range(rooms) if i % n_side >= 6 and i % n_side % 4 == 2 and i not in empty}
    return Plan(n_side, cylinder_room, empty, visited, person_x)


def _add_box_label(scene: Scene, label: str, lo, hi, room, intensity) -> None:
    scene.box(lo, hi, intensity)
    scene.label(label, lo, hi, room)


def _furnish(scene: Scene, plan: Plan, room: int, rng: np.random.Generator) -> None:
    """Furniture along the walls and in the corners of a room, clear of the robot's loop and approach."""
    side, x0, x1, yn, yf = room_geometry(room, plan.n_side)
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


def build_scene(rooms: int, rng: np.random.Generator) -> tuple[Scene, Plan]:
    """The building (world frame: x along the corridor, z up, floor z = 0)."""
    plan = _plan_building(rooms, rng)
    n_side = plan.n_side
    length = 2 * END_MARGIN + n_side * ROOM_W
    scene = Scene()

    # door positions (world x of the door centre); keep the person's stretch of wall free of doors,
    # and keep visited rooms' doors near the room centre so the robot's loop fits
    for room in range(rooms):
        _, x0, x1, _, _ = room_geometry(room, n_side)
        cx = (x0 + x1) / 2
        span = 0.4 if room in plan.visited else 1.0
        for _ in range(50):
            dx = cx + rng.uniform(-span, span)
            if not (room >= n_side and abs(dx - plan.person_x) < 1.5):
                break
        plan.doors[room] = dx
        if room in plan.visited:
            side, _, _, yn, yf = room_geometry(room, n_side)
            plan.loops[room] = (dx, yn + side * 2.0, 0.0)  # the turn-round point

    # rooms: each room and the corridor bay in front of it is one tile
    for room in range(rooms):
        scene.tile = room
        side, x0, x1, yn, yf = room_geometry(room, n_side)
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
        _, x0, x1, yn, _ = room_geometry(2 * n_side - 1, n_side)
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
            bay_door = plan.doors.get(room)
            if bay_door is None:
                continue
            door = bay_door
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
