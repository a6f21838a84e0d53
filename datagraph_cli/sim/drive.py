"""The robot's route through the building and its drive along it, and the sensor pose at any time.

The route turns into each visited room, drives 2 m in, turns round on the spot and carries on along
the corridor, east then back west, ``laps`` times. The drive is a pure-pursuit unicycle with bounded
speed, yaw rate and accelerations; the sensor rides on it with a small mount tilt and a chassis
vibration that grows with speed, so scans carry real motion distortion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datagraph_cli.sim.building import END_MARGIN, LANE_Y, Plan, room_geometry


def _room_visit(plan: Plan, room: int, heading_east: bool, leave_east: bool | None = None) -> list[tuple[float, float]]:
    """Turn into the room, drive 2 m in, turn round on the spot, drive out and carry on along the corridor."""
    side, _, _, yn, _ = room_geometry(room, plan.n_side)
    door = plan.doors[room]
    _, tip_y, _ = plan.loops[room]
    lane = LANE_Y
    pre = door - 0.9 if heading_east else door + 0.9
    leave_east = heading_east if leave_east is None else leave_east
    post = door + 0.9 if leave_east else door - 0.9
    inward = [(door, lane + side * 0.45), (door, yn - side * 0.1), (door, yn + side * 0.6), (door, tip_y)]
    return [(pre, lane)] + inward + inward[-2::-1] + [(post, lane)]


def plan_route(plan: Plan, laps: int = 1) -> list[tuple[float, float]]:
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
    for waypoint in pts[1:]:
        a, b = out[-1], np.asarray(waypoint, float)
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


_SIXTY_DEG = math.radians(60)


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
    turn = _turn_ahead(path, horizon=16).tolist()  # 0.8 m ahead
    # the speed allowed at each path point by the turn ahead of it
    turn_cap = [v_max * max(0.4, math.cos(min(a, math.pi / 2)) ** 2) for a in turn]
    remaining = np.concatenate([np.cumsum(np.linalg.norm(np.diff(path[::-1], axis=0), axis=1))[::-1], [0.0]]).tolist()
    px, py = path[:, 0].tolist(), path[:, 1].tolist()  # plain floats: the loop below is scalar arithmetic
    last = len(px) - 1
    x, y = px[0], py[0]
    yaw = math.atan2(py[min(last, 4)] - y, px[min(last, 4)] - x)
    v = w = 0.0
    idx = 0
    rows = []
    t = 0.0
    n_rest = int(round(rest_s / dt))
    for _ in range(n_rest):
        rows.append((t, x, y, yaw, 0.0, 0.0))
        t += dt
    for _ in range(10_000_000):
        # the nearest path point in a short window ahead: never skip ahead across a turn-round
        nearest = (px[idx] - x) ** 2 + (py[idx] - y) ** 2
        for i in range(idx + 1, min(idx + 8, last + 1)):
            d2 = (px[i] - x) ** 2 + (py[i] - y) ** 2
            if d2 < nearest:
                idx, nearest = i, d2
        to_end = math.hypot(px[last] - x, py[last] - y)
        if idx >= last - 1 and to_end < 0.05 and abs(v) < 0.02:
            break
        la = max(2, int(round((0.15 + (lookahead - 0.15) * abs(v) / v_max) / 0.05)))
        k = min(last, idx + la)
        err = math.atan2(py[k] - y, px[k] - x) - yaw
        err = (err + math.pi) % (2 * math.pi) - math.pi
        w_des = max(-w_max, min(w_max, 2.5 * err))
        v_des = v_max * max(0.0, math.cos(err)) ** 3 if abs(err) < _SIXTY_DEG else 0.0
        v_des = min(v_des, turn_cap[idx])
        v_des = min(v_des, math.sqrt(max(0.0, 2 * a_max * 0.8 * (remaining[idx] + to_end * (idx >= last - 1)))))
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
    """Sensor pose (position, yaw, pitch, roll) at arbitrary times: the drive plus mount tilt, chassis
    vibration and, when asked for, the platform's own vibration.

    Chassis vibration is small (a quarter of a degree) and grows with speed. Platform vibration
    (``vibration_deg`` > 0: a tracked or legged robot, a loose mast) is a pitch and roll oscillation of
    that amplitude at several Hz (``VIBRATION_HZ``), a quarter of it at rest and all of it at speed;
    it draws from its own random stream (``vibration_rng``), so a drive without it is unchanged."""

    VIBRATION_HZ = (3.0, 9.0)

    def __init__(
        self,
        drive: Drive,
        height: float,
        rng: np.random.Generator,
        v_max: float,
        w_max: float,
        vibration_deg: float = 0.0,
        vibration_rng: np.random.Generator | None = None,
    ) -> None:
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
        self.vibration: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        if vibration_deg > 0:
            vr = vibration_rng if vibration_rng is not None else np.random.default_rng(0)
            freqs = vr.uniform(*self.VIBRATION_HZ, size=(2, 3))  # pitch, roll: 3 sinusoids each
            phases = vr.uniform(0, 2 * np.pi, size=(2, 3))
            weights = vr.uniform(0.5, 1.0, size=(2, 3))
            amps = math.radians(vibration_deg) * weights / weights.sum(axis=1, keepdims=True)  # peaks add to it
            self.vibration = (freqs, phases, amps)

    def at(self, t: np.ndarray):
        d = self.drive
        t = np.asarray(t, dtype=np.float64)
        # interpolate within the stretch of the drive the times fall in (the same values, much less searching)
        a = max(0, int(np.searchsorted(d.t, t.min())) - 1) if len(t) else 0
        b = int(np.searchsorted(d.t, t.max())) + 1 if len(t) else 0
        dt = d.t[a:b]

        def at(series: np.ndarray) -> np.ndarray:
            return np.interp(t, dt, series[a:b])

        x, y, yaw = at(d.x), at(d.y), at(d.yaw)
        level = np.clip(np.abs(at(d.v)) / self.v_max + 0.5 * np.abs(at(d.w)) / self.w_max, 0, 1)
        osc = (
            self.amps[:, :, None]
            * np.sin(2 * np.pi * self.freqs[:, :, None] * t[None, None, :] + self.phases[:, :, None])
        ).sum(axis=1)
        pitch = self.mount_pitch + level * osc[0]
        roll = self.mount_roll + level * osc[1]
        z = self.height + level * osc[2]
        if self.vibration is not None:
            freqs, phases, amps = self.vibration
            shake = (amps[:, :, None] * np.sin(2 * np.pi * freqs[:, :, None] * t + phases[:, :, None])).sum(axis=1)
            pitch = pitch + (0.25 + 0.75 * level) * shake[0]
            roll = roll + (0.25 + 0.75 * level) * shake[1]
        return np.stack([x, y, z], axis=-1), yaw, pitch, roll


def rotations(yaw, pitch, roll) -> np.ndarray:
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


def pose_matrix(position, yaw, pitch, roll) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotations(np.asarray(yaw), np.asarray(pitch), np.asarray(roll))
    T[:3, 3] = position
    return T
