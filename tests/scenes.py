"""Synthetic scenes for the geometry tests, sampled like the build samples a lidar.

Scenes are lists of primitives: axis-aligned boxes, boxes turned about z (``obox``) and vertical
cylinders, in metres, z up, the floor at ``FLOOR`` (one sensor height below the first scan's frame).
``lidar_cloud`` casts a spinning multi-beam sensor's rays from poses along a path (ring patterns,
occlusion, partial views of objects), adds range noise and outliers and voxel-downsamples to 5 cm like
the build step; ``surface_cloud`` samples the visible surfaces uniformly.
"""

from __future__ import annotations

import numpy as np

FLOOR = -0.5
ROOM_H = 2.6
PATH = [(-1.5 + 0.5 * i, 0.0) for i in range(7)]  # the robot's poses through the middle of ``room()``


def box(x0, y0, z0, x1, y1, z1):
    return ("box", np.array([x0, y0, z0], float), np.array([x1, y1, z1], float))


def cylinder(cx, cy, r, z0, z1):
    return ("cyl", np.array([cx, cy], float), r, z0, z1)


def room(sx=6.0, sy=5.0, height=ROOM_H, door=(1.0, 0.9), t=0.1):
    """Floor, ceiling and four walls around the origin; a door gap (centre x, width) in the +y wall."""
    x0, x1, y0, y1 = -sx / 2, sx / 2, -sy / 2, sy / 2
    z0, z1 = FLOOR, FLOOR + height
    dc, dw = door
    return [
        box(x0, y0, z0 - t, x1, y1, z0),  # floor
        box(x0, y0, z1, x1, y1, z1 + t),  # ceiling
        box(x0 - t, y0, z0, x0, y1, z1),
        box(x1, y0, z0, x1 + t, y1, z1),
        box(x0, y0 - t, z0, x1, y0, z1),
        box(x0, y1, z0, dc - dw / 2, y1 + t, z1),
        box(dc + dw / 2, y1, z0, x1, y1 + t, z1),
    ]


def obox(cx, cy, length, width, z0, z1, yaw_deg=0.0):
    """A box ``length`` x ``width`` (along its yaw, across it) centred on (cx, cy), turned by ``yaw_deg`` about z."""
    half = np.array([length / 2, width / 2, (z1 - z0) / 2])
    return ("obox", np.array([cx, cy, (z0 + z1) / 2], float), half, np.deg2rad(yaw_deg))


def voxelize(p, voxel=0.05):
    """The mean of the points in each occupied voxel, in voxel order."""
    keys = np.floor(p / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    _, inv = np.unique((keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2], return_inverse=True)
    sums = np.zeros((inv.max() + 1, 3))
    np.add.at(sums, inv, p)
    return sums / np.bincount(inv)[:, None]


def _ray_hits(origin, dirs, prims):
    t_best = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for prim in prims:
            if prim[0] in ("box", "obox"):
                if prim[0] == "box":
                    lo, hi, o, d = prim[1], prim[2], origin, dirs
                else:  # into the box's own frame: turned back by its yaw about its centre
                    _, c, half, yaw = prim
                    rot = np.array([[np.cos(yaw), np.sin(yaw), 0], [-np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
                    lo, hi, o, d = -half, half, rot @ (origin - c), dirs @ rot.T
                t1 = (lo - o) / d
                t2 = (hi - o) / d
                near, far = np.minimum(t1, t2), np.maximum(t1, t2)  # per axis (NaN: a ray in the slab's plane)
                tmin = np.fmax(np.fmax(near[:, 0], near[:, 1]), near[:, 2])
                tmax = np.fmin(np.fmin(far[:, 0], far[:, 1]), far[:, 2])
                ok = (tmax >= tmin) & (tmin > 1e-6)
                t_best = np.where(ok & (tmin < t_best), tmin, t_best)
            else:
                _, c, r, z0, z1 = prim
                o = origin[:2] - c
                d = dirs[:, :2]
                a = (d**2).sum(1)
                b = 2 * (d @ o)
                cc = o @ o - r * r
                disc = b * b - 4 * a * cc
                t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
                z = origin[2] + t * dirs[:, 2]
                ok = (disc >= 0) & (t > 1e-6) & (z >= z0) & (z <= z1)
                t_best = np.where(ok & (t < t_best), t, t_best)
                tc = (z1 - origin[2]) / dirs[:, 2]  # top cap
                pc = origin[:2] + tc[:, None] * d - c
                okc = (tc > 1e-6) & ((pc**2).sum(1) <= r * r)
                t_best = np.where(okc & (tc < t_best), tc, t_best)
    return t_best


def lidar_cloud(prims, path, beams=16, fov=15.0, seed=0, n_outliers=15, max_range=8.0):
    """Points seen by a spinning ``beams``-line lidar (+-``fov`` deg) from poses along ``path`` (z=0)."""
    rng = np.random.default_rng(seed)
    out = []
    for _k, (px, py) in enumerate(path):
        origin = np.array([px, py, 0.0])
        az = np.deg2rad(np.arange(0, 360, 0.4) + rng.uniform(0, 0.4))
        el = np.deg2rad(np.linspace(-fov, fov, beams) + rng.normal(0, 0.3))
        A, E = np.meshgrid(az, el)
        dirs = np.c_[(np.cos(E) * np.cos(A)).ravel(), (np.cos(E) * np.sin(A)).ravel(), np.sin(E).ravel()]
        t = _ray_hits(origin, dirs, prims)
        ok = t < max_range
        t = t[ok] + rng.normal(0, 0.01, ok.sum())
        out.append(origin + dirs[ok] * t[:, None])
    p = np.concatenate(out)
    lo, hi = p.min(0), p.max(0)
    p = np.concatenate([p, rng.uniform(lo, hi, (n_outliers, 3))])
    return voxelize(p)


def surface_cloud(prims, density=600, seed=0, n_outliers=15):
    """Uniformly sampled visible surfaces (box tops/sides, cylinder sides, the floor but under what stands on
    it) with 1 cm noise; no ``obox``."""
    rng = np.random.default_rng(seed)
    out = []
    for prim in prims:
        if prim[0] == "box":
            lo, hi = prim[1], prim[2]
            ext = hi - lo
            structure = ext[2] >= 2.0 or ext[:2].max() >= 3.0  # walls, floor, ceiling: inner faces only
            for axis in range(3):
                for side in (0, 1):
                    if axis == 2 and side == 0 and lo[2] <= FLOOR + 1e-6:
                        continue  # bottom face on the floor is hidden
                    face = hi[axis] if side else lo[axis]
                    inward = (side == 0) == (face > 0)  # the face's normal points towards the origin
                    if structure and not inward:
                        continue
                    u, v = [a for a in range(3) if a != axis]
                    n = int(density * ext[u] * ext[v]) + 1
                    s = rng.uniform(0, 1, (n, 3)) * ext + lo
                    s[:, axis] = hi[axis] if side else lo[axis]
                    out.append(s)
        elif prim[0] == "cyl":
            _, c, r, z0, z1 = prim
            n = int(density * 2 * np.pi * r * (z1 - z0)) + 1
            a = rng.uniform(0, 2 * np.pi, n)
            out.append(np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a), rng.uniform(z0, z1, n)])
        else:
            raise ValueError(f"surface_cloud samples boxes and cylinders, not {prim[0]!r}")
    p = np.concatenate(out)
    # The floor under an object standing on it is hidden from every viewpoint, as from a lidar.
    on_floor = np.abs(p[:, 2] - FLOOR) < 1e-9
    for prim in prims:
        if prim[0] == "box" and prim[1][2] <= FLOOR + 1e-6 < prim[2][2] and (prim[2] - prim[1])[:2].max() < 3.0:
            (x0, y0), (x1, y1) = prim[1][:2], prim[2][:2]
            on_floor &= ~((p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1))
        elif prim[0] == "cyl" and prim[3] <= FLOOR + 1e-6:
            on_floor &= np.hypot(p[:, 0] - prim[1][0], p[:, 1] - prim[1][1]) >= prim[2]
    p = p[~(np.abs(p[:, 2] - FLOOR) < 1e-9) | on_floor]
    p += rng.normal(0, 0.01, p.shape)
    lo, hi = p.min(0), p.max(0)
    p = np.concatenate([p, rng.uniform(lo, hi, (n_outliers, 3))])
    return voxelize(p)
