"""The simulated building: a corridor along +x with rooms off both sides, as boxes and cylinders.

Doorways have frames and open door leaves; rooms hold furniture (tables, desks, chairs, shelves,
cabinets, bins, crates) and fixtures (lights, pipes, radiators, panels, pilasters), so the corridor
is not degenerate for ICP; a person lies on the corridor floor, gas cylinders stand in one room, and
some rooms are empty. Every object is labelled (``Scene.objects``) for the ground truth. Boxes are
grouped into tiles (one per room, one per corridor bay), which orders them; the ray caster
(``sim/raycast.py``) bins them into its own grid.

Layouts (``build_scene(..., layout=)``): ``offices`` (the default, the sample log's building: every
room an office), ``mixed``, the eval testbed: rooms of several kinds off the corridor (``ROOM_KINDS``:
offices, hospital wards with beds and people lying or standing, storage rooms with shelves, crates,
barrels and gas cylinders, open halls of two rooms without the wall between them, and side corridors
(junctions) whose far part may be blocked by debris), and objects where two places meet: in the door
openings of rooms the robot does not enter, along the corridor wall at junctions, on the line where a
hall's two halves join; and ``ward``, a hospital floor: every room a ward. The mixed and ward layouts
draw from their own random stream, so ``offices`` buildings stay what they were. ``designs`` makes
rooms look alike (the same door and contents in every room of a design), as real floors do: what
place recognition and loop closure must not be fooled by.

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
JUNCTION_W = 2.4  # a side corridor is as wide as the main one

PERSON_GAP = 0.4  # people stand this far from furniture: objects closer than a few cells are measured as one

LAYOUTS = ("offices", "mixed", "ward")
ROOM_KINDS = ("office", "ward", "storage", "hall", "junction")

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
    kinds: dict[int, str] = field(default_factory=dict)  # room -> one of ROOM_KINDS (absent: office)
    halls: dict[int, int] = field(default_factory=dict)  # room -> the other half of its hall

    def kind(self, room: int) -> str:
        return self.kinds.get(room, "office")

    def opening(self, room: int) -> float:
        """Half the width of the room's opening onto the corridor: a door, or a side corridor's mouth."""
        return JUNCTION_W / 2 if self.kind(room) == "junction" else DOOR_W / 2

    def space(self, room: int) -> int:
        """The open space a room is part of: a hall's two halves are one, its lower index."""
        return min(room, self.halls.get(room, room))


def _plan_building(rooms: int, rng: np.random.Generator, layout: str = "offices") -> Plan:
    if layout not in LAYOUTS:
        raise InputError(f"`layout` must be one of {', '.join(LAYOUTS)}, got {layout!r}", param="layout")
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
    plan = Plan(n_side, cylinder_room, empty, visited, person_x)
    if layout in ("mixed", "ward"):
        cycle = _MIXED_CYCLE if layout == "mixed" else ["ward"]
        _assign_kinds(plan, rooms, np.random.default_rng(int(rng.integers(2**63))), cycle)
    return plan


_MIXED_CYCLE = ["ward", "junction", "storage", "hall", "office", "ward", "storage", "junction"]


def _assign_kinds(plan: Plan, rooms: int, rng: np.random.Generator, cycle: list[str]) -> None:
    """Room kinds for the mixed and ward layouts, and which of them the robot enters.

    The gas-cylinder room is a storage room; the empty rooms stay empty offices. The others take
    kinds in a shuffled ``cycle`` (mixed: every kind in every building of 8 rooms or more; ward:
    every one a ward); a hall takes two
    neighbouring rooms of one side. The robot enters every junction and every other ward, storage
    room and hall, so each kind is seen from inside and from the corridor only."""
    n_side = plan.n_side
    plan.kinds[plan.cylinder_room] = "storage"
    free = [i for i in range(rooms) if i != plan.cylinder_room and i not in plan.empty_rooms]
    order = list(rng.permutation(len(cycle)))
    k = 0
    for i in free:
        if i in plan.kinds:
            continue
        kind = cycle[order[k % len(cycle)]]
        k += 1
        if kind == "junction" and i in (n_side + 2, n_side + 3):
            kind = "ward"  # a side corridor's wide mouth does not fit beside the person lying in the corridor
        partner = i + 1
        if kind == "hall":
            ok = partner % n_side != 0 and partner < rooms and partner in free and partner not in plan.kinds
            if not ok:
                kind = "office"
            else:
                plan.kinds[partner] = "hall"
                plan.halls[i], plan.halls[partner] = partner, i
        plan.kinds[i] = kind
    seen: dict[str, int] = {}
    for i in sorted(plan.kinds):
        kind = plan.kinds[i]
        if kind == "hall" and plan.halls[i] < i:
            continue  # a hall is entered through its first half's door
        n = seen.get(kind, 0)
        seen[kind] = n + 1
        if kind == "junction" or (kind in ("ward", "storage", "hall") and n % 2 == 0):
            plan.visited.add(i)


def _add_box_label(scene: Scene, label: str, lo, hi, room, intensity) -> None:
    scene.box(lo, hi, intensity)
    scene.label(label, lo, hi, room)


def _shelf(scene: Scene, fp, h: float, room: int, rng: np.random.Generator) -> None:
    """A shelf of height ``h`` on footprint (x0, x1, y0, y1): two sides, 4-6 boards, boxes on some."""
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


def _gas_cylinder(scene: Scene, cx: float, cy: float, room: int | None) -> None:
    scene.cylinder(cx, cy, 0.12, 0.0, 1.4, 140)
    scene.cylinder(cx, cy, 0.035, 1.4, 1.52, 160)  # valve
    scene.label("gas_cylinder", (cx - 0.12, cy - 0.12, 0.0), (cx + 0.12, cy + 0.12, 1.52), room)


def _barrel(scene: Scene, cx: float, cy: float, room: int | None) -> None:
    """A 200-litre drum: 0.58 m across, 0.88 m high."""
    scene.cylinder(cx, cy, 0.29, 0.0, 0.88, 105)
    scene.label("barrel", (cx - 0.29, cy - 0.29, 0.0), (cx + 0.29, cy + 0.29, 0.88), room)


def _person_lying(scene: Scene, start: float, across: float, room: int | None, along_y: bool = False) -> None:
    """A person lying on the floor, feet at ``start`` along x, head towards +x, centred on y =
    ``across`` (``along_y``: feet at y = ``start``, head towards +y, centred on x = ``across``)."""
    parts = [((0.0, -0.18, 0.0), (0.85, 0.18, 0.2), 30), ((0.85, -0.25, 0.0), (1.5, 0.25, 0.3), 30)]
    parts.append(((1.53, -0.1, 0.0), (1.75, 0.1, 0.21), 25))  # legs, torso with arms, head

    def at(p):
        u, v, z = p  # along the body, across it, up
        return (across + v, start + u, z) if along_y else (start + u, across + v, z)

    for lo, hi, inten in parts:
        scene.box(at(lo), at(hi), inten)
    corners = np.array([at((0.0, -0.25, 0.0)), at((1.75, 0.25, 0.3))])
    scene.label("person_lying", corners.min(axis=0), corners.max(axis=0), room)


def _person_standing(scene: Scene, cx: float, cy: float, room: int | None) -> None:
    """A person standing, 1.72 m tall, 0.45 m across the shoulders."""
    for dx in (-0.11, 0.11):
        scene.box((cx + dx - 0.07, cy - 0.08, 0.0), (cx + dx + 0.07, cy + 0.08, 0.85), 30)  # legs
    scene.box((cx - 0.225, cy - 0.13, 0.85), (cx + 0.225, cy + 0.13, 1.45), 30)  # torso and arms
    scene.box((cx - 0.1, cy - 0.11, 1.48), (cx + 0.1, cy + 0.11, 1.72), 25)  # head
    scene.label("person_standing", (cx - 0.225, cy - 0.13, 0.0), (cx + 0.225, cy + 0.13, 1.72), room)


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
            _gas_cylinder(scene, cx, cy, room)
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
            _shelf(scene, fp, h, room, rng)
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


def _room_record(scene: Scene, plan: Plan, room: int) -> None:
    side, x0, x1, yn, yf = room_geometry(room, plan.n_side)
    record = {
        "index": room,
        "name": f"{'N' if side > 0 else 'S'}{room % plan.n_side}",
        "side": "north" if side > 0 else "south",
        "empty": room in plan.empty_rooms,
        "gas_cylinders": room == plan.cylinder_room,
        "visited": room in plan.visited,
        "door_x": round(plan.doors[room], 4),
        "world_min": [round(x0, 4), round(min(yn, yf), 4), 0.0],
        "world_max": [round(x1, 4), round(max(yn, yf), 4), CEILING_Z],
    }
    if plan.kinds:  # the mixed layout: the room's kind, and the open space it is part of
        record |= {"kind": plan.kind(room), "space": plan.space(room)}
    scene.rooms.append(record)


class _Floor:
    """Free floor in a room of the mixed layout: inside it (a hall: both halves), clear of the robot's
    door approach and turn-round and of what stands there already, with a 0.1 m gap."""

    def __init__(self, scene: Scene, plan: Plan, room: int) -> None:
        side, x0, x1, yn, yf = room_geometry(room, plan.n_side)
        rooms = [room] + ([plan.halls[room]] if room in plan.halls else [])
        self.x0 = min(room_geometry(r, plan.n_side)[1] for r in rooms)
        self.x1 = max(room_geometry(r, plan.n_side)[2] for r in rooms)
        self.side, self.yn, self.yf = side, yn, yf
        self.ylo, self.yhi = min(yn, yf), max(yn, yf)
        self.keep_out: list[tuple[float, float, float, float]] = []  # the robot's: 0.1 m from anything
        self.taken: list[tuple[float, float, float, float]] = []
        for r in rooms:
            d, half = plan.doors[r], plan.opening(r)
            a0, a1 = sorted((yn - side * 0.1, yn + side * 1.4))
            self.keep_out.append((d - half - 0.3, d + half + 0.3, a0, a1))  # the door approach
            if r in plan.loops:
                cx, cy, _ = plan.loops[r]
                self.keep_out.append((cx - 0.8, cx + 0.8, min(yn, cy) - 0.8, max(yn, cy) + 0.8))
        for o in scene.objects:
            if o.room in rooms and o.center[2] - o.size[2] / 2 < 1.0:
                (cx, cy, _), (sx, sy, _) = o.center, o.size
                self.taken.append((cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2))

    def y(self, depth: float) -> float:
        """The y of a point ``depth`` metres in from the corridor wall."""
        return self.yn + self.side * depth

    def span(self, d0: float, d1: float) -> tuple[float, float]:
        return tuple(sorted((self.y(d0), self.y(d1))))  # type: ignore[return-value]

    def take(self, ax0: float, ax1: float, ay0: float, ay1: float, gap: float = 0.1) -> bool:
        """Claim the footprint when it is free, ``gap`` metres from anything taken; whether it was."""
        if ax0 < self.x0 + 0.02 or ax1 > self.x1 - 0.02 or ay0 < self.ylo + 0.02 or ay1 > self.yhi - 0.02:
            return False
        for (bx0, bx1, by0, by1), g in [(b, 0.1) for b in self.keep_out] + [(b, gap) for b in self.taken]:
            if ax0 < bx1 + g and ax1 > bx0 - g and ay0 < by1 + g and ay1 > by0 - g:
                return False
        self.taken.append((ax0, ax1, ay0, ay1))
        return True

    def somewhere(self, rng: np.random.Generator, w: float, d: float, depth: tuple[float, float], gap: float = 0.1):
        """A free w (x) by d (y) footprint between the given depths, or None."""
        for _ in range(30):
            ax0 = rng.uniform(self.x0 + 0.05, self.x1 - 0.05 - w)
            ay0 = min(self.span(*depth)) + rng.uniform(0.0, max(0.0, abs(depth[1] - depth[0]) - d))
            if self.take(ax0, ax0 + w, ay0, ay0 + d, gap):
                return ax0, ax0 + w, ay0, ay0 + d
        return None


def _bed(scene: Scene, x0: float, x1: float, y0: float, y1: float, head_y: float, room: int) -> None:
    """A hospital bed on (x0..x1, y0..y1): legs, a mattress 0.55 m high, a headboard at ``head_y``."""
    for lx, ly in ((x0, y0), (x1 - 0.05, y0), (x0, y1 - 0.05), (x1 - 0.05, y1 - 0.05)):
        scene.box((lx, ly, 0.0), (lx + 0.05, ly + 0.05, 0.35), 90)
    scene.box((x0, y0, 0.35), (x1, y1, 0.55), 70)
    hy0, hy1 = (head_y, head_y + 0.05) if head_y < (y0 + y1) / 2 else (head_y - 0.05, head_y)
    scene.box((x0, hy0, 0.35), (x1, hy1, 1.0), 95)
    scene.label("bed", (x0, y0, 0.0), (x1, y1, 1.0), room)


def _ward(scene: Scene, plan: Plan, room: int, rng: np.random.Generator) -> None:
    """A ward: a bed along each side wall, its head at the back wall; in the aisle between them a person
    standing (a visitor), or a person lying on the floor, or nobody; a cabinet by the door."""
    f = _Floor(scene, plan, room)
    y0, y1 = f.span(2.95, 4.95)
    for bx0 in (f.x0 + 0.05, f.x1 - 1.0):
        if f.take(bx0, bx0 + 0.95, y0, y1):
            _bed(scene, bx0, bx0 + 0.95, y0, y1, f.yf - f.side * 0.02, room)
    who = rng.choice(["standing", "lying", "nobody"], p=[0.45, 0.35, 0.2])
    mid = (f.x0 + f.x1) / 2
    if who == "standing":
        fp = f.somewhere(rng, 0.45, 0.26, (3.2, 4.7), gap=PERSON_GAP)
        if fp is not None:
            _person_standing(scene, (fp[0] + fp[1]) / 2, (fp[2] + fp[3]) / 2, room)
    elif who == "lying":
        ly0 = min(f.span(3.1, 4.9))
        if f.take(mid - 0.27, mid + 0.27, ly0, ly0 + 1.77, gap=PERSON_GAP):
            _person_lying(scene, ly0, mid, room, along_y=True)
    fp = f.somewhere(rng, 0.5, 0.45, (0.2, 1.2))
    if fp is not None:
        _add_box_label(scene, "cabinet", (fp[0], fp[2], 0.0), (fp[1], fp[3], rng.uniform(0.8, 1.1)), room, 100)


def _storage(scene: Scene, plan: Plan, room: int, rng: np.random.Generator) -> None:
    """A storage room: shelves along the side walls, and along the back wall a row of barrels, crates
    and (always in the gas-cylinder room, else sometimes) gas cylinders; one crate or barrel stands
    free in the middle."""
    f = _Floor(scene, plan, room)
    for sx0 in (f.x0 + 0.03, f.x1 - 0.48):
        ya, yb = f.span(rng.uniform(1.4, 2.2), 4.9)
        if f.take(sx0, sx0 + 0.45, ya, yb):
            _shelf(scene, (sx0, sx0 + 0.45, ya, yb), rng.uniform(1.8, 2.2), room, rng)
    items = ["barrel"] * int(rng.integers(1, 4)) + ["crate"] * int(rng.integers(1, 4))
    if room == plan.cylinder_room or rng.random() < 0.4:
        items += ["gas_cylinder"] * int(rng.integers(2, 5))
    rng.shuffle(items)
    x = f.x0 + 0.6
    for item in items:
        size = {"barrel": 0.58, "crate": rng.uniform(0.4, 0.6), "gas_cylinder": 0.24}[item]
        ya, yb = f.span(4.93 - size, 4.93)
        if x + size > f.x1 - 0.6 or not f.take(x, x + size, ya, yb):
            continue
        if item == "crate":
            _add_box_label(scene, "crate", (x, ya, 0.0), (x + size, yb, size * rng.uniform(0.7, 1.0)), room, 65)
        elif item == "barrel":
            _barrel(scene, x + 0.29, (ya + yb) / 2, room)
        else:
            _gas_cylinder(scene, x + 0.12, (ya + yb) / 2, room)
        x += size + rng.uniform(0.12, 0.35)
    fp = f.somewhere(rng, 0.58, 0.58, (3.0, 4.0))
    if fp is not None:
        if rng.random() < 0.5:
            _barrel(scene, (fp[0] + fp[1]) / 2, (fp[2] + fp[3]) / 2, room)
        else:
            _add_box_label(scene, "crate", (fp[0], fp[2], 0.0), (fp[1], fp[3], 0.5), room, 65)


def _hall_middle(scene: Scene, plan: Plan, room: int, rng: np.random.Generator) -> None:
    """Where a hall's two halves meet (the line of the missing wall): a barrel and a crate on it, and
    sometimes a person standing in the hall, so that two places in one open space both see them."""
    f = _Floor(scene, plan, room)
    xb = room_geometry(room, plan.n_side)[1] - WALL / 2
    for depth in (rng.uniform(3.3, 4.2), rng.uniform(1.6, 2.6)):
        ya, yb = f.span(depth - 0.29, depth + 0.29)
        if f.take(xb - 0.29, xb + 0.29, ya, yb):
            if depth > 3.0:
                _barrel(scene, xb, (ya + yb) / 2, room)
            else:
                _add_box_label(scene, "crate", (xb - 0.25, ya + 0.04, 0.0), (xb + 0.25, yb - 0.04, 0.45), room, 65)
    if rng.random() < 0.5:
        fp = f.somewhere(rng, 0.45, 0.26, (1.8, 4.5), gap=PERSON_GAP)
        if fp is not None:
            _person_standing(scene, (fp[0] + fp[1]) / 2, (fp[2] + fp[3]) / 2, room)


def _junction(scene: Scene, plan: Plan, room: int, rng: np.random.Generator) -> None:
    """A side corridor off the main one (a junction): as wide as the corridor, 5 m long, with a dead
    end. Often debris blocks its far part (``blockage``: the robot turning round short of it cannot
    pass); otherwise a crate or two stand along its walls."""
    side, x0, x1, yn, yf = room_geometry(room, plan.n_side)
    door, half = plan.doors[room], JUNCTION_W / 2
    ywall0 = side * CORRIDOR_HALF
    scene.box((x0 - WALL / 2, ywall0, 0), (door - half - WALL, yn, CEILING_Z), I_WALL)  # corridor wall
    scene.box((door + half + WALL, ywall0, 0), (x1 + WALL / 2, yn, CEILING_Z), I_WALL)
    for wx in (door - half - WALL, door + half):  # the side corridor's walls, from the corridor to its end
        scene.box((wx, ywall0, 0), (wx + WALL, yf, CEILING_Z), I_WALL)
    scene.box((x0 - WALL, yn, 0), (x0, yf, CEILING_Z), I_WALL)  # the partitions of the slot
    scene.box((x1, yn, 0), (x1 + WALL, yf, CEILING_Z), I_WALL)
    scene.box((x0 - WALL, yf, 0), (x1 + WALL, yf + side * WALL, CEILING_Z), I_WALL)
    lo, hi = door - half + 0.02, door + half - 0.02
    y_at = lambda d: yn + side * d  # noqa: E731 - the y at a depth into the side corridor
    if rng.random() < 0.6:
        d0, d1 = rng.uniform(3.2, 3.5), rng.uniform(4.0, 4.4)
        x, tops = lo, []
        while x < hi - 0.2:  # debris across the whole width, gaps under a robot's width
            w = min(rng.uniform(0.35, 0.8), hi - x)
            ya, yb = sorted((y_at(d0 + rng.uniform(0, 0.2)), y_at(d1 - rng.uniform(0, 0.2))))
            top = rng.uniform(0.45, 1.1)
            scene.box((x, ya, 0.0), (x + w, yb, top), int(rng.integers(50, 120)))
            tops.append(top)
            x += w + rng.uniform(0.05, 0.25)
        ya, yb = sorted((y_at(d0), y_at(d1)))
        scene.label("blockage", (lo, ya, 0.0), (min(x, hi), yb, max(tops)), room)
    else:
        for wx in (lo, hi - 0.5):
            if rng.random() < 0.6:
                ya, yb = sorted((y_at(rng.uniform(3.1, 3.8)), y_at(4.4)))
                _add_box_label(scene, "crate", (wx, ya, 0.0), (wx + 0.5, ya + 0.5, 0.5), room, 65)
    _room_record(scene, plan, room)


def _corridor_spot(plan: Plan, x: float, w: float) -> bool:
    """Whether an object from x to x + w may stand against the corridor's south wall: clear of every
    door's approach (the robot swings through south doors) and of the person lying there."""
    for room, door in plan.doors.items():
        if room >= plan.n_side and abs(door - (x + w / 2)) < plan.opening(room) + w / 2 + 0.9:
            return False
    length = 2 * END_MARGIN + plan.n_side * ROOM_W
    return 0.8 < x and x + w < length - 0.8 and abs(plan.person_x - (x + w / 2)) > 1.6 + w / 2


def _junction_mouth(scene: Scene, plan: Plan, room: int, rng: np.random.Generator) -> None:
    """At the junction, in the main corridor against its south wall (the robot keeps north of the
    centre line): barrels, or a pair of gas cylinders, or a crate, beside the side corridor's mouth."""
    door = plan.doors[room]
    kind = rng.choice(["barrel", "gas_cylinder", "crate"])
    w = {"barrel": 0.58, "gas_cylinder": 0.56, "crate": 0.5}[str(kind)]
    for x in (door + JUNCTION_W / 2 + 0.3, door - JUNCTION_W / 2 - 0.3 - w):
        if _corridor_spot(plan, x, w):
            break
    else:
        return
    y = -CORRIDOR_HALF + 0.31
    if kind == "barrel":
        _barrel(scene, x + 0.29, y, None)
    elif kind == "gas_cylinder":
        _gas_cylinder(scene, x + 0.12, -CORRIDOR_HALF + 0.14, None)
        _gas_cylinder(scene, x + 0.44, -CORRIDOR_HALF + 0.14, None)
    else:
        _add_box_label(scene, "crate", (x, -CORRIDOR_HALF + 0.02, 0.0), (x + w, -CORRIDOR_HALF + 0.45, 0.5), None, 65)


def _in_doorway(scene: Scene, plan: Plan, room: int, rng: np.random.Generator) -> None:
    """Something left standing in the door opening of a room the robot does not enter: seen from the
    corridor and from inside. It belongs to the corridor's part of the building (``room`` None)."""
    side, _, _, _, _ = room_geometry(room, plan.n_side)
    door = plan.doors[room]
    y = side * (CORRIDOR_HALF + WALL / 2)
    kind = rng.choice(["barrel", "gas_cylinder", "crate"])
    if kind == "barrel":
        _barrel(scene, door, y, None)
    elif kind == "gas_cylinder":
        _gas_cylinder(scene, door, y, None)
    else:
        _add_box_label(scene, "crate", (door - 0.25, y - 0.2, 0.0), (door + 0.25, y + 0.2, 0.45), None, 65)


def build_scene(rooms: int, rng: np.random.Generator, layout: str = "offices", designs: int = 0) -> tuple[Scene, Plan]:
    """The building (world frame: x along the corridor, z up, floor z = 0); ``layout`` in ``LAYOUTS``.

    ``designs`` > 0: rooms that look alike, as on a hospital floor or in an office block: the rooms
    of one side take ``designs`` designs in turn along the corridor, and rooms of one design draw
    their door position and their contents from that design's own random stream (a room the robot
    enters keeps clear of its path, so it may differ a little from its twins). 0: every room its own."""
    if designs < 0:
        raise InputError(f"`designs` must be 0 (every room its own) or more, got {designs}", param="designs")
    plan = _plan_building(rooms, rng, layout)
    n_side = plan.n_side
    length = 2 * END_MARGIN + n_side * ROOM_W
    scene = Scene()
    design_seed = int(rng.integers(2**63)) if designs else 0
    room_rng: dict[int, np.random.Generator] = {}
    for room in range(rooms):
        side_key = 0 if room < n_side else 1
        room_rng[room] = np.random.default_rng([design_seed, side_key, room % n_side % designs]) if designs else rng

    # door positions (world x of the door centre); keep the person's stretch of wall free of doors,
    # and keep visited rooms' doors near the room centre so the robot's loop fits
    for room in range(rooms):
        _, x0, x1, _, _ = room_geometry(room, n_side)
        cx = (x0 + x1) / 2
        span = 0.4 if room in plan.visited or designs else 1.0
        for attempt in range(50):
            dx = cx + (room_rng[room] if attempt == 0 else rng).uniform(-span, span)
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
        kind = plan.kind(room)
        ywall0, ywall1 = side * CORRIDOR_HALF, yn  # the corridor wall on this side
        own = room_rng[room]
        if kind == "junction":
            _junction(scene, plan, room, own)
            continue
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
        hinge_left = own.random() < 0.5
        lx = door - DOOR_W / 2 + 0.06 if hinge_left else door + DOOR_W / 2 - 0.1
        scene.box((lx, yn, 0.01), (lx + 0.04, yn + side * 0.86, DOOR_H - 0.05), 85)
        scene.label(
            "door", (lx, min(yn, yn + side * 0.86), 0.01), (lx + 0.04, max(yn, yn + side * 0.86), DOOR_H - 0.05), room
        )
        # partition walls on both sides (none between a hall's two halves) and the back wall
        if plan.halls.get(room) != room - 1:
            scene.box((x0 - WALL, yn, 0), (x0, yf, CEILING_Z), I_WALL)
        if plan.halls.get(room) != room + 1:
            scene.box((x1, yn, 0), (x1 + WALL, yf, CEILING_Z), I_WALL)
        scene.box((x0 - WALL, yf, 0), (x1 + WALL, yf + side * WALL, CEILING_Z), I_WALL)
        empty = room in plan.empty_rooms
        if not empty:
            if kind == "ward":
                _ward(scene, plan, room, own)
            elif kind == "storage":
                _storage(scene, plan, room, own)
            else:
                _furnish(scene, plan, room, own)
                if kind == "hall" and plan.halls[room] < room:
                    _hall_middle(scene, plan, room, own)
        if plan.kinds and room not in plan.visited and rng.random() < 0.35:
            _in_doorway(scene, plan, room, rng)
        _room_record(scene, plan, room)

    for room in sorted(plan.kinds):
        if plan.kind(room) == "junction":
            _junction_mouth(scene, plan, room, rng)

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
                if abs(px + 0.15 - door) > plan.opening(room) + 0.4:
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
                half = plan.opening(room)
                clear_door = fx > door + half + 0.15 or fx + w < door - half - 0.15
                clear_person = s > 0 or fx > plan.person_x + 1.1 or fx + w < plan.person_x - 1.1
                if clear_door and clear_person:
                    lo = (fx, s * (CORRIDOR_HALF - d), z0)
                    hi = (fx + w, s * CORRIDOR_HALF, z0 + h)
                    _add_box_label(scene, str(kind), lo, hi, None, 120)
                    break

    # the person lying on the corridor floor by the south wall, head towards +x (own tile)
    scene.tile = rooms + n_bays
    _person_lying(scene, plan.person_x - 0.875, -CORRIDOR_HALF + 0.45, None)
    scene.freeze()
    return scene, plan
