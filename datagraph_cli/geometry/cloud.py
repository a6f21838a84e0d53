"""Cleaning a point cloud before it is measured: finite points only, isolated outliers dropped.

A stray return (a reflection, dust, a mixed pixel) is a point with almost no neighbours; surfaces and
objects are sampled densely at the node voxel (5 cm). Counting rules (histogram peaks, grid cells)
would count a stray return like a real point, so they run on the cleaned cloud.
"""

from __future__ import annotations

import numpy as np

OUTLIER_VOXEL = 0.15  # m: a point's neighbourhood is its voxel of this size and the 26 around it
MIN_NEIGHBOURS = 3  # points in that neighbourhood (the point itself included) for a point to stay


def finite_points(points: np.ndarray) -> np.ndarray:
    """(N,3) float64 rows of ``points`` that are finite in x, y and z (``points`` itself if all are)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(p).all(axis=1)
    return p if finite.all() else p[finite]  # usually they all are: no copy then


def remove_outliers(p: np.ndarray, voxel: float = OUTLIER_VOXEL, min_neighbours: int = MIN_NEIGHBOURS) -> np.ndarray:
    """Drop points with fewer than ``min_neighbours`` points in their 3x3x3 voxel neighbourhood."""
    if len(p) == 0:
        return p
    v = np.floor(p / voxel).astype(np.int64)
    v -= v.min(axis=0) - 1
    dims = v.max(axis=0) + 2  # a free voxel layer on every side
    key = (v[:, 0] * dims[1] + v[:, 1]) * dims[2] + v[:, 2]
    if int(np.prod(dims)) <= 16_000_000:  # a node snapshot: a dense grid, box-summed axis by axis
        grid = np.bincount(key, minlength=int(np.prod(dims))).astype(np.int32).reshape(tuple(int(d) for d in dims))
        for axis in range(3):  # each voxel plus its two neighbours along the axis
            grid = _box3(grid, axis)
        return p[grid.ravel()[key] >= min_neighbours]
    uniq, counts = np.unique(key, return_counts=True)  # a huge extent: sparse look-ups
    total = np.zeros(len(p), dtype=np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                k = key + (dx * dims[1] + dy) * dims[2] + dz
                i = np.searchsorted(uniq, k)
                i = np.clip(i, 0, len(uniq) - 1)
                total += np.where(uniq[i] == k, counts[i], 0)
    return p[total >= min_neighbours]


def _box3(grid: np.ndarray, axis: int) -> np.ndarray:
    """Each cell plus its two neighbours along ``axis``, cells beyond the border counting 0.

    Plain numpy rather than scipy.ndimage.correlate1d: the build's segmenter cleans clouds with this
    module, and importing scipy.ndimage would be a large share of a short build's start.
    """
    out = grid.copy()
    lo = [slice(None)] * grid.ndim
    hi = [slice(None)] * grid.ndim
    lo[axis], hi[axis] = slice(None, -1), slice(1, None)
    out[tuple(lo)] += grid[tuple(hi)]
    out[tuple(hi)] += grid[tuple(lo)]
    return out
