"""A review scene (``review.scene``) written as an MCAP of Foxglove's well-known protobuf schemas, to
open in Foxglove beside the original log.

Topics (every message stamped with the log's own time, written in time order):

=============================== ================ ==========================================================
topic                           schema           what
=============================== ================ ==========================================================
/datagraph/nodes                SceneUpdate      a sphere and a text label per node, coloured by answer
/datagraph/edges                SceneUpdate      a line per edge, traversed and proximity apart
/datagraph/routes               SceneUpdate      a line strip per route of each path query's answers
/datagraph/detections           SceneUpdate      a cube and a label per merged object that the answers found
/datagraph/trajectory           PosesInFrame     trajectory.tum: the poses the nodes use (optimised)
/datagraph/trajectory_odometry  PosesInFrame     trajectory_odometry.tum: KISS-ICP's poses as registered
/datagraph/clouds               PointCloud       each node's snapshot, at the start of its first visit
/datagraph/camera/<camera>      CompressedImage  each camera keyframe of the nodes (JPEG), at its own stamp
/datagraph/tf                   FrameTransforms  the sensor's pose, both trajectories, twice a second
=============================== ================ ==========================================================

Frames: everything lies in ``datagraph_map``, the store's odometry frame (the first scan's sensor
frame). ``/datagraph/tf`` ties the sensor to it: ``datagraph_sensor`` (optimised poses) and
``datagraph_sensor_odometry`` (as registered). Writing goes to a temporary file beside the target,
renamed into place at the end: a failed or interrupted export leaves no file behind.
"""

from __future__ import annotations

import heapq
import itertools
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType
from mcap_protobuf.writer import Writer

from datagraph_cli.graph.store import Store
from datagraph_cli.review.files import Written, check_output, temporary_beside, write_error
from datagraph_cli.review.scene import (
    DEGRADED_COLOUR,
    OBJECT_COLOUR,
    RGBA,
    EdgeMark,
    NodeMark,
    ObjectMark,
    ReviewScene,
    RouteMark,
    Vec3,
    build_scene,
    keyframes_in_time,
    read_trajectories,
)

MAP_FRAME = "datagraph_map"
SENSOR_FRAME = "datagraph_sensor"
SENSOR_ODOMETRY_FRAME = "datagraph_sensor_odometry"
TOPICS = {
    "nodes": "/datagraph/nodes",
    "edges": "/datagraph/edges",
    "routes": "/datagraph/routes",
    "detections": "/datagraph/detections",
    "trajectory": "/datagraph/trajectory",
    "trajectory_odometry": "/datagraph/trajectory_odometry",
    "clouds": "/datagraph/clouds",
    "tf": "/datagraph/tf",
}
CAMERA_TOPIC = "/datagraph/camera/"  # + the camera's short name (the keyframes' file names)
NODE_DIAMETER_M = 0.5
OBJECT_SIZE_M = 0.4  # the cube of an object found without a size
LABEL_LIFT_M = 0.6  # labels float this far above what they name
ROUTE_LIFT_M = 0.15  # routes run this far above the edges, so both show
TF_RATE_HZ = 2.0  # sensor transforms a second: a robot's path between two is near enough straight

Message = tuple[int, str, Any]  # (log time ns, topic, protobuf message)


@dataclass(kw_only=True)
class ExportResult(Written):
    """What an MCAP export wrote: the file, its size, the messages per topic, the log span they cover."""

    messages: dict[str, int]

    def _held(self) -> dict[str, Any]:
        return {"messages": self.messages}

    def _held_text(self) -> str:
        return f"{sum(self.messages.values())} messages"


def export_mcap(
    store: str | os.PathLike | Store,
    output: str | os.PathLike,
    answers: Sequence[str | os.PathLike] = (),
    *,
    clouds: bool = True,
    images: bool = True,
) -> ExportResult:
    """Write the review of ``store`` (with the ``--json`` answers files ``answers``) to the MCAP file
    ``output`` for Foxglove (see the module's topics). ``clouds``: include each node's point cloud;
    ``images``: each camera keyframe the store has.
    Bad input (no store, an answers file that is not one, an output that cannot be written) is an
    InputError before anything is written; the file appears only when complete."""
    scene = build_scene(store, answers)
    target = check_output(Path(output), ".mcap")
    trajectories, skipped = _read_trajectories(scene.store)
    streams: list[Iterator[Message]] = [
        _scene_updates(TOPICS["nodes"], scene.nodes, _node_entity),
        _scene_updates(TOPICS["edges"], scene.edges, _edge_entity),
        _scene_updates(TOPICS["routes"], scene.routes, lambda m: _route_entity(m, scene)),
        _scene_updates(TOPICS["detections"], scene.objects, _object_entity),
        _trajectory_messages(trajectories),
        _transform_messages(trajectories),
    ]
    if clouds:
        streams.append(_cloud_messages(scene))
    if images:
        streams.append(_image_messages(scene.store))
    tmp = temporary_beside(target)
    counts: dict[str, int] = {}
    try:
        f = open(tmp, "wb")
    except OSError as exc:
        raise write_error(exc, target) from None
    try:
        with f:
            _write(f, scene, heapq.merge(*streams, key=lambda m: m[0]), counts)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        raise write_error(exc, target) from None
    finally:
        tmp.unlink(missing_ok=True)  # ours (opened above): gone once renamed, removed when anything failed
    return ExportResult(
        output=target,
        bytes=target.stat().st_size,
        messages=counts,
        nodes=len(scene.nodes),
        edges=len(scene.edges),
        routes=len(scene.routes),
        objects=len(scene.objects),
        clouds=counts.get(TOPICS["clouds"], 0),
        images=sum(n for topic, n in counts.items() if topic.startswith(CAMERA_TOPIC)),
        start_ns=scene.start_ns,
        end_ns=scene.end_ns,
        skipped=skipped,
    )


def _write(f: Any, scene: ReviewScene, messages: Iterable[Message], counts: dict[str, int]) -> None:
    from datagraph_cli import __version__

    writer = Writer(f, compression=CompressionType.ZSTD)
    st = scene.store
    writer.add_metadata(
        "datagraph",
        {
            "datagraph_version": __version__,
            "store": str(st.root),
            "store_id": st.store_id or "",
            "log": str(st.data.graph.log.name or st.data.graph.log.path or ""),
            "log_sha256": st.data.graph.log.sha256 or "",
            "frame": MAP_FRAME,
            **{f"answers_{k}": a.title for k, a in enumerate(scene.answers)},
        },
    )
    for stamp, topic, message in messages:
        writer.write_message(topic, message, log_time=stamp, publish_time=stamp)
        counts[topic] = counts.get(topic, 0) + 1
    writer.finish()


# -- the protobuf messages -------------------------------------------------------------------------
def _stamp(ns: int) -> Any:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _colour(c: RGBA) -> Any:
    return Color(r=c[0], g=c[1], b=c[2], a=c[3])


def _pose(p: Vec3 = (0.0, 0.0, 0.0), q: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)) -> Any:
    return Pose(
        position=Vector3(x=p[0], y=p[1], z=p[2]),
        orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
    )


def _point(p: Vec3, lift: float = 0.0) -> Any:
    return Point3(x=p[0], y=p[1], z=p[2] + lift)


def _label(p: Vec3, text: str, lift: float = LABEL_LIFT_M) -> Any:
    return TextPrimitive(
        pose=_pose((p[0], p[1], p[2] + lift)),
        billboard=True,
        font_size=14.0,
        scale_invariant=True,
        color=_colour((1.0, 1.0, 1.0, 1.0)),
        text=text,
    )


def _entity(entity_id: str, stamp_ns: int, metadata: dict[str, str], **primitives: Any) -> Any:
    return SceneEntity(
        timestamp=_stamp(stamp_ns),
        frame_id=MAP_FRAME,
        id=entity_id,
        metadata=[KeyValuePair(key=k, value=v) for k, v in metadata.items()],
        **primitives,
    )


def _scene_updates(topic: str, marks: Sequence[Any], entity: Callable[[Any], Any]) -> Iterator[Message]:
    """One SceneUpdate per stamp, holding the entities of the marks that appear then (marks in stamp order)."""
    for stamp, group in itertools.groupby(marks, key=lambda m: m.stamp_ns):
        yield stamp, topic, SceneUpdate(entities=[entity(m) for m in group])


def _node_entity(m: NodeMark) -> Any:
    size = Vector3(x=NODE_DIAMETER_M, y=NODE_DIAMETER_M, z=NODE_DIAMETER_M)
    lines = []
    if m.degraded:  # a black ring around the sphere
        angles = np.linspace(0.0, 2.0 * np.pi, 25)
        r = NODE_DIAMETER_M
        ring = [_point((m.position[0] + r * np.cos(a), m.position[1] + r * np.sin(a), m.position[2])) for a in angles]
        lines.append(
            LinePrimitive(
                type=LinePrimitive.LINE_STRIP,
                thickness=4.0,
                scale_invariant=True,
                points=ring,
                color=_colour(DEGRADED_COLOUR),
            )
        )
    metadata = {"node": str(m.id), "status": m.status, "degraded": str(m.degraded).lower(), "visits": str(m.visits)}
    return _entity(
        f"node/{m.id}",
        m.stamp_ns,
        metadata,
        spheres=[SpherePrimitive(pose=_pose(m.position), size=size, color=_colour(m.colour))],
        texts=[_label(m.position, m.label)],
        lines=lines,
    )


def _edge_entity(m: EdgeMark) -> Any:
    line = LinePrimitive(
        type=LinePrimitive.LINE_LIST,
        thickness=3.0 if m.kind == "traversed" else 1.5,
        scale_invariant=True,
        points=[_point(p) for p in m.points],
        color=_colour(m.colour),
    )
    metadata = {"kind": m.kind, "distance_m": f"{m.distance_m:.3f}"}
    return _entity(f"edge/{m.kind}/{m.source}-{m.target}", m.stamp_ns, metadata, lines=[line])


def _route_entity(m: RouteMark, scene: ReviewScene) -> Any:
    line = LinePrimitive(
        type=LinePrimitive.LINE_STRIP,
        thickness=6.0,
        scale_invariant=True,
        points=[_point(p, ROUTE_LIFT_M) for p in m.points],
        color=_colour(m.colour),
    )
    title = scene.answers[m.answers].title
    metadata = {"answers": title, "route": str(m.route), "nodes": ",".join(map(str, m.nodes))}
    text = _label(m.points[0], f"route {m.route}: {title}", lift=LABEL_LIFT_M + 0.4)
    return _entity(f"answers{m.answers}/route{m.route}", m.stamp_ns, metadata, lines=[line], texts=[text])


def _object_entity(m: ObjectMark) -> Any:
    sx, sy, sz = m.size if m.size is not None else (OBJECT_SIZE_M,) * 3
    cube = CubePrimitive(pose=_pose(m.position), size=Vector3(x=sx, y=sy, z=sz), color=_colour(OBJECT_COLOUR))
    metadata = {"label": m.label, "count": f"{m.index}/{m.count}", "nodes": ",".join(map(str, m.nodes))}
    text = _label(m.position, m.text, lift=sz / 2 + 0.3)
    return _entity(f"answers{m.answers}/object{m.index}", m.stamp_ns, metadata, cubes=[cube], texts=[text])


@dataclass(frozen=True)
class Trajectory:
    """A trajectory's poses as plain lists (protobuf takes Python floats fastest)."""

    stamps: list[int]  # ns
    xyz: list[list[float]]
    quat: list[list[float]]  # qx qy qz qw


def _read_trajectories(st: Store) -> tuple[dict[str, Trajectory], list[str]]:
    trajectories, skipped = read_trajectories(st)
    out = {name: Trajectory(t.stamps.tolist(), t.xyz.tolist(), t.quat.tolist()) for name, t in trajectories.items()}
    return out, skipped


# The two messages below hold one pose per scan: they are filled in place (``add()``), in one protobuf
# arena, rather than built from a Pose message per scan (an arena each, ~1.5 kB a pose).
def _set_pose(pose: Any, xyz: list[float], q: list[float]) -> None:
    pose.position.x, pose.position.y, pose.position.z = xyz
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q


def _trajectory_messages(trajectories: dict[str, Trajectory]) -> Iterator[Message]:
    """Each trajectory whole, once, at its first stamp: the path is drawn all along the timeline."""
    for name, tr in trajectories.items():
        if not tr.stamps:
            continue
        msg = PosesInFrame(timestamp=_stamp(tr.stamps[0]), frame_id=MAP_FRAME)
        for xyz, q in zip(tr.xyz, tr.quat):
            _set_pose(msg.poses.add(), xyz, q)
        yield tr.stamps[0], TOPICS[name], msg


def _paced(stamps: list[int], period_ns: int) -> list[int]:
    """Indices of the stamps kept at one per ``period_ns``: the first, each one at least ``period_ns``
    after the last kept, and the last."""
    keep: list[int] = []
    for i, t in enumerate(stamps):
        if not keep or t - stamps[keep[-1]] >= period_ns or i == len(stamps) - 1:
            keep.append(i)
    return keep


def _transform_messages(trajectories: dict[str, Trajectory]) -> Iterator[Message]:
    """The sensor's pose at the scans, ``TF_RATE_HZ`` of them a second (Foxglove interpolates between
    transforms; every scan's pose is in the PosesInFrame): one FrameTransforms per stamp, both
    trajectories' poses in it."""
    frames = {"trajectory": SENSOR_FRAME, "trajectory_odometry": SENSOR_ODOMETRY_FRAME}
    period = int(1e9 / TF_RATE_HZ)

    def rows(child: str, tr: Trajectory) -> Iterator[tuple[int, str, list[float], list[float]]]:
        for i in _paced(tr.stamps, period):
            yield tr.stamps[i], child, tr.xyz[i], tr.quat[i]

    per_file = [rows(frames[name], tr) for name, tr in trajectories.items()]
    for stamp, group in itertools.groupby(heapq.merge(*per_file), key=lambda r: r[0]):
        msg = FrameTransforms()
        for _, child, xyz, q in group:
            tf = msg.transforms.add()
            tf.timestamp.seconds, tf.timestamp.nanos = divmod(stamp, 1_000_000_000)
            tf.parent_frame_id, tf.child_frame_id = MAP_FRAME, child
            tf.translation.x, tf.translation.y, tf.translation.z = xyz
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q
        yield stamp, TOPICS["tf"], msg


def _cloud_messages(scene: ReviewScene) -> Iterator[Message]:
    """Each node's snapshot (odometry frame) at the start of its first visit, read one at a time."""
    for m in scene.nodes:
        # New field messages for every cloud: a submessage shared between messages would fuse their
        # protobuf (upb) arenas, and every cloud written would stay in memory as long as it lives.
        fields = [
            PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32) for i, n in enumerate("xyz")
        ]
        points, _ = scene.store.load_points(m.id)
        yield (
            m.stamp_ns,
            TOPICS["clouds"],
            PointCloud(
                timestamp=_stamp(m.stamp_ns),
                frame_id=MAP_FRAME,
                pose=_pose(),
                point_stride=12,
                fields=fields,
                data=np.ascontiguousarray(points, dtype="<f4").tobytes(),
            ),
        )


def _image_messages(st: Store) -> Iterator[Message]:
    """Every node's camera keyframes, one topic per camera, in time order."""
    for stamp, k in keyframes_in_time(st):
        frame = k.frame_id or SENSOR_FRAME
        yield (
            stamp,
            CAMERA_TOPIC + k.camera,
            CompressedImage(timestamp=_stamp(stamp), frame_id=frame, data=k.read(), format="jpeg"),
        )
