"""A review scene (``review.scene``) written as a Rerun recording (``.rrd``) with the Rerun SDK, to
open in the Rerun viewer (``rerun review.rrd``).

Entities (everything on the ``log_time`` timeline, stamped with the log's own times; the Rerun SDK's
own wall-clock ``log_time`` is turned off so it cannot overwrite them):

=================================== ============== =====================================================
entity                              archetype      what
=================================== ============== =====================================================
world                               ViewCoordinates the store's odometry frame (the first scan's), Z up
world/nodes/<id>                    Points3D       each node at its place, labelled, coloured by answer;
world/nodes/<id>/degraded           LineStrips3D   a black ring round a node of degraded odometry
world/edges/<kind>/<a>-<b>          LineStrips3D   each edge, traversed and proximity apart
world/routes/answers<k>/route<r>    LineStrips3D   each route of each path query's answers, labelled
world/detections/answers<k>/object<i> Boxes3D      each merged object the answers found, labelled
world/trajectory                    LineStrips3D   trajectory.tum whole: the poses the nodes use
world/trajectory_odometry           LineStrips3D   trajectory_odometry.tum whole: KISS-ICP's as registered
world/sensor, world/sensor_odometry Transform3D    the sensor's pose at every scan (both trajectories)
world/clouds/<id>                   Points3D       each node's snapshot, at the start of its first visit
camera/<camera>                     EncodedImage   each camera keyframe of the nodes (JPEG), at its stamp
=================================== ============== =====================================================

Mission data stays on the machine: the recording goes to a file sink only (no viewer is spawned, no
server is connected), and the SDK's OpenTelemetry export is switched off before it is imported (its
usage analytics live in the viewer and in Rerun's catalog client, neither of which is used here).
Writing goes to a temporary file beside the target, renamed into place when the SDK's own reader
finds it complete: a failed or interrupted export leaves no file behind.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datagraph_cli.errors import DatagraphError, InputError
from datagraph_cli.graph.store import Store
from datagraph_cli.review.files import Written, check_output, temporary_beside, write_error
from datagraph_cli.review.scene import (
    DEGRADED_COLOUR,
    OBJECT_COLOUR,
    RGBA,
    ReviewScene,
    Trajectory,
    build_scene,
    keyframes_in_time,
    read_trajectories,
)

TIMELINE = "log_time"
APPLICATION_ID = "datagraph"
INSTALL_HINT = "pip install 'datagraph[rerun]'"
NODE_RADIUS_M = 0.25
OBJECT_SIZE_M = 0.4  # the box of an object found without a size
ROUTE_LIFT_M = 0.15  # routes run this far above the edges, so both show
FLUSH_TIMEOUT_S = 600.0  # a flush that waits longer than this on the file writer is a failed write
# Environment the SDK reads once, as it is imported: no OpenTelemetry export (whatever endpoint the
# environment names for other tools) and none of its Rust log lines on stderr (its failures reach us
# as exceptions and are said in one line). A user's own RUST_LOG is kept.
SDK_ENV = {"TELEMETRY_ENABLED": "false", "RUST_LOG": "off"}


class MissingSDKError(InputError):
    """``--rerun`` without the Rerun SDK installed (the optional extra ``datagraph[rerun]``)."""


@dataclass(kw_only=True)
class RerunResult(Written):
    """What a Rerun export wrote: the file, its size, the entities, the log span they cover."""

    entities: int

    def _held(self) -> dict[str, Any]:
        return {"entities": self.entities}

    def _held_text(self) -> str:
        return f"{self.entities} entities"


def import_sdk() -> Any:
    """The ``rerun`` module, imported with ``SDK_ENV`` in force; a MissingSDKError naming the extra
    when it is not installed."""
    saved = {k: os.environ.get(k) for k in SDK_ENV}
    os.environ["TELEMETRY_ENABLED"] = SDK_ENV["TELEMETRY_ENABLED"]
    os.environ.setdefault("RUST_LOG", SDK_ENV["RUST_LOG"])
    try:
        import rerun
    except ImportError:
        raise MissingSDKError(
            f"`rerun` needs the Rerun SDK, which is not installed: {INSTALL_HINT}", param="rerun"
        ) from None
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return rerun


def check_rerun_output(output: str | os.PathLike) -> Path:
    """``output`` if an .rrd can be written there, else an InputError (nothing is written)."""
    return check_output(Path(output), ".rrd", param="rerun")


def export_rerun(
    store: str | os.PathLike | Store,
    output: str | os.PathLike,
    answers: Sequence[str | os.PathLike] = (),
    *,
    clouds: bool = True,
    images: bool = True,
) -> RerunResult:
    """Write the review of ``store`` (with the ``--json`` answers files ``answers``) to the Rerun
    recording ``output`` (see the module's entities). ``clouds``: include each node's point cloud;
    ``images``: each camera keyframe the store has.
    Bad input (no store, an answers file that is not one, an output that cannot be written, no Rerun
    SDK) is an InputError before anything is written; the file appears only when complete."""
    rr = import_sdk()
    scene = build_scene(store, answers)
    target = check_rerun_output(output)
    trajectories, skipped = read_trajectories(scene.store)
    tmp = temporary_beside(target)
    rec = rr.RecordingStream(APPLICATION_ID, send_properties=False)  # a recording id of its own
    if not rec.is_enabled():
        raise InputError("the environment turns the Rerun SDK off (RERUN=off): unset RERUN to write an .rrd")
    writer = _Writer(rr, rec, scene)
    try:
        with _file_sink(rr, rec, tmp, target):
            writer.write_all(trajectories, clouds=clouds, images=images)
        os.replace(tmp, target)
    except OSError as exc:
        raise write_error(exc, target, param="rerun") from None
    finally:
        tmp.unlink(missing_ok=True)  # ours: gone once renamed, removed when anything failed
    return RerunResult(
        output=target,
        bytes=target.stat().st_size,
        entities=len(writer.entities),
        nodes=len(scene.nodes),
        edges=len(scene.edges),
        routes=len(scene.routes),
        objects=len(scene.objects),
        clouds=writer.clouds,
        images=writer.images,
        start_ns=scene.start_ns,
        end_ns=scene.end_ns,
        skipped=skipped,
    )


@contextmanager
def _file_sink(rr: Any, rec: Any, tmp: Path, target: Path) -> Iterator[None]:
    """``rec`` streams to the file ``tmp`` while the block runs; afterwards the file is flushed,
    finished (its footer written) and checked complete with the SDK's own reader. The SDK writes
    from a thread of its own and only logs its write errors: a flush that fails or a file its reader
    cannot open is the write error said here."""
    try:
        with open(tmp, "wb"):  # the target's folder takes files (the SDK would only log that it does not)
            pass
    except OSError as exc:
        raise write_error(exc, target, param="rerun") from None
    rec.save(tmp)
    try:
        yield
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
    except RuntimeError as exc:  # the SDK's file writer stopped (the disk is full, the file went away)
        raise _incomplete(tmp, target, exc) from None
    finally:
        rec.disconnect()  # the sink is dropped: its writer finishes the file and is joined
    try:
        rr.chunk.RrdReader(tmp).store()  # reads the footer and its manifest of every chunk
    except (RuntimeError, ValueError, OSError) as exc:
        raise _incomplete(tmp, target, exc) from None


def _incomplete(tmp: Path, target: Path, exc: Exception) -> DatagraphError:
    if os.statvfs(tmp.parent).f_bavail == 0:
        return write_error(OSError(28, "no space left on the device"), target, param="rerun")
    return InputError(f"cannot write {target}: the Rerun SDK could not finish it ({exc}); choose another `rerun`")


def _rgba8(c: RGBA) -> list[int]:
    return [round(v * 255) for v in c]


class _Writer:
    """Logs the scene's marks to one RecordingStream, in log-time order within each kind. Nodes and
    edges carry their facts in their label and entity path only: the SDK's AnyValues costs more than
    the rest of a node's logging (bench/RESULTS.md), so only routes and objects, a few per answers
    file, carry them as values too."""

    def __init__(self, rr: Any, rec: Any, scene: ReviewScene) -> None:
        self.rr, self.rec, self.scene = rr, rec, scene
        self.entities: set[str] = set()
        self.clouds = self.images = 0

    def log(self, path: str, stamp_ns: int | None, *archetypes: Any) -> None:
        if stamp_ns is not None:
            self.rec.set_time(TIMELINE, timestamp=np.datetime64(stamp_ns, "ns"))
        self.rec.log(path, *archetypes, static=stamp_ns is None, strict=True)
        self.entities.add(path)

    def write_all(self, trajectories: dict[str, Trajectory], *, clouds: bool, images: bool) -> None:
        rr, scene = self.rr, self.scene
        self.rec.set_log_time_enabled(False)  # the SDK's wall clock on our timeline's name: off
        self.rec.send_recording_name(f"datagraph review: {scene.store.root.name}")
        self.rec.send_recording_start_time_nanos(scene.start_ns)
        self.log("world", None, rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        self._nodes()
        self._edges()
        self._routes()
        self._objects()
        self._trajectories(trajectories)
        if clouds:
            self._clouds()
        if images:
            self._images()

    def _nodes(self) -> None:
        rr = self.rr
        angles = np.linspace(0.0, 2.0 * np.pi, 25)
        for m in self.scene.nodes:
            path = f"world/nodes/{m.id}"
            self.log(
                path,
                m.stamp_ns,
                rr.Points3D([m.position], radii=NODE_RADIUS_M, colors=[_rgba8(m.colour)], labels=[m.label]),
            )
            if m.degraded:  # a black ring round the node
                r = 2 * NODE_RADIUS_M
                ring = np.stack(
                    [
                        m.position[0] + r * np.cos(angles),
                        m.position[1] + r * np.sin(angles),
                        np.full(25, m.position[2]),
                    ],
                    axis=1,
                )
                self.log(
                    f"{path}/degraded",
                    m.stamp_ns,
                    rr.LineStrips3D([ring], colors=[_rgba8(DEGRADED_COLOUR)], radii=rr.Radius.ui_points(3.0)),
                )

    def _edges(self) -> None:
        rr = self.rr
        for m in self.scene.edges:
            width = 3.0 if m.kind == "traversed" else 1.5
            self.log(
                f"world/edges/{m.kind}/{m.source}-{m.target}",
                m.stamp_ns,
                rr.LineStrips3D([list(m.points)], colors=[_rgba8(m.colour)], radii=rr.Radius.ui_points(width)),
            )

    def _routes(self) -> None:
        rr, scene = self.rr, self.scene
        for m in scene.routes:
            title = scene.answers[m.answers].title
            strip = [(x, y, z + ROUTE_LIFT_M) for x, y, z in m.points]
            self.log(
                f"world/routes/answers{m.answers}/route{m.route}",
                m.stamp_ns,
                rr.LineStrips3D(
                    [strip],
                    colors=[_rgba8(m.colour)],
                    radii=rr.Radius.ui_points(6.0),
                    labels=[f"route {m.route}: {title}"],
                ),
                rr.AnyValues(answers=title, route=m.route, nodes=",".join(map(str, m.nodes))),
            )

    def _objects(self) -> None:
        rr = self.rr
        for m in self.scene.objects:
            size = m.size if m.size is not None else (OBJECT_SIZE_M,) * 3
            self.log(
                f"world/detections/answers{m.answers}/object{m.index}",
                m.stamp_ns,
                rr.Boxes3D(centers=[m.position], sizes=[size], colors=[_rgba8(OBJECT_COLOUR)], labels=[m.text]),
                rr.AnyValues(label=m.label, count=f"{m.index}/{m.count}", nodes=",".join(map(str, m.nodes))),
            )

    def _trajectories(self, trajectories: dict[str, Trajectory]) -> None:
        """Each trajectory whole at its first stamp (the path is drawn all along the timeline), and the
        sensor's pose at every scan as a transform, sent as columns."""
        rr = self.rr
        sensors = {"trajectory": "world/sensor", "trajectory_odometry": "world/sensor_odometry"}
        colours = {"trajectory": (255, 255, 255, 255), "trajectory_odometry": (160, 160, 160, 200)}
        for name, tr in trajectories.items():
            if not len(tr.stamps):
                continue
            strip = rr.LineStrips3D([tr.xyz.astype(np.float32)], colors=[colours[name]], radii=rr.Radius.ui_points(1.0))
            self.log(f"world/{name}", int(tr.stamps[0]), strip)
            self.rec.send_columns(
                sensors[name],
                indexes=[rr.TimeColumn(TIMELINE, timestamp=tr.stamps.astype("datetime64[ns]"))],
                columns=rr.Transform3D.columns(translation=tr.xyz, quaternion=tr.quat),
                strict=True,
            )
            self.log(sensors[name], None, rr.TransformAxes3D(1.0))
            self.entities.add(sensors[name])

    def _clouds(self) -> None:
        """Each node's snapshot (odometry frame) at the start of its first visit, read one at a time."""
        rr, st = self.rr, self.scene.store
        for m in self.scene.nodes:
            points, _ = st.load_points(m.id)
            self.log(
                f"world/clouds/{m.id}",
                m.stamp_ns,
                rr.Points3D(np.ascontiguousarray(points, dtype=np.float32), radii=rr.Radius.ui_points(1.5)),
            )
            self.clouds += 1

    def _images(self) -> None:
        """Every node's camera keyframes, one entity per camera, in time order."""
        rr = self.rr
        for stamp, k in keyframes_in_time(self.scene.store):
            self.log(f"camera/{k.camera}", stamp, rr.EncodedImage(contents=k.read(), media_type="image/jpeg"))
            self.images += 1
