"""The simulator and the committed sample log: determinism, layout, ground truth, scene, and that KISS-ICP tracks it."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages

from datagraph_cli.errors import InputError
from datagraph_cli.io.trajectory import ate_rmse, interpolate_poses, read_tum
from datagraph_cli.sim.building import Scene, build_scene
from datagraph_cli.sim.drive import drive_path, plan_route
from datagraph_cli.sim.lidar import FRAME_ID, TOPIC
from datagraph_cli.sim.raycast import cast_rays
from datagraph_cli.sim.simulate import simulate_log

SAMPLE_LOG = Path(__file__).resolve().parent.parent / "sample_logs" / "building.mcap"
SAMPLE_GT = SAMPLE_LOG.with_name("building_gt.tum")
SAMPLE_SCENE = SAMPLE_LOG.with_name("building_scene.json")
VELODYNE_FIELDS = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("time", 18, 7)]
CLOUD = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "ring", "time"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
        "offsets": [0, 4, 8, 12, 16, 18],
        "itemsize": 22,
    }
)


def _raw_messages(path):
    with open(path, "rb") as fh:
        return [(ch.topic, msg.log_time, msg.data) for _, ch, msg in make_reader(fh).iter_messages()]


def _decoded(path):
    """(stamp_ns, points (N,3) f64, times (N,) f64, msg) per scan, decoded independently of datagraph."""
    out = []
    for m in read_ros2_messages(str(path), topics=[TOPIC]):
        msg = m.ros_msg
        cloud = np.frombuffer(msg.data, dtype=CLOUD)
        pts = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float64)
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        out.append((stamp, pts, cloud["time"].astype(np.float64), cloud, msg, m.log_time_ns))
    return out


@pytest.fixture(scope="module")
def sample():
    if not SAMPLE_LOG.is_file():
        pytest.fail(f"sample log missing: {SAMPLE_LOG} (regenerate it as sample_logs/README.md says)")
    return _decoded(SAMPLE_LOG)


def _register(pts, times, T0, T1, period=0.2):
    """Points of one sweep into the ground-truth frame, each with the pose interpolated to its fire time."""
    a = np.clip(times / period, 0.0, 1.0)
    dR = T0[:3, :3].T @ T1[:3, :3]
    angle = np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0))
    axis = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
    norm = np.linalg.norm(axis)
    axis = axis / norm if norm > 1e-12 else np.array([0.0, 0.0, 1.0])
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    th = (a * angle)[:, None, None]
    R = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)  # (N,3,3) partial rotations
    local = np.einsum("nij,nj->ni", R, pts)
    return local @ T0[:3, :3].T + T0[:3, 3] + a[:, None] * (T1[:3, 3] - T0[:3, 3])


# ------------------------------------------------------------------------------------------------
# the simulator


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    a = simulate_log(tmp_path / "a" / "x.mcap", rooms=6, seed=3, columns=60, max_scans=12)
    b = simulate_log(tmp_path / "b" / "x.mcap", rooms=6, seed=3, columns=60, max_scans=12)
    c = simulate_log(tmp_path / "c" / "x.mcap", rooms=6, seed=4, columns=60, max_scans=12)
    assert a.scans == b.scans == c.scans == 12
    ma, mb, mc = _raw_messages(a.log_path), _raw_messages(b.log_path), _raw_messages(c.log_path)
    assert ma == mb
    assert [m[2] for m in ma] != [m[2] for m in mc]
    assert a.gt_path.read_text() == b.gt_path.read_text()
    assert a.scene_path.read_text() == b.scene_path.read_text()


CLI = [sys.executable, "-m", "datagraph_cli", "simulate"]


def test_cli_writes_the_log_the_library_writes(tmp_path):
    """``datagraph simulate`` takes every simulate_log setting and writes the same three files."""
    opts = {"rooms": 7, "seed": 1, "laps": 2, "columns": 40, "rate": 10.0, "max_range": 50.0, "speed": 0.8}
    out = tmp_path / "cli" / "x.mcap"
    args = [f"--{k.replace('_', '-')}={v}" for k, v in opts.items()]
    proc = subprocess.run([*CLI, str(out), *args, "--max-scans", "5"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["scans"] == 5 and summary["rooms"] == 7 and summary["log_path"] == str(out)
    lib = dict(opts, rate_hz=opts.pop("rate"))
    ref = simulate_log(tmp_path / "lib" / "x.mcap", max_scans=5, **lib)
    for name in ("x.mcap", "x_gt.tum", "x_scene.json"):
        assert (out.parent / name).read_bytes() == (ref.log_path.parent / name).read_bytes(), name
    params = json.loads((out.parent / "x_scene.json").read_text())["parameters"]
    defaults = {"sensor": "vlp16", "designs": 0, "vibration_deg": 0.0, "azimuth_jitter_deg": 0.0, "dropout": 0.0}
    assert params == {
        **lib,
        "sensor_height": 0.6,
        "max_scans": 5,
        "layout": "offices",
        "range_noise": 0.015,
        **defaults,
    }


def test_cli_takes_the_realistic_testbed_options(tmp_path):
    """The sensor, vibration, jitter, noise, dropout, layout and look-alike rooms reach the library as given."""
    opts = {
        "rooms": 7,
        "seed": 3,
        "laps": 2,
        "layout": "ward",
        "designs": 2,
        "sensor": "os-32",
        "columns": 512,
        "vibration": 2.0,
        "azimuth_jitter": 0.05,
        "range_noise": 0.03,
        "dropout": 0.02,
    }
    out = tmp_path / "cli" / "x.mcap"
    args = [f"--{k.replace('_', '-')}={v}" for k, v in opts.items()]
    proc = subprocess.run([*CLI, str(out), *args, "--max-scans", "2", "-q"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # -q: no progress bar
    lib = dict(opts, vibration_deg=opts.pop("vibration"), azimuth_jitter_deg=opts.pop("azimuth_jitter"))
    ref = simulate_log(tmp_path / "lib" / "x.mcap", max_scans=2, **lib)
    for name in ("x.mcap", "x_gt.tum", "x_scene.json"):
        assert (out.parent / name).read_bytes() == (ref.log_path.parent / name).read_bytes(), name


@pytest.mark.parametrize(
    "args, message",
    [
        (["--rooms", "2"], "--rooms must be at least 6 (3 per side of the corridor), got 2"),
        (["--laps", "0"], "--laps must be at least 1, got 0"),
        (["--speed", "0"], "--speed must be above 0 m/s, got 0.0"),
        (["--max-range", "0.2"], "--max-range must be more than the lidar's minimum range (0.3 m), got 0.2"),
        (["--rate", "40"], "--rate must be 1-20 Hz (a spinning lidar turns at 5-20 Hz), got 40.0"),
        (["--columns", "10"], "--columns must be 30-4000 firings per revolution, got 10"),
        (["--sensor", "hdl64"], "--sensor must be one of vlp16, os-32, os-64, os-128, got 'hdl64'"),
        (
            ["--sensor", "os-64", "--columns", "600"],
            "--columns of an Ouster-like 64-beam sensor must be one of 512, 1024, 2048, got 600",
        ),
        (["--vibration", "-1"], "--vibration must be 0-10 degrees, got -1.0"),
        (["--dropout", "1.5"], "--dropout must be 0-0.9, got 1.5"),
        (["--designs", "-2"], "--designs must be 0 (every room its own) or more, got -2"),
    ],
)
def test_cli_refuses_a_setting_out_of_range_in_one_line(tmp_path, args, message):
    proc = subprocess.run([*CLI, str(tmp_path / "new" / "x.mcap"), *args], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"error: {message}" and proc.stdout == ""
    assert list(tmp_path.iterdir()) == []


def test_library_errors_name_the_parameter(tmp_path):
    with pytest.raises(InputError) as err:
        simulate_log(tmp_path / "x.mcap", rate_hz=0.5)
    assert str(err.value) == "`rate_hz` must be 1-20 Hz (a spinning lidar turns at 5-20 Hz), got 0.5"
    assert err.value.param == "rate_hz"
    with pytest.raises(InputError) as err:
        simulate_log(tmp_path / "x.mcap", rooms=5)
    assert str(err.value) == "`rooms` must be at least 6 (3 per side of the corridor), got 5"
    assert err.value.param == "rooms"
    assert list(tmp_path.iterdir()) == []


def test_cli_refuses_to_overwrite_a_log_without_force(tmp_path):
    """An existing file is left byte-identical (and nothing is written beside it) unless --force."""
    out = tmp_path / "mission.mcap"
    precious = b"\x89MCAP0\r\n a real recording, not to be lost"
    out.write_bytes(precious)
    proc = subprocess.run([*CLI, str(out), "--rooms", "6", "--max-scans", "3"], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == f"error: {out} already exists; pass --force to replace it or choose another file name"
    assert proc.stdout == ""
    assert out.read_bytes() == precious
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mission.mcap"]
    proc = subprocess.run(
        [*CLI, str(out), "--rooms", "6", "--max-scans", "3", "--force"], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    ref = simulate_log(tmp_path / "ref" / "mission.mcap", rooms=6, max_scans=3)
    assert out.read_bytes() == ref.log_path.read_bytes()


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full (a disk that is always full)")
def test_a_log_that_cannot_be_written_is_one_line_and_leaves_no_half_written_file(tmp_path):
    # Before: an OSError traceback, exit 1, and the log written before the ground truth failed left behind.
    proc = subprocess.run(
        [*CLI, "/dev/full", "--rooms", "6", "--max-scans", "3", "--force"], capture_output=True, text=True
    )
    assert (proc.returncode, proc.stdout) == (2, ""), proc.stderr
    said = [line for line in proc.stderr.splitlines() if not line.startswith("simulating ")]  # the progress bar
    assert said == ["error: cannot write the simulated log /dev/full: No space left on device"], proc.stderr
    (tmp_path / "x_gt.tum").symlink_to("/dev/full")  # the log is written, then its ground truth cannot be
    proc = subprocess.run(
        [*CLI, str(tmp_path / "x.mcap"), "--rooms", "6", "--max-scans", "3", "--force"], capture_output=True, text=True
    )
    said = [line for line in proc.stderr.splitlines() if not line.startswith("simulating ")]
    assert proc.returncode == 2 and len(said) == 1 and "No space left on device" in said[0], proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x_gt.tum"]  # the new log removed, the link left


def test_library_refuses_existing_files_without_force(tmp_path):
    out = tmp_path / "x.mcap"
    gt = tmp_path / "x_gt.tum"
    gt.write_text("0 0 0 0 0 0 0 1\n")  # the ground truth of an earlier run counts too
    with pytest.raises(InputError) as err:
        simulate_log(out, rooms=6, max_scans=2)
    assert str(err.value) == f"{gt} already exists; pass `force` to replace it or choose another file name"
    assert err.value.param == "force"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x_gt.tum"]
    res = simulate_log(out, rooms=6, max_scans=2, force=True)
    assert res.scans == 2 and gt.read_text() != "0 0 0 0 0 0 0 1\n"


@pytest.mark.parametrize("rooms,laps", [(6, 2), (8, 1), (30, 1)])
def test_the_robot_never_drives_into_anything(rooms, laps):
    scene, plan = build_scene(rooms, np.random.default_rng([7, 1]))
    drive = drive_path(plan_route(plan, laps))
    xy = np.stack([drive.x, drive.y], axis=1)[::10]  # every 0.1 s
    low = scene.bmin[:, 2] < 1.0  # anything the chassis could touch
    lo, hi = scene.bmin[low, :2] - 0.2, scene.bmax[low, :2] + 0.2
    touching = np.all((xy[:, None] > lo[None]) & (xy[:, None] < hi[None]), axis=2)
    assert not touching.any()
    c = scene.cyl
    assert (np.hypot(xy[:, None, 0] - c[None, :, 0], xy[:, None, 1] - c[None, :, 1]) > c[None, :, 2] + 0.2).all()
    assert np.abs(drive.v).max() <= 1.0 + 1e-9 and np.abs(drive.w).max() <= 0.6 + 1e-9
    # every visited room is entered at least 1.5 m past its door
    for room in plan.visited:
        r = scene.rooms[room]
        inside = (xy[:, 0] > r["world_min"][0]) & (xy[:, 0] < r["world_max"][0])
        inside &= (xy[:, 1] > r["world_min"][1] + 1.5) & (xy[:, 1] < r["world_max"][1] - 1.5)
        assert inside.any(), r["name"]


@pytest.mark.parametrize("rooms", [7, 8])
def test_the_building_is_closed_every_beam_returns(tmp_path, rooms):
    res = simulate_log(tmp_path / "x.mcap", rooms=rooms, seed=2, columns=90, max_scans=40)
    assert res.points == res.scans * 16 * 90


def test_ray_caster_against_known_geometry():
    scene = Scene()
    scene.box((4.0, -1.0, 0.0), (5.0, 1.0, 2.0))
    scene.tile = 1
    scene.box((-3.0, -1.0, 0.0), (-2.0, 1.0, 2.0))
    scene.cylinder(0.0, 6.0, 0.5, 0.0, 1.0, 140)
    scene.freeze()
    o = np.array([[0.0, 0.0, 1.0]] * 5)
    d = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0], [0, -1.0, 0]])
    r, inten = cast_rays(scene, o, d, max_range=100.0)
    assert r[0] == pytest.approx(4.0)  # box face
    assert r[1] == pytest.approx(2.0)  # the other tile
    assert r[2] == pytest.approx(5.5)  # cylinder side (z = 1.0 is its top edge)
    assert r[3] == pytest.approx(1.0)  # floor
    assert math.isinf(r[4])  # nothing there (no walls in this scene, ceiling not hit horizontally)
    assert inten[2] == 140
    r2, _ = cast_rays(scene, o[:1], d[:1], max_range=3.0)
    assert math.isinf(r2[0])  # beyond max range: no return


# ------------------------------------------------------------------------------------------------
# the committed sample log


def test_sample_log_size_and_figures():
    assert SAMPLE_LOG.stat().st_size < 14 * 1024 * 1024
    doc = json.loads(SAMPLE_SCENE.read_text())
    assert doc["summary"]["bytes"] == SAMPLE_LOG.stat().st_size


def test_sample_log_layout(sample):
    with open(SAMPLE_LOG, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert {ch.topic for ch in summary.channels.values()} == {TOPIC}
    assert all(ch.message_encoding == "cdr" for ch in summary.channels.values())
    assert {s.name for s in summary.schemas.values()} == {"sensor_msgs/msg/PointCloud2"}
    assert all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert 150 <= len(sample) <= 450
    prev = None
    for stamp, pts, times, cloud, msg, log_time in sample:
        assert msg.header.frame_id == FRAME_ID
        assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
            (n, o, d, 1) for n, o, d in VELODYNE_FIELDS
        ]
        assert msg.height == 1 and msg.is_dense and not msg.is_bigendian
        assert msg.point_step == 22 and msg.row_step == 22 * msg.width == len(msg.data)
        assert msg.width > 1500
        assert np.isfinite(pts).all()
        rng = np.linalg.norm(pts, axis=1)
        assert rng.min() >= 0.3 and rng.max() <= 100.0
        assert set(np.unique(cloud["ring"])) <= set(range(16)) and len(np.unique(cloud["ring"])) >= 14
        assert times.min() >= 0.0 and times.max() < 0.2  # seconds after the header stamp, one 5 Hz sweep
        assert times.max() > 0.15  # spread across the sweep, not all equal
        assert stamp + 0.2e9 <= log_time < stamp + 0.3e9  # recorded after the sweep ends
        assert prev is None or stamp > prev
        prev = stamp
        # ring <-> elevation is the VLP-16's: ring r at -15 + 2r degrees
        el = np.degrees(np.arcsin(pts[:, 2] / rng))
        assert np.abs(el - (-15.0 + 2.0 * cloud["ring"])).max() < 0.01


def test_sample_ground_truth_one_pose_per_scan(sample):
    stamps, poses = read_tum(SAMPLE_GT)
    assert stamps.tolist() == [s[0] for s in sample]
    assert np.allclose(poses[0], np.eye(4), atol=1e-8)  # in the first scan's frame
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() <= 1.0 * 0.2 + 1e-3  # top speed 1 m/s at 5 Hz
    length = steps.sum()
    assert 40.0 < length < 130.0


def test_sample_scene_objects_are_where_the_points_are(sample):
    """Register the scans with the ground truth: the person and cylinders are hit, the empty room has nothing in it."""
    doc = json.loads(SAMPLE_SCENE.read_text())
    objects = doc["objects"]
    labels = [o["label"] for o in objects]
    assert labels.count("person_lying") == 1
    assert 2 <= labels.count("gas_cylinder") <= 3
    for label in ("table", "chair", "shelf", "door_frame"):
        assert label in labels
    empty = [r for r in doc["rooms"] if r["empty"] and r["visited"]]
    assert empty and not [o for o in objects if o["room"] == empty[0]["index"] and o["label"] != "door"]
    assert doc["ceiling_z"]["world"] - doc["floor_z"]["world"] == pytest.approx(2.8)

    _, gt = read_tum(SAMPLE_GT)
    cloud = np.concatenate(
        [_register(pts, times, gt[k], gt[k + 1]) for k, (_, pts, times, *_) in enumerate(sample[:-1]) if k % 2 == 0]
    )
    T_wf = np.array(doc["frames"]["T_world_first_scan"])
    world = cloud @ T_wf[:3, :3].T + T_wf[:3, 3]  # points in the building frame

    def mask(lo, hi):
        return np.all((world >= np.asarray(lo)) & (world <= np.asarray(hi)), axis=1)

    def inside(lo, hi):
        return int(mask(lo, hi).sum())

    for obj in objects:
        if obj["label"] in ("person_lying", "gas_cylinder"):
            c, s = np.array(obj["world_center"]), np.array(obj["world_size"])
            assert inside(c - s / 2 - 0.05, c + s / 2 + 0.05) > 200, obj  # a few hundred hits at least
            # the first-scan-frame centre is the world centre moved into that frame
            assert np.allclose(np.linalg.inv(T_wf) @ [*c, 1.0], [*obj["center"], 1.0], atol=1e-3)
    room = empty[0]
    lo = np.array(room["world_min"]) + [0.25, 0.25, 0.15]
    hi = np.array(room["world_max"]) - [0.25, 0.25, 0.15]
    # nothing between floor, walls and ceiling but the open door leaf
    (leaf,) = [o for o in objects if o["room"] == room["index"] and o["label"] == "door"]
    c, sz = np.array(leaf["world_center"]), np.array(leaf["world_size"])
    stray = mask(lo, hi) & ~mask(c - sz / 2 - 0.1, c + sz / 2 + 0.1)
    assert int(stray.sum()) == 0
    assert (
        inside(np.array(room["world_min"]) - [0, 0, 0.1], np.array(room["world_max"]) + [0, 0, 0.1]) > 1000
    )  # but walls seen


# ------------------------------------------------------------------------------------------------
# KISS-ICP on the sample log

# ATE bounds with these settings (voxel 0.3 m, max_range 30 m, min_range 0.4 m; poses compared at
# the end of each sweep, the instant KISS-ICP reports): about twice what KISS-ICP reaches on this
# log and on other seeds of the generator, so platform differences pass, while a lost track
# (ATE > 1 m) or a scan locked onto the beam pattern (path far too short) fails. Deskewing halves
# the error, hence the tighter bound with it.
ATE_BOUND = {True: 0.2, False: 0.3}


@pytest.mark.slow
@pytest.mark.parametrize("deskew", [True, False], ids=["deskew", "no-deskew"])
def test_kiss_icp_tracks_the_sample_log(sample, deskew):
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    cfg = load_config(None)
    cfg.data.max_range = 30.0
    cfg.data.min_range = 0.4
    cfg.data.deskew = deskew
    cfg.mapping.voxel_size = 0.3
    odom = KissICP(config=cfg)
    poses, ends = [], []
    for stamp, pts, times, *_ in sample:
        odom.register_frame(pts, times if deskew else np.array([]))
        poses.append(odom.last_pose.copy())
        ends.append(stamp + int(round(times.max() * 1e9)))  # KISS-ICP's pose is the sweep's end
    poses = np.array(poses)
    gt_stamps, gt = read_tum(SAMPLE_GT)
    gt_end = interpolate_poses(gt_stamps, gt, ends)
    ate = ate_rmse(poses, gt_end)
    assert ate < ATE_BOUND[deskew], f"ATE {ate:.3f} m"
    # really tracking: the estimated path is about as long as the true one (a lock-on reports ~0 motion)
    est_len = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    gt_len = np.linalg.norm(np.diff(gt_end[:, :3, 3], axis=0), axis=1).sum()
    assert 0.95 * gt_len < est_len < 1.25 * gt_len
    assert np.linalg.norm(poses[-1, :3, 3] - gt_end[-1, :3, 3]) < 0.5  # back at the start, little drift
