"""Ray casting against the simulated building: the distance to the first surface along each ray.

Surfaces are analytic: the floor and ceiling planes, axis-aligned boxes and vertical cylinders
(``sim.building.Scene``). ``RayCaster`` bins the boxes and cylinders into a uniform grid so that a
ray is tested only against what stands in the cells it crosses; every hit is computed with the same
arithmetic whichever cells it was found through, so the ranges do not depend on the binning.
"""

from __future__ import annotations

import math

import numpy as np

from datagraph_cli.sim.building import CEILING_Z, I_CEIL, I_FLOOR, Scene


class RayCaster:
    """The scene's boxes and cylinders binned into a uniform grid of ``CELL``-metre squares (x, y), so
    a ray is tested only against what stands in the cells it crosses.

    Rays are cast in rounds of growing reach (``REACHES``): a round gathers, for every ray still going,
    the cells its segment crosses from where the last round stopped to this round's reach (or to the
    floor, the ceiling or a hit already found, when nearer), and tests the boxes and cylinders binned
    there. A ray whose nearest hit lies within the reach is done. Most rays hit something within a
    few metres; only the few that run along a corridor go on, so the cost follows what the sensor can
    see, not the size of the building. Each hit is computed with the same arithmetic whichever cells
    it was found through, so a scene casts the same ranges however it is binned.
    """

    CELL = 1.0
    REACHES = (2.0, 5.0, 12.0, 30.0, math.inf)

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        c = scene.cyl
        lo = np.vstack([scene.bmin[:, :2], c[:, :2] - c[:, 2:3]]).min(axis=0) if len(scene.bmin) else np.zeros(2)
        hi = np.vstack([scene.bmax[:, :2], c[:, :2] + c[:, 2:3]]).max(axis=0) if len(scene.bmax) else np.ones(2)
        self.origin = lo - self.CELL
        self.nx, self.ny = (np.ceil((hi - lo) / self.CELL).astype(int) + 2).tolist()
        self.box_lo, self.box_hi = scene.bmin.T.copy(), scene.bmax.T.copy()  # per axis, contiguous
        self.box_start, self.box_items = self._bin(scene.bmin[:, :2], scene.bmax[:, :2])
        self.cyl_start, self.cyl_items = self._bin(c[:, :2] - c[:, 2:3], c[:, :2] + c[:, 2:3])

    def _cell_range(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pad = 1e-6  # a face on a cell border is binned on both sides
        a = np.floor((lo - pad - self.origin) / self.CELL).astype(np.int64)
        b = np.floor((hi + pad - self.origin) / self.CELL).astype(np.int64)
        a = np.clip(a, 0, [self.nx - 1, self.ny - 1])
        b = np.clip(b, 0, [self.nx - 1, self.ny - 1])
        return a, b

    def _bin(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CSR lists (start per cell, item indices) of the items whose footprint overlaps each cell."""
        a, b = self._cell_range(lo, hi)
        wx, wy = b[:, 0] - a[:, 0] + 1, b[:, 1] - a[:, 1] + 1
        count = wx * wy
        item = np.repeat(np.arange(len(lo)), count)
        k = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
        ix = a[item, 0] + k % wx[item]
        iy = a[item, 1] + k // wx[item]
        cell = ix * self.ny + iy
        order = np.argsort(cell, kind="stable")  # each cell's items in index order
        start = np.searchsorted(cell[order], np.arange(self.nx * self.ny + 1))
        return start, item[order]

    def _cells(self, o: np.ndarray, d: np.ndarray, t0: np.ndarray, t1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ray, cell) for every cell the segments o + t d, t in [t0, t1], pass through (a cell may repeat).

        A segment passes through the cell it starts in and, at each grid line it crosses, enters the
        cell beyond the line. A point within a hair of a grid line lists the cells on both sides of
        it, so rounding never skips the cell a segment goes on into at a corner."""
        hair = 1e-6
        rays = np.arange(len(o))
        g0 = (o + t0[:, None] * d)[:, :2] - self.origin  # grid coordinates (metres)
        g1 = (o + t1[:, None] * d)[:, :2] - self.origin
        c0 = np.floor(g0 / self.CELL)
        n = np.abs(np.floor(g1 / self.CELL) - c0).astype(np.int64)  # grid lines crossed, per axis
        r_out, x_out, y_out = (
            [rays],
            [np.floor((g0[:, 0] - hair) / self.CELL)],
            [np.floor((g0[:, 1] - hair) / self.CELL)],
        )
        for ax in range(2):
            r = np.repeat(rays, n[:, ax])
            k = np.arange(len(r)) - np.repeat(np.cumsum(n[:, ax]) - n[:, ax], n[:, ax])
            ahead = d[r, ax] > 0
            line = np.where(ahead, c0[r, ax] + 1 + k, c0[r, ax] - k)  # the grid line crossed
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (line * self.CELL + self.origin[ax] - o[r, ax]) / d[r, ax]
            other = o[r, 1 - ax] + t * d[r, 1 - ax] - self.origin[1 - ax]
            beyond = np.where(ahead, line, line - 1)  # the cell entered, along this axis
            lo = np.floor((other - hair) / self.CELL)
            hi = np.floor((other + hair) / self.CELL)
            two = hi != lo
            r_out += [r, r[two]]
            x_out += [beyond, beyond[two]] if ax == 0 else [lo, hi[two]]
            y_out += [lo, hi[two]] if ax == 0 else [beyond, beyond[two]]
        for ax in range(2):  # a start within a hair of a line: the cell beyond it too
            hi = np.floor((g0[:, ax] + hair) / self.CELL)
            two = hi != x_out[0] if ax == 0 else hi != y_out[0]
            r_out.append(rays[two])
            x_out.append(hi[two] if ax == 0 else x_out[0][two])
            y_out.append(y_out[0][two] if ax == 0 else hi[two])
        rr = np.concatenate(r_out)
        ix = np.concatenate(x_out).astype(np.int64)
        iy = np.concatenate(y_out).astype(np.int64)
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        return rr[inside], ix[inside] * self.ny + iy[inside]

    @staticmethod
    def _gather(rays: np.ndarray, cells: np.ndarray, start: np.ndarray, items: np.ndarray):
        """(ray, item) for every item binned in each (ray, cell)."""
        count = start[cells + 1] - start[cells]
        r = np.repeat(rays, count)
        k = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
        return r, items[np.repeat(start[cells], count) + k]

    def cast(self, origins: np.ndarray, dirs: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the first surface along each unit ray (inf if none within ``max_range``) and its intensity."""
        scene = self.scene
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(dirs == 0.0, 1e-12, dirs)
            dz = dirs[:, 2]
            t_floor = np.where(dz < 0, (0.0 - origins[:, 2]) / dz, np.inf)
            t_ceil = np.where(dz > 0, (CEILING_Z - origins[:, 2]) / dz, np.inf)
        best = np.minimum(t_floor, t_ceil)
        inten = np.where(t_floor < t_ceil, I_FLOOR, I_CEIL).astype(np.int32)
        best[best > max_range] = np.inf
        o_axes, inv_axes = origins.T.copy(), inv.T.copy()  # per axis, contiguous: the pairs gather from them
        going = np.arange(len(origins))
        t0 = np.zeros(len(origins))
        for reach in self.REACHES:
            if not len(going):
                break
            t1 = np.minimum(np.minimum(best[going], reach), max_range)
            seg, cells = self._cells(origins[going], dirs[going], t0[going], t1)
            rays = going[seg]
            rb, bi = self._gather(rays, cells, self.box_start, self.box_items)
            bn, bf = self._slab(o_axes, inv_axes, rb, bi)
            ok = (bn <= bf) & (bn > 1e-6)
            _keep_nearest(best, inten, rb[ok], bn[ok], bi[ok], scene.bint)
            if len(scene.cyl):
                rc, ci = self._gather(rays, cells, self.cyl_start, self.cyl_items)
                rc, tc, key = _cylinder_hits(scene.cyl, origins, dirs, rc, ci)
                _keep_nearest(best, inten, rc, tc, key, np.repeat(scene.cint, 2))
            reached = best[going] <= t1 if reach < max_range else np.ones(len(going), bool)
            t0[going] = t1
            going = going[~reached & (t1 < max_range)]
        best[best > max_range] = np.inf
        return best, inten

    def _slab(
        self, o: np.ndarray, inv: np.ndarray, rays: np.ndarray, boxes: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Entry and exit distances of each (ray, box) pair (the slab method; per-axis (3, n) inputs)."""
        tn = tf = None
        for ax in range(3):
            oa, ia = o[ax][rays], inv[ax][rays]
            a = (self.box_lo[ax][boxes] - oa) * ia
            b = (self.box_hi[ax][boxes] - oa) * ia
            near, far = np.minimum(a, b), np.maximum(a, b)
            tn = near if tn is None else np.maximum(tn, near)
            tf = far if tf is None else np.minimum(tf, far)
        assert tn is not None and tf is not None
        return tn, tf


def _keep_nearest(best: np.ndarray, inten: np.ndarray, rays, t, key, value_of_key: np.ndarray) -> None:
    """Per ray, the nearest of these hits (ties: the lowest key), kept where nearer than ``best``."""
    if not len(rays):
        return
    nearest = np.full(len(best), np.inf)
    np.minimum.at(nearest, rays, t)
    tied = t == nearest[rays]
    lowest = np.full(len(best), np.iinfo(np.int64).max)
    np.minimum.at(lowest, rays[tied], key[tied])
    nearer = np.flatnonzero(nearest < best)
    best[nearer] = nearest[nearer]
    inten[nearer] = value_of_key[lowest[nearer]]


def _cylinder_hits(cyl, origins, dirs, rays, ci):
    """Hits of rays on vertical cylinders (side and top cap): (ray, distance, key = 2 * cylinder + (0 side, 1 cap))."""
    cx, cy, r, z0, z1 = (cyl[ci, j] for j in range(5))
    o, d = origins[rays], dirs[rays]
    ox, oy = o[:, 0] - cx, o[:, 1] - cy
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ox * d[:, 0] + oy * d[:, 1])
    cc = ox**2 + oy**2 - r * r
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
        zt = o[:, 2] + t * d[:, 2]
        side = (disc > 0) & (t > 1e-6) & (zt >= z0) & (zt <= z1)
        tc = (z1 - o[:, 2]) / d[:, 2]
        cap = (d[:, 2] < 0) & (tc > 1e-6)
        cap &= (ox + tc * d[:, 0]) ** 2 + (oy + tc * d[:, 1]) ** 2 <= r * r
    return (
        np.concatenate([rays[side], rays[cap]]),
        np.concatenate([t[side], tc[cap]]),
        np.concatenate([2 * ci[side], 2 * ci[cap] + 1]),
    )


def cast_rays(scene: Scene, origins: np.ndarray, dirs: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the first surface along each unit ray (inf if none within ``max_range``) and its intensity."""
    return RayCaster(scene).cast(origins, dirs, max_range)
