"""Odometry (KISS-ICP's C++ core driven directly, behind our scan guards) against KISS-ICP's own
``KissICP`` class on the sample log, and the KISS-ICP settings the store's provenance records."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datagraph_cli.logs import open_log
from datagraph_cli.odometry import Odometry, OdometryConfig
from datagraph_cli.types import Scan

SAMPLE = Path(__file__).resolve().parent.parent / "sample_logs" / "building.mcap"


@pytest.mark.parametrize("deskewed, max_range", [(True, 30.0), (True, 6.0), (False, 6.0)])
def test_odometry_matches_kiss_icp_with_its_own_deskew(deskewed, max_range):
    """Registering through Odometry (KISS-ICP's C++ core driven directly) gives KissICP's trajectory
    and its cropped, deskewed points."""
    from kiss_icp.kiss_icp import KissICP

    ours = Odometry(OdometryConfig(deskew=deskewed, max_range=max_range))
    cropped = 0
    theirs = KissICP(config=ours.config.kiss_config())
    with open_log(SAMPLE) as reader:
        for _, scan in zip(range(60), reader.scans(reader.select_topic(None))):
            reg = ours.register(scan)
            frame, _source = theirs.register_frame(scan.points.astype(np.float64), scan.times)
            assert reg is not None and reg.deskewed == deskewed
            assert np.abs(reg.pose - theirs.last_pose).max() < 1e-6
            assert reg.points.shape == frame.shape and np.abs(reg.points - frame).max() < 1e-6
            cropped += len(scan.points) - len(frame)
    assert np.linalg.norm(theirs.last_pose[:3, 3]) > 1.0  # the robot moved
    if max_range < 10:  # the sample building is within 10 m: only a short range crops, and that is compared
        assert cropped > 1000


def test_kiss_settings_are_kiss_icps_own_config():
    """The provenance's KISS-ICP settings (written without importing its config) are its KISSConfig."""
    from kiss_icp.config import load_config

    ours = OdometryConfig(voxel_size=0.5, max_range=20.0, min_range=1.0, deskew=False,
                          max_points_per_voxel=10, max_threads=1)
    ref = load_config(None)
    ref.data.max_range, ref.data.min_range, ref.data.deskew = 20.0, 1.0, False
    ref.mapping.voxel_size, ref.mapping.max_points_per_voxel = 0.5, 10
    ref.registration.max_num_threads = 1
    assert ours.kiss_settings() == ref.model_dump(exclude={"out_dir"})
    assert ours.kiss_config().model_dump() == ref.model_dump()


def test_odometry_matches_kiss_icp_on_real_hdl64_frames(shared_real):
    """Real KITTI HDL-64E frames (120k points, 80 m range): the same poses and frames as KissICP."""
    from kiss_icp.kiss_icp import KissICP

    ours = Odometry(OdometryConfig(max_range=60.0))
    theirs = KissICP(config=ours.config.kiss_config())
    files = sorted((shared_real / "kitti00" / "velodyne").glob("*.bin"))[:6]
    assert len(files) == 6
    for i, f in enumerate(files):
        pts = np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        # An HDL-64E spins once per scan: the azimuth gives each point's firing time.
        times = (np.pi - np.arctan2(pts[:, 1], pts[:, 0])) / (2 * np.pi) * 0.1
        reg = ours.register(Scan(stamp_ns=(i + 1) * 100_000_000, points=pts, times=times))
        frame, _source = theirs.register_frame(pts, times)
        assert reg is not None and reg.deskewed
        assert np.abs(reg.pose - theirs.last_pose).max() < 1e-6
        assert reg.points.shape == frame.shape and np.abs(reg.points - frame).max() < 1e-6
        assert len(frame) < len(pts)  # 60 m crops a KITTI frame
    assert np.linalg.norm(theirs.last_pose[:3, 3]) > 2.0, theirs.last_pose  # the car moved
