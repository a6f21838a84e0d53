"""Lidar odometry: KISS-ICP through its Python API, with the guards its C++ core needs.

KISS-ICP aborts the whole process (a C++ assertion) when every per-point timestamp of a scan is equal,
raises IndexError when there are fewer timestamps than points and silently misaligns when there are
more. ``Odometry.register`` checks each scan first, so what reaches KISS-ICP is always valid, and
counts every scan it had to skip or register without deskewing.

Deskewing is KISS-ICP's own constant-velocity model, computed here (``deskew``) and handed to
``register_frame`` with no timestamps: the same points to ~1e-15 m (tests/test_odometry.py checks
against KISS-ICP's preprocessor), at about 0.4 ms instead of 1.2 ms for a 14k-point scan on 2 cores,
because the per-point SE(3) exponential of one twist reduces to three short power series.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import atan2, factorial, sin, sqrt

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
        if times is not None:
            points = deskew(points, times, self._kiss.last_delta)
        # Crop, voxelize, ICP against the local map, update the map: inside KISS-ICP.
        frame, _source = self._kiss.register_frame(points, _NO_TIMES)
        self._last_stamp = scan.stamp_ns
        self.stats.registered += 1
        # KISS-ICP deskews to the end of the scan (the latest point), and last_pose is the pose then.
        pose_ns = scan.stamp_ns + (int(round(float(np.max(times)) * 1e9)) if times is not None else 0)
        return Registered(stamp_ns=pose_ns, pose=self._kiss.last_pose.copy(), points=frame,
                          deskewed=times is not None)


_NO_TIMES = np.array([])


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def se3_log(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The twist (v, w) with exp(v, w) = T (4x4 rigid), rotation angle below pi."""
    R, t = T[:3, :3], T[:3, 3]
    axis2 = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin(th) axis
    s = 0.5 * sqrt(float(axis2 @ axis2))
    c = 0.5 * (float(np.trace(R)) - 1.0)
    th = atan2(s, c)
    w = axis2 * (0.5 * (th / s if s > 1e-12 else 1.0 + th * th / 6.0))
    K = _skew(w)
    if th < 1e-2:  # the closed form cancels: its series
        t2 = th * th
        k2 = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    else:
        k2 = (1.0 - th * sin(th) / (4.0 * sin(0.5 * th) ** 2)) / (th * th)
    v = t - 0.5 * (K @ t) + k2 * (K @ (K @ t))  # V(w)^-1 t
    return v, w


def _series(z: np.ndarray, offset: int, terms: int) -> np.ndarray:
    """sum_k z^k / (2k + offset)!  for k < terms (Horner), z = -(u theta)^2."""
    acc = np.full_like(z, 1.0 / factorial(2 * (terms - 1) + offset))
    for k in range(terms - 2, -1, -1):
        acc *= z
        acc += 1.0 / factorial(2 * k + offset)
    return acc


def deskew(points: np.ndarray, times: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """KISS-ICP's motion compensation: each point moved by exp((s - 1) xi), where xi = log(delta) is the
    last scan-to-scan motion and s in [0, 1] the point's time normalised by the scan's min and max, so
    the scan is expressed at its latest point. ``points`` (N,3) float64, ``times`` (N,) with max > min.

    exp(u xi) p = p + A (w x p) + B w x (w x p) + u v + B (w x v) + C w x (w x v), with
    A = sin(u th)/th, B = (1 - cos(u th))/th^2, C = (u th - sin(u th))/th^3, th = |w|: evaluated as
    power series in (u th)^2, with as many terms as give 1e-18 at |u th| = th.
    """
    tmin, tmax = float(times.min()), float(times.max())
    u = times - tmin
    u *= 1.0 / (tmax - tmin)
    u -= 1.0
    v, w = se3_log(delta)
    q = float(w @ w)
    terms = 1
    while terms < 40 and q**terms / factorial(2 * terms + 1) > 1e-18:
        terms += 1
    y = u * u
    z = y * -q
    A = _series(z, 1, terms)
    A *= u
    B = _series(z, 2, terms)
    B *= y
    C = _series(z, 3, terms)
    C *= y
    C *= u
    K = _skew(w)
    K2 = K @ K
    pt = points.T  # (3, N): row-wise products broadcast cheaply
    out = K @ pt
    out *= A
    tmp = K2 @ pt
    tmp *= B
    out += tmp
    out += pt
    out += np.multiply.outer(v, u)
    out += np.multiply.outer(K @ v, B)
    out += np.multiply.outer(K2 @ v, C)
    return np.ascontiguousarray(out.T)
