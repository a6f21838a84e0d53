"""A camera's calibration and mounting from a log: ``sensor_msgs/CameraInfo`` and ``/tf_static``.

``decode_camera_info(msg)`` reads one CameraInfo (ROS 2 field names ``k``, ``d``, ``p``; ROS 1's
``K``, ``D``, ``P``) into a ``CameraInfo``; ``decode_transforms(msg)`` reads one
``tf2_msgs/TFMessage`` into ``StaticTransform``s (frame names without ROS 1's leading ``/``).

Which CameraInfo belongs to which image topic follows the ROS convention (``image_transport`` and
``camera_info_manager``): the image ``<ns>/image_raw`` (or ``image``, ``image_rect_color``, ...;
``/compressed`` and the other transports' suffixes left off) has its calibration on
``<ns>/camera_info`` (``info_topic_for``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_STATIC = "/tf_static"

TRANSPORTS = ("compressed", "compresseddepth", "theora", "zstd", "ffmpeg", "h264")


@dataclass(frozen=True)
class CameraInfo:
    """One camera's calibration as logged: image size (px), the intrinsic matrix ``k`` (3x3 row-major),
    the distortion model and its coefficients ``d``, the rectified projection ``p`` (3x4 row-major)."""

    topic: str
    frame_id: str
    width: int
    height: int
    distortion_model: str
    d: tuple[float, ...]
    k: tuple[float, ...]
    p: tuple[float, ...]


@dataclass(frozen=True)
class StaticTransform:
    """The pose of ``child`` in ``parent``: p_parent = R(rotation) p_child + translation."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # qx, qy, qz, qw


def frame_name(frame_id: str) -> str:
    """A frame's name as tf2 compares them: ROS 1's leading ``/`` left off."""
    return str(frame_id).strip().lstrip("/")


def image_namespace(topic: str) -> str:
    """``/cam/front/image_raw/compressed`` -> ``/cam/front``: the image topic without its transport
    suffix and its last name (``image_raw``, ``image``, ``image_rect_color`` ...)."""
    parts = [p for p in topic.split("/") if p]
    if parts and parts[-1].lower() in TRANSPORTS:
        parts = parts[:-1]
    return "/" + "/".join(parts[:-1]) if len(parts) > 1 else "/"


def image_name(topic: str) -> str:
    """``/cam/front/image_rect_color/compressed`` -> ``image_rect_color``: the image's own name."""
    parts = [p for p in topic.split("/") if p]
    if parts and parts[-1].lower() in TRANSPORTS:
        parts = parts[:-1]
    return parts[-1] if parts else ""


def info_topic_for(image_topic: str) -> str:
    """The CameraInfo topic the ROS convention pairs with ``image_topic``."""
    ns = image_namespace(image_topic)
    return ns.rstrip("/") + "/camera_info"


def _floats(msg: Any, *names: str) -> tuple[float, ...]:
    for name in names:
        value = getattr(msg, name, None)
        if value is not None:
            return tuple(float(v) for v in value)
    return ()


def decode_camera_info(msg: Any, topic: str) -> CameraInfo:
    """One CameraInfo message; ValueError naming what is wrong (no intrinsics, a size of 0 ...)."""
    k = _floats(msg, "k", "K")
    p = _floats(msg, "p", "P")
    d = _floats(msg, "d", "D")
    width, height = int(msg.width), int(msg.height)
    if len(k) != 9 or not all(math.isfinite(v) for v in k + d + p):
        raise ValueError(f"CameraInfo on {topic} has no finite 3x3 intrinsic matrix K")
    if k[0] <= 0 or k[4] <= 0:
        raise ValueError(f"CameraInfo on {topic} is uncalibrated (focal lengths {k[0]:g}, {k[4]:g} px)")
    if width <= 0 or height <= 0:
        raise ValueError(f"CameraInfo on {topic} gives an image size of {width}x{height} px")
    return CameraInfo(
        topic=topic,
        frame_id=frame_name(msg.header.frame_id),
        width=width,
        height=height,
        distortion_model=str(msg.distortion_model or "").strip(),
        d=d,
        k=k,
        p=p if len(p) == 12 else (),
    )


def decode_transforms(msg: Any) -> list[StaticTransform]:
    """The transforms of one TFMessage (a transform whose numbers are not finite is left out)."""
    out = []
    for t in msg.transforms:
        tr, q = t.transform.translation, t.transform.rotation
        translation = (float(tr.x), float(tr.y), float(tr.z))
        rotation = (float(q.x), float(q.y), float(q.z), float(q.w))
        norm = math.sqrt(sum(v * v for v in rotation))
        if not all(math.isfinite(v) for v in translation + rotation) or norm < 1e-6:
            continue
        rotation = (rotation[0] / norm, rotation[1] / norm, rotation[2] / norm, rotation[3] / norm)
        out.append(StaticTransform(frame_name(t.header.frame_id), frame_name(t.child_frame_id), translation, rotation))
    return out
