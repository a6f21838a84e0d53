"""A pinhole RGB camera in the simulated building: ray cast, coloured by label, simply shaded.

The camera sits ``mount`` from the lidar (in the lidar's axes: a little ahead of it and below) and
looks along the robot's heading (x forward; the image's optical axis), ``hfov_deg`` wide. The log says
so as a robot's driver would: a ``sensor_msgs/CameraInfo`` beside every image (``INFO_TOPIC``, the
pinhole's intrinsics) and ``/tf_static`` with the mount (``static_transforms``: base_link -> the
lidar, base_link -> ``camera_front_link`` -> ``camera_front``, the optical frame the images name).

Each pixel's ray is cast with the lidar's ``RayCaster``; what it hits is coloured by the labelled object
whose box holds the hit point (``LABEL_COLOURS``: a person is red, a gas cylinder green, ...), else as
floor, ceiling or wall. Shading is Lambert's cosine between the ray and the surface normal (from the
neighbouring pixels' hit points) with a little fall-off with distance, so edges and faces read as in a
photograph. The frames are written as ``sensor_msgs/CompressedImage`` (JPEG) by ``datagraph simulate
--camera``.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np

from datagraph_cli.sim.building import I_CEIL, I_FLOOR, Scene
from datagraph_cli.sim.lidar import HEADER_MSGDEFS
from datagraph_cli.sim.raycast import RayCaster

TOPIC = "/camera/front/image/compressed"
INFO_TOPIC = "/camera/front/camera_info"  # ROS's pairing: <ns>/image... with <ns>/camera_info
FRAME_ID = "camera_front"  # the optical frame: z along the optical axis, x right, y down
LINK_FRAME = "camera_front_link"  # the camera's body: x forward, as the robot's
BASE_FRAME = "base_link"
LIDAR_HEIGHT_ON_BASE = 0.5  # m: the lidar above base_link (the camera's place follows from its mount)
OPTICAL_IN_LINK = (-0.5, 0.5, -0.5, 0.5)  # qx qy qz qw: x forward, y left, z up -> z forward, x right, y down

COMPRESSED_IMAGE_MSGDEF = (
    """\
std_msgs/Header header
string format
uint8[] data
"""
    + HEADER_MSGDEFS
)

# Labelled objects' colours (RGB): distinct, and a person's red is nowhere else in the building.
LABEL_COLOURS: dict[str, tuple[int, int, int]] = {
    "person_standing": (220, 30, 30),
    "person_lying": (220, 30, 30),
    "gas_cylinder": (40, 170, 60),
    "barrel": (30, 80, 200),
    "crate": (170, 120, 50),
    "shelf": (120, 90, 60),
    "cabinet": (150, 150, 170),
    "desk": (160, 110, 70),
    "table": (160, 110, 70),
    "chair": (60, 60, 70),
    "bin": (90, 90, 90),
    "bed": (235, 235, 240),
    "radiator": (200, 200, 200),
    "door": (140, 80, 40),
    "door_frame": (110, 110, 110),
    "blockage": (230, 170, 0),
}
FLOOR_COLOUR = (120, 110, 95)
CEILING_COLOUR = (215, 215, 210)
WALL_COLOUR = (185, 180, 170)
MAX_RANGE = 40.0
LABEL_PAD = 0.03  # a hit this close outside a labelled box still takes its colour


@dataclass(frozen=True)
class PinholeCamera:
    """Image size (px), horizontal field of view (deg) and frame rate (Hz)."""

    width: int = 320
    height: int = 240
    hfov_deg: float = 90.0
    rate_hz: float = 2.0
    mount: tuple[float, float, float] = (0.10, 0.0, -0.08)  # the camera in the lidar's axes, m

    @property
    def focal_px(self) -> float:
        return self.width / 2 / math.tan(math.radians(self.hfov_deg) / 2)

    def pose(self, lidar_pose: np.ndarray) -> np.ndarray:
        """The camera body's pose (x forward) for the lidar's pose ``lidar_pose`` (4x4, world)."""
        T = np.array(lidar_pose, dtype=np.float64, copy=True)
        T[:3, 3] = T[:3, :3] @ np.asarray(self.mount) + T[:3, 3]
        return T

    def intrinsics(self) -> tuple[float, float, float, float]:
        """fx, fy, cx, cy as ``CameraInfo`` states them (a pixel's centre at its index: a ray through
        pixel column i is at i + 0.5 - width / 2 from the axis in ``rays``)."""
        f = self.focal_px
        return f, f, self.width / 2 - 0.5, self.height / 2 - 0.5

    def rays(self, step: int = 1) -> np.ndarray:
        """(H*W, 3) unit ray directions in the sensor frame (x forward, y left, z up), row by row;
        ``step`` > 1: through every ``step``-th pixel of every ``step``-th row only."""
        f = self.focal_px
        u = np.arange(0, self.width, step) + 0.5 - self.width / 2
        v = np.arange(0, self.height, step) + 0.5 - self.height / 2
        uu, vv = np.meshgrid(u, v)
        d = np.stack([np.full_like(uu, f), -uu, -vv], axis=-1).reshape(-1, 3)
        return d / np.linalg.norm(d, axis=1, keepdims=True)


class CameraRenderer:
    """Renders ``PinholeCamera`` frames of a scene at given sensor poses."""

    def __init__(self, scene: Scene, caster: RayCaster, camera: PinholeCamera) -> None:
        self.scene, self.caster, self.camera = scene, caster, camera
        self._rays = camera.rays()
        objs = scene.objects
        self._lo = np.array([np.subtract(o.center, np.divide(o.size, 2)) for o in objs]).reshape(-1, 3) - LABEL_PAD
        self._hi = np.array([np.add(o.center, np.divide(o.size, 2)) for o in objs]).reshape(-1, 3) + LABEL_PAD
        self._volume = np.prod(self._hi - self._lo, axis=1) if len(objs) else np.zeros(0)
        self._colour = np.array([LABEL_COLOURS.get(o.label, WALL_COLOUR) for o in objs], dtype=np.float64).reshape(
            -1, 3
        )

    def render(self, pose: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB seen from the sensor pose ``pose`` (4x4, world frame)."""
        cam = self.camera
        R, o = pose[:3, :3], pose[:3, 3]
        dirs = self._rays @ R.T
        origins = np.broadcast_to(o, dirs.shape).copy()
        t, inten = self.caster.cast(origins, dirs, MAX_RANGE)
        hit = np.isfinite(t)
        tt = np.where(hit, t, MAX_RANGE)
        points = origins + dirs * tt[:, None]
        colour = np.empty((len(t), 3))
        colour[:] = WALL_COLOUR
        colour[inten == I_FLOOR] = FLOOR_COLOUR
        colour[inten == I_CEIL] = CEILING_COLOUR
        solid = np.flatnonzero(hit & (inten != I_FLOOR) & (inten != I_CEIL))  # labelled objects are boxes
        colour[solid] = self._label(points[solid], colour[solid], o)
        shade = self._lambert(points.reshape(cam.height, cam.width, 3), dirs.reshape(cam.height, cam.width, 3))
        shade = shade.reshape(-1) / (1.0 + 0.03 * tt)
        colour *= np.clip(0.25 + 0.85 * shade, 0.0, 1.0)[:, None]
        colour[~hit] = 0.0
        return np.clip(colour, 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3)

    def _label(self, points: np.ndarray, colour: np.ndarray, at: np.ndarray) -> np.ndarray:
        """``colour`` with the hits inside a labelled box in its colour."""
        which = self.objects_at(points)
        colour[which >= 0] = self._colour[which[which >= 0]]
        return colour

    def objects_at(self, points: np.ndarray) -> np.ndarray:
        """The index (in ``scene.objects``) of the labelled box holding each hit point, -1 for none
        (the smallest box wins where boxes overlap)."""
        which = np.full(len(points), -1, dtype=np.int64)
        if not len(self._lo) or not len(points):
            return which
        lo, hi = points.min(axis=0), points.max(axis=0)
        near = np.flatnonzero(np.all(self._hi >= lo, axis=1) & np.all(self._lo <= hi, axis=1))
        for k in near[np.argsort(-self._volume[near])]:  # largest first: smaller ones paint over
            which[np.all((points >= self._lo[k]) & (points <= self._hi[k]), axis=1)] = k
        return which

    def visible(self, pose: np.ndarray, step: int = 4) -> np.ndarray:
        """How many of the rays through every ``step``-th pixel (in both directions) seen from the
        camera pose ``pose`` (4x4, world) end on each labelled object: (len(scene.objects),) counts.
        What occludes it is the ray caster's building, as in ``render``."""
        dirs = self.camera.rays(step) @ pose[:3, :3].T
        origins = np.broadcast_to(pose[:3, 3], dirs.shape).copy()
        t, inten = self.caster.cast(origins, dirs, MAX_RANGE)
        solid = np.flatnonzero(np.isfinite(t) & (inten != I_FLOOR) & (inten != I_CEIL))
        which = self.objects_at(origins[solid] + dirs[solid] * t[solid, None])
        return np.bincount(which[which >= 0], minlength=len(self.scene.objects))

    @staticmethod
    def _lambert(p: np.ndarray, d: np.ndarray) -> np.ndarray:
        """|cos| between each ray and the surface normal estimated from the neighbouring hit points."""
        dx = np.zeros_like(p)
        dy = np.zeros_like(p)
        dx[:, :-1] = p[:, 1:] - p[:, :-1]
        dx[:, -1] = dx[:, -2]
        dy[:-1] = p[1:] - p[:-1]
        dy[-1] = dy[-2]
        n = np.cross(dx, dy)
        norm = np.linalg.norm(n, axis=-1)
        cos = np.abs((n * d).sum(axis=-1)) / np.where(norm > 0, norm, 1.0)
        return np.where(norm > 0, cos, 1.0)


def _header(stamp_ns: int, frame_id: str) -> dict:
    return {"stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}, "frame_id": frame_id}


def camera_info_message(stamp_ns: int, camera: PinholeCamera) -> dict:
    """The camera's ``sensor_msgs/msg/CameraInfo`` (a distortion-free pinhole, plumb_bob zeros)."""
    fx, fy, cx, cy = camera.intrinsics()
    return {
        "header": _header(stamp_ns, FRAME_ID),
        "height": camera.height,
        "width": camera.width,
        "distortion_model": "plumb_bob",
        "d": [0.0] * 5,
        "k": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def static_transforms(stamp_ns: int, lidar_frame: str, camera: PinholeCamera) -> dict:
    """``/tf_static``'s ``tf2_msgs/msg/TFMessage``: base_link -> lidar, base_link -> camera link ->
    optical frame (so the camera's pose in the lidar frame is a chain up and down the tree)."""

    def tf(parent: str, child: str, xyz: tuple[float, float, float], q: tuple[float, ...]) -> dict:
        return {
            "header": _header(stamp_ns, parent),
            "child_frame_id": child,
            "transform": {
                "translation": dict(zip("xyz", map(float, xyz))),
                "rotation": dict(zip("xyzw", map(float, q))),
            },
        }

    mx, my, mz = camera.mount
    return {
        "transforms": [
            tf(BASE_FRAME, lidar_frame, (0.0, 0.0, LIDAR_HEIGHT_ON_BASE), (0.0, 0.0, 0.0, 1.0)),
            tf(BASE_FRAME, LINK_FRAME, (mx, my, mz + LIDAR_HEIGHT_ON_BASE), (0.0, 0.0, 0.0, 1.0)),
            tf(LINK_FRAME, FRAME_ID, (0.0, 0.0, 0.0), OPTICAL_IN_LINK),
        ]
    }


def msgdef(msgtype: str) -> str:
    """The ROS 2 message definition of ``msgtype`` (with its dependencies) for the MCAP writer."""
    from rosbags.typesys import Stores, get_typestore

    return str(get_typestore(Stores.ROS2_HUMBLE).generate_msgdef(msgtype, ros_version=2)[0])


def jpeg_bytes(rgb: np.ndarray, quality: int = 85) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, "JPEG", quality=quality)
    return buf.getvalue()


def compressed_image_message(stamp_ns: int, frame_id: str, jpeg: bytes) -> dict:
    """A ``sensor_msgs/msg/CompressedImage`` (as a dict for the ROS 2 encoder)."""
    return {
        "header": _header(stamp_ns, frame_id),
        "format": "jpeg",
        "data": jpeg,
    }
