"""Plain data passed between the modules: a scan read from a log, a node snapshot, an answer and the
things it found (detections), a visit."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(slots=True)
class Scan:
    """One lidar scan as read from a log.

    stamp_ns: header stamp (sensor time), integer nanoseconds.
    points:   (N, 3) float64 in the sensor frame, invalid returns (NaN/inf/(0,0,0)) already dropped.
    times:    (N,) float64 per-point time in seconds relative to ``stamp_ns`` (may be negative),
              or an empty array when the cloud has no usable per-point time field.
    frame_id: header.frame_id.
    index:    position of the message on its topic (0-based), for error messages.
    """

    stamp_ns: int
    points: np.ndarray
    times: np.ndarray
    frame_id: str = ""
    index: int = 0


@dataclass(slots=True)
class NodeSnapshot:
    """What a backend gets for one node: its id, pose, points (odometry frame) and graph context."""

    node_id: int
    position: np.ndarray  # (3,) metres, odometry frame
    orientation: np.ndarray  # (4,) qx, qy, qz, qw
    points: np.ndarray  # (N, 3) float64, odometry frame
    content_hash: str = ""  # sha256 of the node's PLY bytes (cache key)
    extra: dict[str, Any] = field(default_factory=dict)
    images: list[KeyframeImage] = field(default_factory=list)  # its camera keyframes (store order)

    def content_key(self) -> str:
        """What the node's data hashes to for an answer cache: the PLY's sha256, with its keyframes'
        when it has any (a backend that reads images answers anew when they change)."""
        if not self.images or not self.content_hash:
            return self.content_hash
        import hashlib

        parts = [self.content_hash, *(f"{i.file}:{i.sha256}" for i in self.images)]
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()


@dataclass(frozen=True, slots=True)
class KeyframeImage:
    """One camera keyframe of a node, as a backend reads it: the JPEG (``path``; its ``sha256``, checked
    when read) and where it was taken (``stamp`` s, the robot's ``heading_deg`` in the odometry frame)."""

    path: Any  # pathlib.Path of the JPEG in the store
    file: str  # as graph.json names it (relative to the store)
    sha256: str
    width: int
    height: int
    topic: str
    camera: str
    stamp: float
    heading_deg: float
    frame_id: str = ""  # the image's header frame_id (the camera's frame in the log)
    # The robot's (lidar's) pose at the stamp, odometry frame: 4x4, or None (not known).
    pose: Any = None
    # The camera's calibration and extrinsic at this keyframe's size (``geometry.camera.CameraGeometry``),
    # or a text saying why there is none (no CameraInfo, no extrinsic ...).
    geometry: Any = None

    def read(self) -> bytes:
        """The JPEG's bytes, checked against graph.json's sha256 (StoreError otherwise: the store was
        changed after it was built)."""
        import hashlib

        from datagraph_cli.errors import StoreError

        try:
            data: bytes = self.path.read_bytes()
        except OSError as exc:
            reason = exc.strerror or exc
            raise StoreError(f"cannot read the keyframe {self.file}: {reason}; rebuild the store") from None
        if hashlib.sha256(data).hexdigest() != self.sha256:
            raise StoreError(f"the keyframe {self.file} does not match its sha256 in graph.json; rebuild the store")
        return data


MAX_LABEL_CHARS = 80  # a detection's label: a few words
MAX_EVIDENCE_CHARS = 300  # a detection's evidence: a short sentence


@dataclass(slots=True)
class Detection:
    """One thing an answer found, where a program can use it: merge it with another node's, count it,
    draw it.

    label:      what it is, in a few words ("gas cylinder", "person-sized object, lying");
    position:   [x, y, z] metres, odometry frame (the store's frame); z is the object's mid-height;
    size:       [length, width, height] metres (footprint's long side, short side, height), or None;
    confidence: 0-1, or None when the backend gives none;
    evidence:   a short text saying why;
    image:      the camera keyframe it was pointed at in (its file in the store), or None; then
    pixel:      [u, v] px in that keyframe (from its top left), and
    placed_by:  "lidar" (the node's lidar points that pixel shows) or "node" (the node's position:
                the camera's calibration or extrinsic is unknown, or no point projects there), and
    placement:  a short text saying how, or why not.
    """

    label: str
    position: list[float]
    size: list[float] | None = None
    confidence: float | None = None
    evidence: str = ""
    image: str | None = None
    pixel: list[float] | None = None
    placed_by: str | None = None
    placement: str = ""

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "label": self.label,
            "position": [round(float(c), 3) for c in self.position],
            "size": None if self.size is None else [round(float(c), 3) for c in self.size],
            "confidence": None if self.confidence is None else round(float(self.confidence), 3),
            "evidence": self.evidence,
        }
        if self.image is not None:  # a detection pointed at in a photograph says where and how placed
            out["image"] = self.image
            out["pixel"] = None if self.pixel is None else [round(float(c), 1) for c in self.pixel]
            out["placed_by"] = self.placed_by
            out["placement"] = self.placement
        return out

    @classmethod
    def from_json(cls, data: Any) -> Detection | None:
        """A detection from its ``to_json`` form (a cache entry, an answers file), or None when it is
        not one: a label, three finite coordinates, three positive finite sizes or null, a confidence
        in 0-1 or null."""
        if not isinstance(data, Mapping):
            return None
        label, evidence = data.get("label"), data.get("evidence", "")
        position, size, confidence = finite_floats(data.get("position"), 3), data.get("size"), data.get("confidence")
        if not isinstance(label, str) or not label.strip() or position is None or not isinstance(evidence, str):
            return None
        if size is not None:
            size = finite_floats(size, 3)
            if size is None or min(size) <= 0:
                return None
        if confidence is not None:
            c = finite_floats([confidence], 1)
            if c is None or not 0.0 <= c[0] <= 1.0:
                return None
            confidence = c[0]
        out = cls(label.strip()[:MAX_LABEL_CHARS], position, size, confidence, evidence[:MAX_EVIDENCE_CHARS])
        image, placed_by, placement = data.get("image"), data.get("placed_by"), data.get("placement", "")
        if isinstance(image, str) and image:
            out.image, out.pixel = image, finite_floats(data.get("pixel"), 2)
            out.placed_by = placed_by if placed_by in ("lidar", "node") else None
            out.placement = placement[:MAX_EVIDENCE_CHARS] if isinstance(placement, str) else ""
        return out


def finite_floats(value: Any, n: int) -> list[float] | None:
    """``value`` (a list or tuple) as ``n`` finite floats, or None (booleans and text are not numbers)."""
    if not isinstance(value, (list, tuple)) or len(value) != n:
        return None
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        return None
    out = [float(v) for v in value]
    return out if all(math.isfinite(v) for v in out) else None


@dataclass(slots=True)
class Answer:
    """A backend's answer for one node. ``found`` is True/False, or None when undecided; ``detections``:
    what it found, with positions (empty when it found nothing, or cannot say where)."""

    answer: str
    found: bool | None
    backend: str
    model: str
    details: dict[str, Any] = field(default_factory=dict)
    detections: list[Detection] = field(default_factory=list)


@dataclass(slots=True)
class Visit:
    """One node to ask, where it sits in the traversal (made by ``traverse``).

    hop:        edges from the start (near) or the step index along the path (path); None for the
                visits of a query over every node (``query_all``), which has no start.
    distance_m: near: shortest travel distance along edges from the start;
                path: cumulative distance along the given path up to this node;
                all: the straight distance from the ``near`` point (0 without one).
    step/route: set on path visits only (step = 0-based position on the path, route = 0-based
                route index when several routes are compared, else None).
    """

    node: int
    hop: int | None
    distance_m: float
    position: tuple[float, float, float] | None
    step: int | None = None
    route: int | None = None
