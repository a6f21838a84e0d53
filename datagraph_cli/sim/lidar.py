"""The simulated lidar: a VLP-16-like sensor cast against the building, and its PointCloud2 messages.

Per the shared notes on simulated-lidar pitfalls: a random azimuth phase per scan, angular and range
noise, and per-point fire times with the sensor pose interpolated per point (``SensorMotion``), so
scans carry real motion distortion. Rays are cast analytically (floor and ceiling planes,
axis-aligned boxes, vertical cylinders); the building's tiles are traversed front to back, so the
cost follows what the sensor can see, not the size of the building. Clouds use the Velodyne
driver's layout (x, y, z, intensity, ring, time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datagraph_cli.sim.building import CEILING_Z, I_CEIL, I_FLOOR, Scene
from datagraph_cli.sim.drive import SensorMotion, rotations

TOPIC = "/velodyne_points"
FRAME_ID = "velodyne"
POINT_STEP = 22


def _slab(o, inv, lo, hi):
    """Ray/box entry and exit distances, broadcast over leading axes (elementwise: no reductions)."""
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
    best: np.ndarray = np.full(n, np.inf)
    inten: np.ndarray = np.zeros(n, dtype=np.int32)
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
    """One revolution starting at drive time ``t0``: a structured array in the Velodyne layout, each
    point in the sensor frame at its fire time."""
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
    R = rotations(yaw, pitch, roll)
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
