"""Plain data passed between the modules: a scan read from a log, a node snapshot, an answer, a visit."""

from __future__ import annotations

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


@dataclass(slots=True)
class Answer:
    """A backend's answer for one node. ``found`` is True/False, or None when undecided."""

    answer: str
    found: bool | None
    backend: str
    model: str
    details: dict[str, Any] = field(default_factory=dict)


@dataclass(slots=True)
class Visit:
    """One node to ask, where it sits in the traversal (made by ``traverse``).

    hop:        edges from the start (near) or the step index along the path (path).
    distance_m: near: shortest travel distance along edges from the start;
                path: cumulative distance along the given path up to this node.
    step/route: set on path visits only (step = 0-based position on the path, route = 0-based
                route index when several routes are compared, else None).
    """

    node: int
    hop: int
    distance_m: float
    position: tuple[float, float, float] | None
    step: int | None = None
    route: int | None = None
