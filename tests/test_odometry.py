"""Odometry (KISS-ICP's C++ core driven directly, behind our scan guards) against KISS-ICP's own
``KissICP`` class, and our numpy deskew (KISS-ICP's constant-velocity motion compensation) against
KISS-ICP's preprocessor, on scans of the sample log and on real HDL-64E frames; and the KISS-ICP
settings the store's provenance records."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from kiss_icp.preprocess import Preprocessor

from datagraph_cli.build.odometry import NUMPY_DESKEW_FROM, Odometry, OdometryConfig, deskew, se3_log
from datagraph_cli.io.logs import open_log
from datagraph_cli.types import Scan

SAMPLE = Path(__file__).resolve().parent.parent / "sample_logs" / "building.mcap"


def _rot(w):
    th = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th == 0:
        return np.eye(3)
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


def _motions():
    rng = np.random.default_rng(3)
    out = [np.eye(4)]
    for mag in (1e-9, 1e-6, 1e-3, 0.02, 0.1, 0.5, 2.0):
        T = np.eye(4)
        T[:3, :3] = _rot(rng.normal(size=3) * mag)
        T[:3, 3] = rng.normal(size=3) * mag * 2
        out.append(T)
    return out


def _kiss_deskew(points, times, delta):
    pre = Preprocessor(max_range=1e12, min_range=0.0, deskew=True, max_num_threads=1)  # no range crop: deskew only
    return pre.preprocess(points, times, delta)


@pytest.fixture(scope="module")
def sample_scans():
    with open_log(SAMPLE) as reader:
        scans = reader.scans(reader.select_topic(None))
        return [s for _, s in zip(range(40), scans)][::13]


@pytest.mark.parametrize("k", range(len(_motions())))
def test_deskew_matches_kiss_icp_on_sample_scans(sample_scans, k):
    delta = _motions()[k]
    for scan in sample_scans:
        ours = deskew(scan.points, scan.times, delta)
        ref = _kiss_deskew(scan.points, scan.times, delta)
        assert ours.shape == ref.shape
        assert np.abs(ours - ref).max() < 1e-9
        if k > 1:  # a real motion moves the points: the comparison is not trivially equal inputs
            assert np.abs(ours - scan.points).max() > 1e-9


def test_deskew_matches_kiss_icp_on_real_frames(shared_real):
    files = sorted((shared_real / "kitti00" / "velodyne").glob("*.bin"))[:2]
    for f in files:
        pts = np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        # An HDL-64E spins once per scan: the azimuth gives each point's firing time.
        times = (np.pi - np.arctan2(pts[:, 1], pts[:, 0])) / (2 * np.pi) * 0.1
        for delta in _motions()[3:]:
            assert np.abs(deskew(pts, times, delta) - _kiss_deskew(pts, times, delta)).max() < 1e-9


def test_se3_log_inverts_the_exponential():
    for T in _motions():
        v, w = se3_log(T)
        assert np.allclose(_rot(w), T[:3, :3], atol=1e-12)
        # exp(v, w) translation: V(w) v
        th = np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        b = 2 * np.sin(th / 2) ** 2 / th**2 if th > 0 else 0.5
        c = (th - np.sin(th)) / th**3 if th > 1e-3 else 1 / 6 - th**2 / 120
        V = np.eye(3) + b * K + c * K @ K
        assert np.allclose(V @ v, T[:3, 3], atol=1e-12)


def _register_both(ours: Odometry, theirs, scan: Scan) -> np.ndarray:
    """Register ``scan`` through Odometry and KissICP; assert the same pose and the same cropped,
    deskewed points; return KissICP's frame."""
    reg = ours.register(scan)
    frame, _source = theirs.register_frame(scan.points.astype(np.float64), scan.times)
    assert reg is not None and reg.deskewed == ours.config.deskew
    assert np.abs(reg.pose - theirs.last_pose).max() < 1e-6
    assert reg.points.shape == frame.shape and np.abs(reg.points - frame).max() < 1e-6
    return frame


@pytest.mark.slow
@pytest.mark.parametrize("deskewed, max_range", [(True, 30.0), (True, 6.0), (False, 6.0)])
def test_odometry_matches_kiss_icp_with_its_own_deskew(deskewed, max_range):
    """Registering through Odometry (KISS-ICP's C++ core driven directly) gives KissICP's trajectory
    and its cropped, deskewed points."""
    from kiss_icp.kiss_icp import KissICP

    ours = Odometry(OdometryConfig(deskew=deskewed, max_range=max_range, redeskew_deg=0))
    cropped = 0
    theirs = KissICP(config=ours.config.kiss_config())
    with open_log(SAMPLE) as reader:
        for _, scan in zip(range(60), reader.scans(reader.select_topic(None))):
            assert len(scan.points) < NUMPY_DESKEW_FROM  # sparse: KISS-ICP's preprocessor deskews
            frame = _register_both(ours, theirs, scan)
            cropped += len(scan.points) - len(frame)
    assert np.linalg.norm(theirs.last_pose[:3, 3]) > 1.0  # the robot moved
    if max_range < 10:  # the sample building is within 10 m: only a short range crops, and that is compared
        assert cropped > 1000


def test_kiss_settings_are_kiss_icps_own_config():
    """The provenance's KISS-ICP settings (written without importing its config) are its KISSConfig."""
    from kiss_icp.config import load_config

    ours = OdometryConfig(
        voxel_size=0.5, max_range=20.0, min_range=1.0, deskew=False, max_points_per_voxel=10, max_threads=1
    )
    ref = load_config(None)
    ref.data.max_range, ref.data.min_range, ref.data.deskew = 20.0, 1.0, False
    ref.mapping.voxel_size, ref.mapping.max_points_per_voxel = 0.5, 10
    ref.registration.max_num_threads = 1
    assert ours.kiss_settings() == ref.model_dump(exclude={"out_dir"})
    assert ours.kiss_config().model_dump() == ref.model_dump()


@pytest.mark.slow
def test_odometry_matches_kiss_icp_on_real_hdl64_frames(shared_real):
    """Real KITTI HDL-64E frames (120k points, 80 m range; deskewed in numpy): the same poses and
    frames as KissICP with its own deskew."""
    from kiss_icp.kiss_icp import KissICP

    ours = Odometry(OdometryConfig(max_range=60.0, redeskew_deg=0))
    theirs = KissICP(config=ours.config.kiss_config())
    files = sorted((shared_real / "kitti00" / "velodyne").glob("*.bin"))[:6]
    assert len(files) == 6
    for i, f in enumerate(files):
        pts = np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        # An HDL-64E spins once per scan: the azimuth gives each point's firing time.
        times = (np.pi - np.arctan2(pts[:, 1], pts[:, 0])) / (2 * np.pi) * 0.1
        assert len(pts) >= NUMPY_DESKEW_FROM  # dense: our numpy deskew
        frame = _register_both(ours, theirs, Scan(stamp_ns=(i + 1) * 100_000_000, points=pts, times=times))
        assert len(frame) < len(pts)  # 60 m crops a KITTI frame
    assert np.linalg.norm(theirs.last_pose[:3, 3]) > 2.0, theirs.last_pose  # the car moved


def _heading_errors(log, gt_path, config: OdometryConfig) -> tuple[np.ndarray, Odometry]:
    """Each pose's heading error (deg) over the 2 s before it, against the ground truth."""
    from datagraph_cli.io.trajectory import interpolate_poses, read_tum, rotation_angle_deg

    odom = Odometry(config)
    stamps, poses = [], []
    with open_log(log) as reader:
        for scan in reader.scans():
            reg = odom.register(scan)
            assert reg is not None
            stamps.append(reg.stamp_ns)
            poses.append(reg.pose)
    gt_stamps, gt = read_tum(gt_path)
    kept = np.array(stamps) <= gt_stamps[-1]  # a pose at its sweep's end: the last is past the truth
    truth = interpolate_poses(gt_stamps, gt, np.array(stamps)[kept])
    poses = [p for p, k in zip(poses, kept) if k]
    lag = 10  # scans: 2 s at 5 Hz
    errors = [
        rotation_angle_deg(
            np.linalg.inv(np.linalg.inv(truth[k - lag]) @ truth[k]) @ np.linalg.inv(poses[k - lag]) @ poses[k]
        )
        for k in range(lag, len(poses))
    ]
    return np.array(errors), odom


@pytest.mark.slow  # two KISS-ICP runs over 460 simulated scans
def test_turns_on_the_spot_keep_their_heading_when_each_scan_is_deskewed_with_its_own_motion(tmp_path):
    """A sparse 5 Hz lidar (VLP-16-like, 150 columns) turning on the spot in the mixed building's rooms.
    KISS-ICP deskews each scan with the motion of the scan before, so where a turn starts or stops the
    scan is smeared by the turn's change; from its 75th second on this log the heading then swings
    7-17 deg within 2 s. Each scan deskewed again with its own motion stays within 6 deg throughout."""
    from datagraph_cli.sim.simulate import simulate_log

    sim = simulate_log(tmp_path / "turns.mcap", rooms=8, seed=1, layout="mixed", max_scans=460)
    once, _ = _heading_errors(sim.log_path, sim.gt_path, OdometryConfig(redeskew_deg=0))
    again, odom = _heading_errors(sim.log_path, sim.gt_path, OdometryConfig(redeskew_deg=1.0))
    assert np.count_nonzero(once > 6.0) >= 20  # the failure is there to be fixed
    assert np.count_nonzero(again > 6.0) <= 2, np.sort(again)[-5:]
    assert 0 < odom.stats.redeskewed < odom.stats.registered  # only where the motion changed


@pytest.mark.slow  # three KISS-ICP runs over 120 simulated scans
def test_no_second_deskew_after_dropped_scans(tmp_path, monkeypatch):
    """After a dropped scan the motion from the pose before spans two sweeps, not the scan's own: the
    scan keeps KISS-ICP's single pass. The same scans in full are deskewed again where the drive starts."""
    from datagraph_cli.sim.simulate import simulate_log

    sim = simulate_log(tmp_path / "drive.mcap", rooms=8, seed=1, layout="mixed", max_scans=120)

    def run(every: int) -> Odometry:
        odom = Odometry(OdometryConfig(redeskew_deg=1.0))
        with open_log(sim.log_path) as reader:
            for k, scan in enumerate(reader.scans()):
                if k % every == 0:
                    assert odom.register(scan) is not None
        return odom

    assert run(1).stats.redeskewed > 0
    assert run(2).stats.redeskewed == 0  # every other scan dropped
    # the test can fail: without the check, the two-sweep motions ask for a second deskew
    monkeypatch.setattr(Odometry, "_follows_on", lambda self, stamp_ns, sweep_s: True)
    assert run(2).stats.redeskewed > 0
