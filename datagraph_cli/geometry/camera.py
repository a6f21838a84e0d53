"""A camera keyframe's geometry: lidar points into its pixels, and a pixel back onto the lidar points.

``CameraGeometry`` is a calibrated camera (``formats.graph.CameraInfoRecord``: ``K`` and its
distortion, or ``P`` for a rectified image) mounted on the robot (``ExtrinsicRecord``: the optical
frame in the lidar frame), at the size of the keyframe it is used with (the calibration scaled when
the keyframe was resized). ``project`` takes odometry-frame points seen from a keyframe's robot pose
to pixels; ``place_at_pixel`` finds the node's lidar points a pixel shows: those that project near
it, the nearest surface along the ray (what the camera sees there; anything farther is behind it).

Pixels are in ROS's convention: the centre of pixel column ``i`` is at ``u = i``.
Distortion models read: ``plumb_bob`` and ``rational_polynomial`` (radial-tangential, k1 k2 p1 p2
k3 [k4 k5 k6]) and ``equidistant`` (fisheye, k1..k4); none or all-zero coefficients: a pinhole.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

RADIAL_TANGENTIAL = ("plumb_bob", "rational_polynomial")
FISHEYE = ("equidistant", "fisheye")
MIN_DEPTH_M = 0.1  # a point nearer the lens than this is not in the picture
PIXEL_RADIUS = 0.012  # points within this share of the image's width of a pixel project near it ...
MAX_PIXEL_RADIUS = 0.05  # ... widened up to this share when too few points are that near
MIN_POINTS = 3  # a surface at the pixel is at least this many lidar points (one is a stray return)
DEPTH_BAND_M = 0.3  # the nearest surface along the ray: points within this of its front


def transform_matrix(translation: Any, rotation: Any) -> np.ndarray:
    """A 4x4 pose from a translation and a quaternion qx, qy, qz, qw."""
    from datagraph_cli.io.trajectory import quaternion_to_rotation

    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(np.asarray(rotation, dtype=float))
    T[:3, 3] = np.asarray(translation, dtype=float)
    return T


@dataclass(frozen=True)
class CameraGeometry:
    """A calibrated camera on the robot, at one image size.

    ``fx, fy, cx, cy`` px at ``width`` x ``height``; ``model`` and ``d`` its distortion ("" for none);
    ``T_lidar_camera``: 4x4, the optical frame's pose in the lidar frame."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str
    d: tuple[float, ...]
    T_lidar_camera: np.ndarray

    @classmethod
    def of(cls, info: Any, extrinsic: Any, rectified: bool = False) -> CameraGeometry | str:
        """From a CameraInfoRecord and an ExtrinsicRecord (``formats.graph``; or the build's
        ``io.camera_info.CameraInfo`` and ``build.extrinsic.Extrinsic``), or why not (text):
        either missing, or a distortion model not read. ``rectified``: the images are rectified
        (an ``image_rect`` topic), so ``P`` projects them and there is no distortion."""
        if info is None:
            return "the camera has no calibration (no CameraInfo in the log)"
        if extrinsic is None:
            return "the camera's extrinsic is unknown (no /tf_static chain to the lidar, no --camera-extrinsic)"
        k, p, d = list(info.k), list(info.p), tuple(float(v) for v in info.d)
        model = str(info.distortion_model).strip().lower()
        if rectified and len(p) == 12 and p[0] > 0 and p[5] > 0:
            fx, fy, cx, cy, model, d = p[0], p[5], p[2], p[6], "", ()
        else:
            fx, fy, cx, cy = k[0], k[4], k[2], k[5]
        if not any(d):
            model, d = "", ()
        elif model not in RADIAL_TANGENTIAL + FISHEYE:
            return f"the camera's distortion model {info.distortion_model!r} is not read"
        T = transform_matrix(extrinsic.translation, extrinsic.rotation)
        return cls(int(info.width), int(info.height), fx, fy, cx, cy, model, d, T)

    @classmethod
    def of_topic(cls, topic: str, info: Any, extrinsic: Any) -> CameraGeometry | str:
        """``of`` for the images of ``topic``: a rectified topic (its image's name says ``rect``, as
        ``image_rect_color``) is projected by ``P``."""
        from datagraph_cli.io.camera_info import image_name

        return cls.of(info, extrinsic, rectified="rect" in image_name(topic))

    def at_size(self, width: int, height: int) -> CameraGeometry | str:
        """The same camera for its images resized to ``width`` x ``height`` (a keyframe's size), or why
        not: another aspect ratio (the keyframe is not this camera's image, or it was cropped)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 0.02 * max(sx, sy):
            return f"the keyframe is {width}x{height} px, the calibration {self.width}x{self.height}"
        return CameraGeometry(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            self.model,
            self.d,
            self.T_lidar_camera,
        )

    def camera_pose(self, robot_pose: np.ndarray) -> np.ndarray:
        """The optical frame's pose in the odometry frame, for the lidar's (robot's) pose there."""
        return np.asarray(robot_pose, dtype=np.float64) @ self.T_lidar_camera

    def project(self, points: np.ndarray, robot_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Odometry-frame points as seen from ``robot_pose``: (uv (N, 2) px, depth (N,) m along the
        optical axis, in_view (N,) bool: in front of the lens and inside the image)."""
        T = np.linalg.inv(self.camera_pose(robot_pose))
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cam = pts @ T[:3, :3].T + T[:3, 3]
        z = cam[:, 2]
        front = z > MIN_DEPTH_M
        safe = np.where(front, z, 1.0)
        x, y = self._distort(cam[:, 0] / safe, cam[:, 1] / safe)
        uv = np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=1)
        inside = (uv[:, 0] > -0.5) & (uv[:, 0] < self.width - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < self.height - 0.5)
        return uv, z, front & inside

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = list(self.d)
        if not self.model:
            return x, y
        r2 = x * x + y * y
        if self.model in FISHEYE:
            k = (d + [0.0] * 4)[:4]
            r = np.sqrt(r2)
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1 + k[0] * t2 + k[1] * t2**2 + k[2] * t2**3 + k[3] * t2**4)
            scale = np.where(r > 1e-12, theta_d / np.where(r > 1e-12, r, 1.0), 1.0)
            return x * scale, y * scale
        k1, k2, p1, p2, k3, k4, k5, k6 = (d + [0.0] * 8)[:8]
        radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd


@dataclass(frozen=True)
class PixelPlace:
    """Where a pixel of a keyframe lies among the node's lidar points: ``position`` (odometry frame,
    m; None when no surface was found), how many points make it, their distance from the camera."""

    position: list[float] | None
    points: int
    range_m: float | None
    note: str


def place_at_pixel(
    points: np.ndarray, robot_pose: np.ndarray, camera: CameraGeometry, u: float, v: float
) -> PixelPlace:
    """The nearest surface of ``points`` (odometry frame) the keyframe's pixel (u, v) shows; its
    points' median is the place.

    A surface is ``MIN_POINTS`` or more of the points projecting near the pixel within ``DEPTH_BAND_M``
    of one another along the ray; the nearest such is what the camera sees there. Near starts at
    ``PIXEL_RADIUS`` of the image's width and widens (up to ``MAX_PIXEL_RADIUS``) while no surface is
    found or a few points lie in front of the one found: a near object is sparser in the lidar's cloud
    than the wall behind it, and only a wider look tells it from a stray return."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    uv, _, seen = camera.project(pts, robot_pose)
    if not seen.any():
        return PixelPlace(None, 0, None, "no lidar point of the node is in the keyframe's view")
    idx = np.flatnonzero(seen)
    dist = np.hypot(uv[idx, 0] - u, uv[idx, 1] - v)
    ranges_all = np.linalg.norm(pts[idx] - camera.camera_pose(robot_pose)[:3, 3], axis=1)
    radius, widest = PIXEL_RADIUS * camera.width, MAX_PIXEL_RADIUS * camera.width
    while True:
        inside = dist <= radius
        ranges = np.sort(ranges_all[inside])
        ends = np.searchsorted(ranges, ranges + DEPTH_BAND_M, side="right")
        surfaces = np.flatnonzero(ends - np.arange(len(ranges)) >= MIN_POINTS)
        last = radius >= widest
        if len(surfaces) and (surfaces[0] == 0 or last):
            front = int(surfaces[0])
            break
        if last:
            return PixelPlace(
                None, int(inside.sum()), None, f"no lidar surface projects within {radius:.0f} px of the pixel"
            )
        radius = min(widest, radius * 1.5)
    lo, hi = ranges[front], ranges[ends[front] - 1]
    surface = idx[inside][(ranges_all[inside] >= lo) & (ranges_all[inside] <= hi)]
    position = np.median(pts[surface], axis=0)
    rng = float(np.median(ranges[front : ends[front]]))
    note = f"{len(surface)} lidar points {rng:.1f} m along the pixel's ray"
    return PixelPlace([float(c) for c in position], len(surface), rng, note)
