"""The simulator's realistic testbed: the grid ray caster against brute force, Ouster-like sensors in
their driver's layout, platform vibration, look-alike rooms and the ward layout."""

from __future__ import annotations

import numpy as np
import pytest

from datagraph_cli import simulate_log
from datagraph_cli.io.logs import open_log
from datagraph_cli.sim.building import CEILING_Z, I_CEIL, I_FLOOR, Scene, build_scene, room_geometry
from datagraph_cli.sim.drive import SensorMotion, drive_path, plan_route
from datagraph_cli.sim.raycast import RayCaster


def _brute_force(scene: Scene, o: np.ndarray, d: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Every ray against every box and cylinder: the reference the grid must reproduce exactly."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(d == 0.0, 1e-12, d)
        t_floor = np.where(d[:, 2] < 0, (0.0 - o[:, 2]) / d[:, 2], np.inf)
        t_ceil = np.where(d[:, 2] > 0, (CEILING_Z - o[:, 2]) / d[:, 2], np.inf)
    best = np.minimum(t_floor, t_ceil)
    inten = np.where(t_floor < t_ceil, I_FLOOR, I_CEIL)
    for k in range(len(scene.bmin)):
        a = (scene.bmin[k] - o) * inv
        b = (scene.bmax[k] - o) * inv
        tn, tf = np.minimum(a, b).max(axis=1), np.maximum(a, b).min(axis=1)
        hit = (tn <= tf) & (tn > 1e-6) & (tn < best)
        best, inten = np.where(hit, tn, best), np.where(hit, scene.bint[k], inten)
    for k, (cx, cy, r, z0, z1) in enumerate(scene.cyl):
        ox, oy = o[:, 0] - cx, o[:, 1] - cy
        a2 = d[:, 0] ** 2 + d[:, 1] ** 2
        b2 = 2 * (ox * d[:, 0] + oy * d[:, 1])
        disc = b2 * b2 - 4 * a2 * (ox**2 + oy**2 - r * r)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-b2 - np.sqrt(disc)) / (2 * a2)
            zt = o[:, 2] + t * d[:, 2]
            hit = (disc > 0) & (t > 1e-6) & (zt >= z0) & (zt <= z1) & (t < best)
            best, inten = np.where(hit, t, best), np.where(hit, scene.cint[k], inten)
            tc = (z1 - o[:, 2]) / d[:, 2]
            hit = (d[:, 2] < 0) & (tc > 1e-6) & (tc < best)
            hit &= (ox + tc * d[:, 0]) ** 2 + (oy + tc * d[:, 1]) ** 2 <= r * r
            best, inten = np.where(hit, tc, best), np.where(hit, scene.cint[k], inten)
    best[best > max_range] = np.inf
    return best, inten


@pytest.mark.parametrize("layout", ["offices", "mixed"])
def test_the_grid_caster_finds_exactly_what_brute_force_finds(layout):
    """Rays from all over a building, in every direction (grid corners and lines included): the same
    distance and intensity as testing every surface, to the last bit."""
    scene, _ = build_scene(10, np.random.default_rng([3, 1]), layout)
    caster = RayCaster(scene)
    rng = np.random.default_rng(5)
    n = 6000
    lo, hi = scene.bmin.min(axis=0), scene.bmax.max(axis=0)
    o = rng.uniform(lo + [0.5, 0.5, 0.1], hi - [0.5, 0.5, 0.3], size=(n, 3))
    o[:200, :2] = np.round(o[:200, :2])  # on grid lines and corners
    d = rng.normal(size=(n, 3))
    d[:300, 2] = 0.0  # horizontal
    d[300:400, 1] = 0.0  # along a grid axis
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for max_range in (100.0, 7.0):
        got = caster.cast(o, d, max_range)
        want = _brute_force(scene, o, d, max_range)
        assert np.array_equal(got[0], want[0])
        finite = np.isfinite(want[0])
        assert np.array_equal(got[1][finite], want[1][finite])


def _ouster_log(tmp_path, **opts):
    args = {"rooms": 6, "seed": 2, "sensor": "os-32", "columns": 512, "max_scans": 3} | opts
    return simulate_log(tmp_path / "os.mcap", **args)


def test_an_ouster_like_sensor_writes_its_drivers_organised_48_byte_cloud(tmp_path):
    res = _ouster_log(tmp_path, max_range=6.0)
    log = open_log(res.log_path)
    assert [t.name for t in log.pointcloud_topics()] == ["/ouster/points"]
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(res.log_path, "rb") as fh:
        msgs = [m for _, _, _, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    m = msgs[0]
    assert (m.height, m.width, m.point_step, m.row_step, m.is_dense) == (32, 512, 48, 48 * 512, False)
    fields = {f.name: (f.offset, f.datatype) for f in m.fields}
    assert fields == {
        "x": (0, 7),
        "y": (4, 7),
        "z": (8, 7),
        "intensity": (16, 7),
        "t": (20, 6),
        "reflectivity": (24, 4),
        "ring": (26, 4),
        "ambient": (28, 4),
        "range": (32, 6),
    }
    raw = np.frombuffer(bytes(m.data), dtype=np.uint8).reshape(32, 512, 48)
    t = raw[:, :, 20:24].copy().view("<u4")[..., 0]
    rng_mm = raw[:, :, 32:36].copy().view("<u4")[..., 0]
    xyz = raw[:, :, 0:12].copy().view("<f4")
    assert (t == t[0]).all() and (np.diff(t[0].astype(np.int64)) > 0).all()  # one time per column, rising
    assert t[0, -1] == round(511 / 512 * 1e8)  # ns into the 10 Hz frame
    none = rng_mm == 0
    assert 0.01 < none.mean() < 0.9  # a 6 m range leaves no-returns, and they are zero points
    assert (xyz[none] == 0).all() and (np.abs(xyz[~none]).sum(axis=1) > 0).all()
    rng_m = np.linalg.norm(xyz[~none].astype(np.float64), axis=1)
    assert np.allclose(rng_m, rng_mm[~none] / 1000.0, atol=2e-3)
    # the log reader drops the zero points and reads the per-point times
    scan = next(iter(log.scans()))
    assert len(scan.points) == int((~none).sum())
    assert scan.times.min() == 0.0 and 0.099 < scan.times.max() < 0.1


def test_returns_are_lost_at_the_dropout_rate(tmp_path):
    full = _ouster_log(tmp_path / "a")
    lossy = _ouster_log(tmp_path / "b", dropout=0.3)
    assert lossy.points == pytest.approx(0.7 * full.points, rel=0.02)


def test_platform_vibration_shakes_pitch_and_roll_by_degrees_at_several_hz():
    scene, plan = build_scene(6, np.random.default_rng([1, 1]))
    drive = drive_path(plan_route(plan, 1))
    t = np.arange(5.0, 25.0, 0.002)  # moving
    calm = SensorMotion(drive, 0.6, np.random.default_rng(2), 1.0, 0.6)
    shaky = SensorMotion(drive, 0.6, np.random.default_rng(2), 1.0, 0.6, 2.0, np.random.default_rng(3))
    p0, y0, pitch0, roll0 = calm.at(t)
    p1, y1, pitch1, roll1 = shaky.at(t)
    assert np.array_equal(p0, p1) and np.array_equal(y0, y1)  # position and heading: the drive's
    for calm_a, shaky_a in ((pitch0, pitch1), (roll0, roll1)):
        extra = np.degrees(shaky_a - calm_a)
        assert 0.8 < np.abs(extra).max() <= 2.0 + 1e-9  # a few degrees, never beyond the amplitude
        spectrum = np.abs(np.fft.rfft(extra - extra.mean()))
        peak_hz = np.fft.rfftfreq(len(extra), 0.002)[np.argmax(spectrum)]
        assert 3.0 <= peak_hz <= 9.0
    assert np.degrees(np.abs(pitch0 - pitch0.mean()).max()) < 0.5  # without it: the chassis' quarter degree


def test_rooms_of_one_design_look_alike_and_without_designs_they_differ():
    def contents(scene, plan, room):
        side, x0, _, yn, _ = room_geometry(room, plan.n_side)
        return sorted(
            (o.label, round(o.center[0] - x0, 3), round(o.center[1] - yn, 3))
            for o in scene.objects
            if o.room == room and o.label != "door"
        )

    scene, plan = build_scene(20, np.random.default_rng([4, 1]), designs=3)
    plain, plain_plan = build_scene(20, np.random.default_rng([4, 1]))
    # north rooms 2, 5, 8: one design, not entered, not empty
    twins = [r for r in (2, 5, 8) if r not in plan.empty_rooms | plan.visited]
    assert len(twins) >= 2
    assert all(contents(scene, plan, r) == contents(scene, plan, twins[0]) for r in twins)
    assert contents(scene, plan, 3) != contents(scene, plan, twins[0])  # another design
    assert contents(plain, plain_plan, twins[0]) != contents(plain, plain_plan, twins[1])


def test_the_ward_layout_is_a_floor_of_wards():
    scene, plan = build_scene(13, np.random.default_rng([1, 1]), layout="ward")
    kinds = [r["kind"] for r in scene.rooms]
    full = [k for i, k in enumerate(kinds) if i not in plan.empty_rooms and i != plan.cylinder_room]
    assert set(full) == {"ward"} and kinds[plan.cylinder_room] == "storage"
    labels = {o.label for o in scene.objects}
    assert {"bed", "person_lying", "gas_cylinder"} <= labels
