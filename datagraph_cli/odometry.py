"""Lidar odometry: KISS-ICP through its Python API, with the guards its C++ core needs.

KISS-ICP aborts the whole process (a C++ assertion) when every per-point timestamp of a scan is equal,
raises IndexError when there are fewer timestamps than points and silently misaligns when there are
more. ``Odometry.register`` checks each scan first, so what reaches KISS-ICP is always valid, and
counts every scan it had to skip or register without deskewing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, Field

from .types import Scan

# Fewer points than this cannot be registered meaningfully (and a near-empty voxel map breaks ICP).
MIN_POINTS = 100


class OdometryConfig(BaseModel):
    """KISS-ICP settings. Defaults suit an indoor ground robot with a 16-64 beam lidar."""

    voxel_size: float = Field(0.3, gt=0, description="KISS-ICP map voxel size (m); cost grows ~1/voxel^2")
    max_range: float = Field(30.0, gt=0, description="points farther than this (m) are ignored")
    min_range: float = Field(0.4, ge=0, description="points nearer than this (m) are ignored (robot body)")
    deskew: bool = Field(True, description="motion-compensate scans with their per-point times")
    max_points_per_voxel: int = Field(20, gt=0)
    max_threads: int = Field(0, ge=0, description="0 = all cores (process-wide: the first instance's value counts)")

    def kiss_config(self):
        from kiss_icp.config import load_config

        cfg = load_config(None)
        cfg.data.max_range = self.max_range
        cfg.data.min_range = self.min_range
        cfg.data.deskew = self.deskew
        cfg.mapping.voxel_size = self.voxel_size
        cfg.mapping.max_points_per_voxel = self.max_points_per_voxel
        cfg.registration.max_num_threads = self.max_threads
        return cfg


@dataclass
class OdometryStats:
    registered: int = 0
    skipped_too_few_points: int = 0
    skipped_out_of_order: int = 0
    no_deskew_equal_times: int = 0
    no_deskew_time_count_mismatch: int = 0
    no_deskew_no_times: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class Registered:
    """A registered scan: its pose (4x4, odometry frame), the pose time, and the deskewed points in the
    sensor frame at that pose (so ``pose @ points`` puts them in the odometry frame)."""

    stamp_ns: int
    pose: np.ndarray
    points: np.ndarray
    deskewed: bool


@dataclass
class Odometry:
    config: OdometryConfig = field(default_factory=OdometryConfig)

    def __post_init__(self) -> None:
        from kiss_icp.kiss_icp import KissICP

        self._kiss = KissICP(config=self.config.kiss_config())
        self._last_stamp: int | None = None
        self.stats = OdometryStats()

    def _usable_times(self, scan: Scan) -> np.ndarray | None:
        """Per-point times KISS-ICP can take, or None (counted) when they would crash or mislead it."""
        times = scan.times
        if times is None or len(times) == 0:
            self.stats.no_deskew_no_times += 1
            return None
        if len(times) != len(scan.points):
            self.stats.no_deskew_time_count_mismatch += 1
            return None
        tmin, tmax = float(np.min(times)), float(np.max(times))
        if not np.isfinite(tmin) or not np.isfinite(tmax) or tmax - tmin < 1e-6:
            self.stats.no_deskew_equal_times += 1
            return None
        return times

    def register(self, scan: Scan) -> Registered | None:
        """Register one scan; None when the scan is skipped (too few points, out of time order)."""
        points = scan.points
        if points is None or len(points) < MIN_POINTS:
            self.stats.skipped_too_few_points += 1
            return None
        ranges = np.einsum("ij,ij->i", points, points)
        in_range = (ranges > self.config.min_range**2) & (ranges < self.config.max_range**2)
        if np.count_nonzero(in_range) < MIN_POINTS:
            self.stats.skipped_too_few_points += 1
            return None
        if self._last_stamp is not None and scan.stamp_ns <= self._last_stamp:
            self.stats.skipped_out_of_order += 1
            return None
        times = self._usable_times(scan) if self.config.deskew else None
        points = np.ascontiguousarray(points, dtype=np.float64)
        # Deskew, voxelize, ICP against the local map, update the map: all inside KISS-ICP.
        frame, _source = self._kiss.register_frame(points, times if times is not None else np.array([]))
        self._last_stamp = scan.stamp_ns
        self.stats.registered += 1
        # KISS-ICP deskews to the end of the scan (the latest point), and last_pose is the pose then.
        pose_ns = scan.stamp_ns + (int(round(float(np.max(times)) * 1e9)) if times is not None else 0)
        return Registered(stamp_ns=pose_ns, pose=self._kiss.last_pose.copy(), points=frame,
                          deskewed=times is not None)
