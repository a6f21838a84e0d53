"""Where each camera sits on the robot: its extrinsic in the lidar's frame, from the log or given.

The extrinsic of a camera topic is the pose of the image's frame (its header ``frame_id``, the
optical frame of ROS's convention: z along the optical axis, x right, y down in the image) in the
lidar's frame (the scans' ``frame_id``): p_lidar = R p_camera + t. It comes from

* ``build --camera-extrinsic TOPIC=x,y,z,qx,qy,qz,qw`` (``CameraConfig.extrinsics``), which wins; or
* the log's ``/tf_static``: the static transforms chained from the lidar's frame to the image's
  (up the tree and down again, as tf2 looks a transform up; ``chain``).

A camera whose extrinsic cannot be had (no ``/tf_static``, no chain between the two frames) keeps
none, and the build says why (``CameraModel.note``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from datagraph_cli.geometry.camera import transform_matrix
from datagraph_cli.io.camera_info import CameraInfo, StaticTransform, frame_name
from datagraph_cli.io.trajectory import rotation_to_quaternion

EXTRINSIC_FORM = "TOPIC=x,y,z,qx,qy,qz,qw"
MAX_OFFSET_M = 100.0  # a camera farther than this from the lidar is not on the same robot
UNIT_TOLERANCE = 0.01  # a given quaternion's norm within this of 1 (it is normalised)


def parse_extrinsic(text: str) -> tuple[str, tuple[float, ...]]:
    """``TOPIC=x,y,z,qx,qy,qz,qw`` -> (topic, the seven numbers with the quaternion normalised);
    ValueError saying what is wrong and the form expected."""
    topic, sep, numbers = str(text).rpartition("=")
    topic = topic.strip()
    if not sep or not topic:
        raise ValueError(f"{text!r} is not {EXTRINSIC_FORM} (the camera's optical frame in the lidar frame)")
    try:
        values = [float(v) for v in numbers.split(",")]
    except ValueError:
        raise ValueError(f"{text!r}: x,y,z,qx,qy,qz,qw must be seven numbers ({EXTRINSIC_FORM})") from None
    return topic, check_extrinsic(values, what=repr(text))


def check_extrinsic(values: Sequence[Any], what: str = "the extrinsic") -> tuple[float, ...]:
    """Seven finite numbers x, y, z (m, at most ``MAX_OFFSET_M``) and a unit quaternion qx, qy, qz, qw
    (normalised); ValueError otherwise."""
    if isinstance(values, (str, bytes)) or len(values) != 7:
        raise ValueError(f"{what}: x,y,z,qx,qy,qz,qw must be seven numbers ({EXTRINSIC_FORM})")
    try:
        v = [float(x) for x in values]
    except (TypeError, ValueError):
        raise ValueError(f"{what}: x,y,z,qx,qy,qz,qw must be seven numbers ({EXTRINSIC_FORM})") from None
    if not all(math.isfinite(x) for x in v):
        raise ValueError(f"{what}: every number must be finite")
    if math.hypot(*v[:3]) > MAX_OFFSET_M:
        raise ValueError(f"{what}: the camera is {math.hypot(*v[:3]):.0f} m from the lidar (at most {MAX_OFFSET_M:g})")
    norm = math.sqrt(sum(x * x for x in v[3:]))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        raise ValueError(f"{what}: qx,qy,qz,qw is not a unit quaternion (norm {norm:.3g})")
    return (*v[:3], *(x / norm for x in v[3:]))


def chain(transforms: Sequence[StaticTransform], source: str, target: str) -> tuple[np.ndarray, list[str]] | None:
    """The pose of frame ``target`` in frame ``source`` through the static transforms (each used
    either way), and the frames passed; None when no chain joins them. A frame given twice as a child
    keeps its last transform, as tf2 does."""
    import networkx as nx

    source, target = frame_name(source), frame_name(target)
    if source == target:
        return np.eye(4), [source]
    tree = nx.Graph()
    for t in transforms:  # later transforms of a child replace earlier ones
        for old in [e for e in tree.edges(t.child, data=True) if e[2]["child"] == t.child]:
            tree.remove_edge(old[0], old[1])
        tree.add_edge(t.parent, t.child, child=t.child, T=transform_matrix(t.translation, t.rotation))
    if source not in tree or target not in tree or not nx.has_path(tree, source, target):
        return None
    frames = nx.shortest_path(tree, source, target)
    T = np.eye(4)
    for a, b in zip(frames, frames[1:]):
        edge = tree.edges[a, b]
        step = edge["T"] if edge["child"] == b else np.linalg.inv(edge["T"])  # a -> b: down, or up
        T = T @ step
    return T, frames


@dataclass
class Extrinsic:
    """The camera's pose in the lidar's frame and where it came from."""

    parent: str  # the lidar's frame
    child: str  # the image's frame
    T: np.ndarray  # 4x4: p_parent = T @ p_child
    source: str  # "option" or "tf_static"
    frames: list[str] = field(default_factory=list)  # the chain, lidar frame first

    @property
    def translation(self) -> np.ndarray:
        return self.T[:3, 3]

    @property
    def rotation(self) -> tuple[float, float, float, float]:
        """qx, qy, qz, qw."""
        return rotation_to_quaternion(self.T[:3, :3])

    def record(self) -> dict[str, Any]:
        return {
            "parent_frame": self.parent,
            "child_frame": self.child,
            "translation": [round(float(v), 6) for v in self.translation],
            "rotation": [round(float(v), 8) for v in self.rotation],
            "source": self.source,
            "chain": list(self.frames),
        }


@dataclass
class CameraModel:
    """One camera topic's calibration (None: no CameraInfo) and extrinsic (None: none known), and why
    what is missing is missing."""

    info: CameraInfo | None = None
    extrinsic: Extrinsic | None = None
    notes: list[str] = field(default_factory=list)


def camera_model(
    topic: str,
    image_frame: str,
    lidar_frame: str,
    info: CameraInfo | None,
    transforms: Sequence[StaticTransform],
    given: Mapping[str, Sequence[float]],
    info_note: str = "",
) -> CameraModel:
    """What is known of ``topic``'s camera: the CameraInfo found for it, and its extrinsic (given, else
    chained through ``/tf_static`` from ``lidar_frame`` to ``image_frame``)."""
    model = CameraModel(info=info)
    if info is None:
        model.notes.append(info_note or f"no CameraInfo for {topic}")
    frame = frame_name(image_frame) or (info.frame_id if info is not None else "")
    lidar = frame_name(lidar_frame)
    if topic in given:
        v = given[topic]
        model.extrinsic = Extrinsic(lidar or "lidar", frame or "camera", transform_matrix(v[:3], v[3:]), "option")
        return model
    if not transforms:
        model.notes.append(f"no extrinsic for {topic}: the log has no /tf_static; give --camera-extrinsic")
        return model
    if not frame or not lidar:
        which = "image" if not frame else "lidar scans"
        model.notes.append(f"no extrinsic for {topic}: the {which} carry no frame_id; give --camera-extrinsic")
        return model
    found = chain(transforms, lidar, frame)
    if found is None:
        model.notes.append(
            f"no extrinsic for {topic}: /tf_static joins no chain from {lidar} to {frame}; give --camera-extrinsic"
        )
        return model
    T, frames = found
    model.extrinsic = Extrinsic(lidar, frame, T, "tf_static", frames)
    return model
