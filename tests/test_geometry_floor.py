"""The one floor/ceiling estimator (``geometry.floor``): its rules at their bounds, and the analyst,
the renderer and the segmenter reading the same floor from the same points."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import FLOOR, PATH, box, lidar_cloud, obox, room, surface_cloud

from datagraph_cli.build.places import FreeSpaceMap
from datagraph_cli.geometry.cloud import remove_outliers
from datagraph_cli.geometry.floor import FLOOR_BAND, estimate_floor, floor_or_lowest
from datagraph_cli.geometry.measure import measure
from datagraph_cli.render.style import FLOOR_GREY
from datagraph_cli.render.views import heights_above_floor, render_node_views, top_view_pixel


def pitched(p: np.ndarray, degrees: float) -> np.ndarray:
    """The cloud turned about y (odometry drift tilts a whole snapshot)."""
    a = np.deg2rad(degrees)
    return p @ np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]).T


@pytest.mark.parametrize("height, ceiling", [(1.55, False), (1.65, True), (2.6, True)])
def test_a_ceiling_is_at_least_1_6_m_above_the_floor(height, ceiling):
    # A wide surface lower than that is furniture (a table top, a counter), not a ceiling.
    m = measure(lidar_cloud(room(height=height), PATH, beams=32, fov=45.0, seed=2), position=(0, 0, 0))
    assert m.floor_z == pytest.approx(FLOOR, abs=0.02)
    if ceiling:
        assert m.room_height == pytest.approx(height, abs=0.02)
    else:
        assert m.room_height is None and m.ceiling_z is None


@pytest.mark.parametrize("wall_height, ceiling", [(2.25, True), (4.0, False)])
def test_a_ceiling_has_almost_nothing_above_it(wall_height, ceiling):
    # A canopy 2.2 m up over half of a roofless room: the ceiling only if the walls end near it.
    walls = room(height=wall_height)
    prims = [walls[0], *walls[2:], box(-3, -2.5, FLOOR + 2.2, 0.5, 2.5, FLOOR + 2.25)]
    m = measure(lidar_cloud(prims, PATH, beams=32, fov=45.0, seed=2), position=(0, 0, 0))
    assert m.room_height == (pytest.approx(2.2, abs=0.02) if ceiling else None)


@pytest.mark.parametrize("degrees, followed", [(3.5, True), (4.5, False)])
def test_a_tilted_floor_is_followed_up_to_4_degrees(degrees, followed):
    # Odometry tilts a floor by a degree or two; steeper than 4 degrees the plane is refused (a ramp)
    # and the floor is flat at its surface's median.
    m = measure(pitched(surface_cloud(room(), seed=5), degrees), position=(0, 0, 0))
    if followed:
        assert m.floor_tilt_deg == pytest.approx(degrees, abs=0.4)
        assert m.floor_z == pytest.approx(FLOOR, abs=0.02)
    else:
        assert m.floor_tilt_deg == 0.0


def test_without_a_wide_surface_there_is_no_floor_and_heights_start_at_the_lowest_points():
    wall = surface_cloud([box(-1.2, 0, FLOOR, 1.2, 0.1, FLOOR + 1.9)], seed=1)  # a wall alone: no floor
    assert estimate_floor(remove_outliers(wall)) is None
    assert measure(wall).floor_z is None
    drawn = floor_or_lowest(wall)
    assert drawn.z == pytest.approx(np.percentile(wall[:, 2], 2))
    assert drawn.room_height is None
    assert floor_or_lowest(np.zeros((0, 3))).z == 0.0


def test_the_views_use_the_floor_the_summary_states():
    # A tilted, furnished room seen from off its centre: the renderer's floor and ceiling at the node
    # are the analyst's, to the millimetre the summary prints.
    p = pitched(lidar_cloud(room() + [obox(1.4, -1.35, 1.75, 0.45, FLOOR, FLOOR + 0.3)], PATH, beams=32, fov=45.0), 2.0)
    position = (1.0, 0.5, 0.0)
    m = measure(p, position)
    h, floor_z, ceiling_z = heights_above_floor(p, position)
    assert round(floor_z, 3) == m.floor_z
    assert ceiling_z is not None and m.room_height is not None
    assert round(ceiling_z - floor_z, 3) == pytest.approx(m.room_height, abs=1e-3)
    body = (np.abs(p[:, 0] - 1.4) < 0.8) & (np.abs(p[:, 1] + 1.35) < 0.15) & (h < 2.0)  # not the ceiling
    assert np.percentile(h[body], 95) == pytest.approx(0.30, abs=0.03)


def test_what_is_drawn_as_floor_is_below_the_floor_band():
    # A 4 cm mat is drawn as floor (grey) and not measured as an object; a 15 cm step is both.
    mat, step = box(-2.0, -1.8, FLOOR, -1.0, -1.0, FLOOR + 0.04), box(1.0, -1.8, FLOOR, 2.0, -1.0, FLOOR + 0.15)
    assert 0.04 < FLOOR_BAND < 0.15
    p = lidar_cloud(room() + [mat, step], PATH, beams=32, fov=45.0, seed=3)
    top = dict(render_node_views(p, (0, 0, 0), (0, 0, 0, 1)))["top"]
    pixels = np.asarray(top)

    def grey_share(x, y):
        """Of the drawn pixels within 0.3 m of (x, y), the share drawn as floor."""
        (u0, v0), (u1, v1) = top_view_pixel(top, (x - 0.3, y + 0.3)), top_view_pixel(top, (x + 0.3, y - 0.3))
        patch = pixels[int(v0) : int(v1), int(u0) : int(u1)].reshape(-1, 3)
        drawn = patch[(patch != 255).any(axis=1)]
        return float((drawn == FLOOR_GREY).all(axis=1).mean())

    assert grey_share(-1.5, -1.4) > 0.95
    assert grey_share(1.5, -1.4) < 0.05
    objects = measure(p, (0, 0, 0)).objects
    assert len(objects) == 1 and objects[0].centre[0] == pytest.approx(1.5, abs=0.1)
    assert objects[0].height == pytest.approx(0.15, abs=0.02)


@pytest.mark.parametrize("tilt", [0.0, 1.0])
def test_the_segmenter_reads_the_sensor_height_from_the_same_floor(tilt):
    # The free-space map's sensor height (obstacles are 0.2 m to robot height above the floor it
    # implies) is the analyst's floor under the sensor, also in a frame tilted by odometry: each beam
    # then meets the floor on a tilted ring, and the densest height of those rings is not the floor's.
    sensor = 0.6
    prims = [
        box(-6, -6, -sensor - 0.1, 6, 6, -sensor),
        box(-6, -6, -sensor, -5.9, 6, 2.0),
        box(5.9, -6, -sensor, 6, 6, 2.0),
        box(2.0, -1.0, -sensor, 2.6, -0.4, -sensor + 0.9),  # a crate in view
    ]
    scans = [
        pitched(lidar_cloud(prims, [(0.0, 0.0)], beams=16, fov=15.0, seed=k, n_outliers=0), tilt) for k in range(3)
    ]
    fm = FreeSpaceMap(cell=0.1, robot_height=1.2)
    for scan in scans:
        fm.add_scan(scan, np.zeros(3))
    height = fm.sensor_height()
    assert height == pytest.approx(sensor, abs=0.01)
    assert -measure(scans[0], position=(0, 0, 0)).floor_z == pytest.approx(height, abs=0.01)
