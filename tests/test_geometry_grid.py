"""The floor-plan grid operations against their plain definitions: the disc operations written in
``geometry.grid`` against scipy's dilation by a disc structure and a brute-force distance, the
floor's distinct-cell count against ``np.unique``."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from datagraph_cli.geometry.floor import _distinct_cells
from datagraph_cli.geometry.grid import CELL, close, column_distance, disk_dilate, erode, sq_distance


def _disc(radius_cells: float) -> np.ndarray:
    r = int(np.floor(radius_cells))
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    return x * x + y * y <= radius_cells * radius_cells


def _masks():
    rng = np.random.default_rng(3)
    for shape in [(1, 1), (1, 9), (9, 1), (6, 6), (41, 57), (23, 140)]:
        for density in (0.0, 0.02, 0.3, 0.95, 1.0):
            yield rng.random(shape) < density


# The radii measure uses, as it computes them (0.6 / 0.05 is just under 12 cells), and a few others.
RADII = [0.0, 0.5, 1.0, 1.5, 0.2 / CELL, 0.3 / CELL, 0.55 / CELL, 0.6 / CELL, 0.65 / CELL, 7.3]


@pytest.mark.parametrize("radius", RADII)
def test_disk_dilate_and_erode_are_scipys_with_a_disc(radius):
    disc = _disc(radius)
    for mask in _masks():
        assert np.array_equal(disk_dilate(mask, radius), ndimage.binary_dilation(mask, disc))
        # Erosion: only the grid's own False cells erode (beyond the border counts as True).
        assert np.array_equal(erode(mask, radius), ndimage.binary_erosion(mask, disc, border_value=1))


@pytest.mark.parametrize("radius_m", [0.2, 0.6])
def test_close_fills_gaps_and_keeps_the_mask(radius_m):
    disc = _disc(radius_m / CELL)
    for mask in _masks():
        grown = ndimage.binary_dilation(mask, disc)
        want = ndimage.binary_erosion(grown, disc, border_value=1) | mask
        assert np.array_equal(close(mask, radius_m), want)


def _brute_sq_distance(mask: np.ndarray, r: int) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    gy, gx = np.mgrid[: mask.shape[0], : mask.shape[1]]
    out = np.full(mask.shape, np.inf)
    for y, x in zip(ys, xs):
        dy, dx = np.abs(gy - y), np.abs(gx - x)
        d2 = np.where((dy <= r) & (dx <= r), dy * dy + dx * dx, np.inf)
        out = np.minimum(out, d2)
    return out


@pytest.mark.parametrize("shape, density, r", [((40, 55), 0.02, 6), ((23, 31), 0.01, 40), ((9, 140), 0.03, 110)])
def test_sq_distance_is_the_exact_squared_distance_within_reach(shape, density, r):
    # Exact where the nearest cell is within r cells along both axes (the envelope's reach), +inf
    # where no cell is; the r = 110 case takes the wide-integer path (2 r^2 + r^2 beyond int16).
    rng = np.random.default_rng(r)
    mask = rng.random(shape) < density
    mask[rng.integers(shape[0]), rng.integers(shape[1])] = True
    got, want = sq_distance(mask, r + 0.5), _brute_sq_distance(mask, r)
    assert got.dtype == np.float64
    finite = np.isfinite(want)
    assert np.array_equal(got[finite], want[finite])
    assert np.all(got[~finite] > r * r)  # beyond reach: nothing nearer than r cells


def test_column_distance_tall_grid_takes_the_wide_integers():
    mask = np.zeros((17_000, 3), dtype=bool)  # 2 h + cap beyond int16
    mask[[5, 16_990], 0] = True
    mask[8_000, 1] = True
    d = column_distance(mask, 40)
    assert d[0, 0] == 5 and d[16_999, 0] == 9 and d[8_000 + 37, 1] == 37
    assert d[100, 0] == 95 and d[:, 2].min() > 40  # an empty column: beyond the cap everywhere


def test_distinct_cells_counts_unique_rows():
    rng = np.random.default_rng(5)
    for n in (0, 1, 7, 500):
        ij = rng.integers(-40, 40, size=(n, 2))
        assert _distinct_cells(ij) == len(np.unique(ij, axis=0))


def test_the_outlier_box_sum_is_scipys_correlation():
    from datagraph_cli.geometry.cloud import _box3

    grid = np.random.default_rng(3).integers(0, 5, (7, 8, 9)).astype(np.int32)
    for axis in range(3):
        want = ndimage.correlate1d(grid, np.ones(3, dtype=np.int32), axis=axis, mode="constant")
        assert np.array_equal(_box3(grid, axis), want)


def test_the_build_half_does_not_load_scipy():
    import subprocess
    import sys

    code = "import sys, datagraph_cli.build.pipeline; print('scipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
