"""Lidar odometry: KISS-ICP's registration (``kiss.KissCore``, its C++ core driven as its ``KissICP``
class drives it), with the guards that core needs.

KISS-ICP aborts the whole process (a C++ assertion) when every per-point timestamp of a scan is equal,
raises IndexError when there are fewer timestamps than points and silently misaligns when there are
more. ``Odometry.register`` checks each scan first, so what reaches KISS-ICP is always valid, and
counts every scan it had to skip or register without deskewing.

Deskewing is KISS-ICP's own constant-velocity model: for dense scans computed here in numpy
(``deskew``, the same points as KISS-ICP's preprocessor to ~1e-15 m), for sparse ones by that
preprocessor, whichever is faster inside a build (``NUMPY_DESKEW_FROM``). The range crop is
the preprocessor's, and the scan then stays in KISS-ICP's C++ point type through the voxel grids, the
ICP and the map update.

One departure from KISS-ICP: the constant-velocity model deskews a scan with the motion of the scan
before, which is wrong where a turn starts or stops. A sparse, slow lidar turning on the spot then lags or
overshoots the heading by degrees, and can lose it altogether (bench/RESULTS.md). So a scan whose
registered motion turns more than ``redeskew_deg`` about the lidar's z axis away from the motion it was
deskewed with, or travels ``REDESKEW_M`` more or less, is deskewed again with its own motion and
registered again from there (at most ``REDESKEW_PASSES`` times) before the map takes it, as KISS-ICP's
own family deskews after registration (4DMOS, MapMOS). ``redeskew_deg: 0`` is KISS-ICP's single pass;
the default, 3, keeps the sample log's figures and most of what 1 buys on the mixed buildings
(bench/RESULTS.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import atan2, degrees, factorial, sin, sqrt
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from datagraph_cli.build import kiss
from datagraph_cli.types import Scan

# Fewer points than this cannot be registered meaningfully (and a near-empty voxel map breaks ICP).
MIN_POINTS = 100
# A sweep lasts a second or less, so per-point times more than this from the header stamp are no sweep
# times (a garbage or mislabelled field): the scan is registered without deskew, and its pose time, the
# stamp plus the latest point time in integer nanoseconds, stays far inside int64.
MAX_POINT_TIME_S = 60.0
# Scans with at least this many points are deskewed in numpy, sparser ones by KISS-ICP's preprocessor
# (TBB, every core). The single-threaded numpy deskew leaves the reader thread a core for its chunk
# decompression, which pays on dense scans (VLP-16 density, 14,400 points a scan); on sparse ones
# (the sample log, 2,400) KISS-ICP's parallel deskew builds faster. The threshold lies between the
# two (whole builds compared in bench/RESULTS.md).
NUMPY_DESKEW_FROM = 6000
# A scan is deskewed again with its own motion at most this many times (each pass: a deskew and an ICP).
REDESKEW_PASSES = 2
# ... or when its own motion travels this much (m) more or less than that: a drive starts or stops.
REDESKEW_M = 0.1


class OdometryConfig(BaseModel):
    """KISS-ICP settings. Defaults suit an indoor ground robot with a 16-64 beam lidar."""

    model_config = ConfigDict(allow_inf_nan=False)  # inf and nan are never a distance or a count

    voxel_size: float = Field(default=0.3, gt=0, description="KISS-ICP map voxel size (m); cost grows ~1/voxel^2")
    max_range: float = Field(default=30.0, gt=0, description="points farther than this (m) are ignored")
    min_range: float = Field(default=0.4, ge=0, description="points nearer than this (m) are ignored (robot body)")
    deskew: bool = Field(default=True, description="motion-compensate scans with their per-point times")
    redeskew_deg: float = Field(
        default=3.0,
        ge=0,
        description="deskew a scan again with its own registered motion, and register it again, when that "
        "motion turns more than this (deg, about the lidar's z axis) away from the motion it was deskewed with, "
        f"or travels {REDESKEW_M:g} m more or less, as where a turn or a drive starts or stops; 0 = never "
        "(KISS-ICP's one pass with the scan before's motion); 1-3 keep a sparse, slow lidar turning on the spot "
        "on its heading",
    )
    max_points_per_voxel: int = Field(default=20, gt=0)
    max_threads: int = Field(
        default=0, ge=0, description="0 = all cores (process-wide: the first instance's value counts)"
    )

    def kiss_settings(self) -> dict[str, dict[str, Any]]:
        """KISS-ICP's whole configuration, as its ``KISSConfig.model_dump()`` gives it (the store's
        provenance)."""
        return kiss.settings(
            voxel_size=self.voxel_size,
            max_range=self.max_range,
            min_range=self.min_range,
            deskew=self.deskew,
            max_points_per_voxel=self.max_points_per_voxel,
            max_threads=self.max_threads,
        )

    def kiss_config(self) -> Any:
        """The same settings as KISS-ICP's own ``KISSConfig`` (for ``kiss_icp.kiss_icp.KissICP``)."""
        return kiss.kiss_config(self.kiss_settings())


@dataclass
class OdometryStats:
    registered: int = 0
    skipped_too_few_points: int = 0
    skipped_out_of_order: int = 0
    skipped_duplicate: int = 0  # the stamp of the scan before again: the same message recorded twice
    no_deskew_equal_times: int = 0
    no_deskew_time_count_mismatch: int = 0
    no_deskew_no_times: int = 0
    no_deskew_absurd_times: int = 0  # a per-point time beyond MAX_POINT_TIME_S from the stamp
    redeskewed: int = 0  # passes that deskewed a scan again with its own motion (OdometryConfig.redeskew_deg)


@dataclass
class Registered:
    """A registered scan: its pose (4x4, odometry frame), the pose time, and the deskewed points in the
    sensor frame at that pose (so ``pose @ points`` puts them in the odometry frame)."""

    stamp_ns: int
    pose: np.ndarray
    points: np.ndarray
    deskewed: bool
    deviation: np.ndarray | None = None  # 4x4: constant-velocity prediction^-1 x ICP result


@dataclass
class Odometry:
    config: OdometryConfig = field(default_factory=OdometryConfig)

    def __post_init__(self) -> None:
        self._kiss = kiss.KissCore(self.config.kiss_settings())
        self._last_stamp: int | None = None
        self.stats = OdometryStats()

    def _usable_times(self, scan: Scan) -> tuple[np.ndarray, float] | None:
        """Per-point times KISS-ICP can take and the latest of them, or None (counted) when they would
        crash or mislead it."""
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
        if max(-tmin, tmax) > MAX_POINT_TIME_S:
            self.stats.no_deskew_absurd_times += 1
            return None
        return times, tmax

    def _preprocess(self, points: np.ndarray, times: np.ndarray | None, motion: np.ndarray) -> Any:
        """``points`` deskewed with ``motion`` (unless ``times`` is None) and range-cropped: dense scans
        deskewed here in numpy, sparse ones by KISS-ICP's preprocessor (``NUMPY_DESKEW_FROM``)."""
        if times is not None and len(points) >= NUMPY_DESKEW_FROM:
            points, times = deskew(points, times, motion), None
        return self._kiss.preprocess(points, times, motion)

    def _follows_on(self, stamp_ns: int, sweep_s: float) -> bool:
        """True when the scan at ``stamp_ns`` follows the last one registered within 1.5 sweeps: its
        motion from that scan's pose is then one sweep's (after dropped scans it spans several)."""
        return self._last_stamp is not None and (stamp_ns - self._last_stamp) <= 1.5 * sweep_s * 1e9

    def _turns_or_starts(self, change: np.ndarray) -> bool:
        """True when ``change`` (4x4, the motion deskewed with to the scan's own) turns more than
        ``redeskew_deg`` about the lidar's z axis or moves more than ``REDESKEW_M``: a turn or a drive
        starts or stops. About z only: a vibrating platform's pitch and roll change from scan to scan
        within the scan too, which no one motion deskews, and deskewing again for them would register most
        scans of such a log twice."""
        yaw = abs(degrees(float(se3_log(change)[1][2])))
        return yaw > self.config.redeskew_deg or float(np.linalg.norm(change[:3, 3])) > REDESKEW_M

    def register(self, scan: Scan) -> Registered | None:
        """Register one scan; None when the scan is skipped (too few points, out of time order, a
        duplicate: the stamp of the scan registered before it)."""
        points = scan.points
        if points is None or len(points) < MIN_POINTS:
            self.stats.skipped_too_few_points += 1
            return None
        ranges = np.einsum("ij,ij->i", points, points)
        in_range = (ranges > self.config.min_range**2) & (ranges < self.config.max_range**2)
        if np.count_nonzero(in_range) < MIN_POINTS:
            self.stats.skipped_too_few_points += 1
            return None
        if self._last_stamp is not None and scan.stamp_ns == self._last_stamp:
            self.stats.skipped_duplicate += 1
            return None
        if self._last_stamp is not None and scan.stamp_ns < self._last_stamp:
            self.stats.skipped_out_of_order += 1
            return None
        usable = self._usable_times(scan) if self.config.deskew else None
        points = np.ascontiguousarray(points, dtype=np.float64)
        times = None if usable is None else usable[0]
        core = self._kiss
        motion = core.last_delta  # KISS-ICP deskews with the motion of the scan before
        frame = self._preprocess(points, times, motion)
        fine, guess = core.map_points(frame), core.prediction()
        pose = core.align(fine, guess)
        # The motion from the pose before is the sweep's own only when no scan is missing in between.
        consecutive = (  # the option first: 0 turns the whole check off
            self.config.redeskew_deg > 0
            and times is not None
            and self._follows_on(scan.stamp_ns, float(times.max() - times.min()))
        )
        for _ in range(REDESKEW_PASSES if consecutive else 0):
            # Where a turn starts or stops, the scan before moved otherwise than this one: the scan is
            # deskewed with its own registered motion and registered again before the map takes it.
            own = np.linalg.inv(core.last_pose) @ pose
            change = np.linalg.inv(motion) @ own
            if not self._turns_or_starts(change):
                break
            again = self._preprocess(points, times, own)
            again_fine = core.map_points(again)
            refined = core.align(again_fine, pose)
            # Deskewing again moves each point by at most the change of motion, so the pose may move
            # as far: farther is another minimum of the registration (a corridor's length), not a
            # sharper scan, and the scan keeps its first registration.
            step = np.linalg.inv(pose) @ refined
            if np.linalg.norm(step[:3, 3]) > np.linalg.norm(change[:3, 3]) + REDESKEW_M:
                break
            motion, frame, fine, pose = own, again, again_fine, refined
            self.stats.redeskewed += 1
        core.update(fine, pose, guess)
        frame = np.asarray(frame)
        self._last_stamp = scan.stamp_ns
        self.stats.registered += 1
        # KISS-ICP deskews to the end of the scan (the latest point), and last_pose is the pose then.
        pose_ns = scan.stamp_ns + (int(round(usable[1] * 1e9)) if usable is not None else 0)
        return Registered(
            stamp_ns=pose_ns,
            pose=self._kiss.last_pose.copy(),
            points=frame,
            deskewed=usable is not None,
            deviation=self._kiss.last_deviation,
        )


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
