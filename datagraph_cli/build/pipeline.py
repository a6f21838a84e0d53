"""The build pipeline: four named stages, each with a typed result.

1. ``read_and_register``: read the log's scans and register them with KISS-ICP -> ``Trajectory``;
2. ``close_loops``: close loops (map-closures + gtsam) and correct every pose -> ``ClosedLoops``, then
   ``repair_degraded``: re-register each degraded span onto the trusted map around it (``build.repair``);
3. ``segment``: cut the final trajectory into places and join them -> ``Places``;
4. ``write_store``: the trajectories and graph.json (``graph_json``) -> the store.

With loop closure (the default) the places are cut from the optimised trajectory: stage 1 feeds the
loop closer and spools the keyframes; stage 2 solves the pose graph; stage 3 replays the spooled
keyframes into the segmenter at their corrected (and repaired) poses. Without it, stage 1 hands each registered scan
to the segmenter at once, stage 2 keeps the poses as registered and stage 3 only settles the places.
What the build warns about is collected in a ``BuildReport`` (``BuildResult.warnings``).
Between stages 3 and 4, each camera topic is read once and every node keeps its keyframes
(``build.camera``): they need the final trajectory and the places' visits.
"""

from __future__ import annotations

import contextlib
import hashlib
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from datagraph_cli import __version__
from datagraph_cli.blas import single_thread as single_thread_blas
from datagraph_cli.build.camera import (
    CameraConfig,
    CameraResult,
    check_extrinsic_topics,
    collect_keyframes,
    lidar_pictures,
)
from datagraph_cli.build.health import OdometryHealth, Span
from datagraph_cli.build.loop_closure import LoopCloser, LoopClosureConfig
from datagraph_cli.build.odometry import (
    MAX_POINT_TIME_S,
    NUMPY_DESKEW_FROM,
    Odometry,
    OdometryConfig,
    OdometryStats,
    Registered,
)
from datagraph_cli.build.places import Place, SegmentConfig, Segmenter
from datagraph_cli.build.repair import SpanRepair, repair_spans
from datagraph_cli.build.spool import KeyframeSpool
from datagraph_cli.build.stages import Background, InOrder, ReadAhead, prefetch
from datagraph_cli.errors import LogError
from datagraph_cli.formats.graph import (
    FORMAT_VERSION,
    CameraRecord,
    CameraTopicRecord,
    EdgeRecord,
    FramesRecord,
    GraphFile,
    KissIcpRecord,
    LogRecord,
    LoopClosureRecord,
    NodeRecord,
    OdometryHealthRecord,
    OdometryRecord,
    Provenance,
    ScanCounts,
    SegmentationRecord,
)
from datagraph_cli.graph.writer import StoreWriter
from datagraph_cli.io.logs import LogReader, log_fingerprint, open_log
from datagraph_cli.io.trajectory import rotation_to_quaternion, write_kitti, write_tum
from datagraph_cli.types import Scan

FRAMES = {
    "odometry_frame": "the sensor frame of the first registered scan (x forward, y left, z up for a level lidar)",
    "node_position": "sensor position of the member scan nearest the centre of the node's scans, "
    "odometry frame, metres",
    "node_orientation": "quaternion qx qy qz qw of that scan, odometry frame",
    "node_anchor_position": "sensor position of the scan that opened the node (the reference for joining it)",
    "ply": "points in the odometry frame, metres",
    "trajectory_stamps": "time of the latest point of each scan (KISS-ICP deskews to the scan's end); "
    "the header stamp when the scan has no per-point time",
    "trajectories": "trajectory.tum/.kitti: the poses the nodes use (after loop closure when it is on); "
    "trajectory_odometry.tum: KISS-ICP's poses as registered",
}


class BuildConfig(BaseModel):
    """Everything ``datagraph build`` can be told; the CLI only fills this in."""

    topic: str | None = Field(default=None, description="PointCloud2 topic; default: the only one in the log")
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    segment: SegmentConfig = Field(default_factory=SegmentConfig)
    loop_closure: LoopClosureConfig = Field(default_factory=LoopClosureConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    # Off by default: KISS-ICP's TBB threads keep every core of a small machine busy and the helper
    # threads' Python work contends for the GIL, so overlapping pays only where cores are spare
    # (bench/bench_build.py measures both ways).
    overlap: bool = Field(
        default=False,
        description="read+decode ahead and segment on two helper threads beside "
        "registration (for machines with cores to spare); False: on the caller's "
        "thread, segmenting in batches",
    )
    strict: bool = Field(
        default=False, description="fail (no store) where the build would warn that loop closures were dropped"
    )


@dataclass
class BuildResult:
    store: Path
    nodes: int
    edges: int
    scans_read: int
    scans_registered: int
    path_length_m: float
    truncated: bool
    loop_closures: int | None = None  # closures accepted; None: loop closure was off
    keyframes: int | None = None  # camera keyframes written; None: no camera topic was read
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


@dataclass
class BuildReport:
    """The warnings of one build, in the order found; each is also passed to ``on_warning`` at once
    (the CLI prints it while the build goes on)."""

    on_warning: Callable[[str], None] | None = None
    warnings: list[str] = field(default_factory=list)

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        if self.on_warning is not None:
            self.on_warning(message)


@dataclass
class Trajectory:
    """Stage 1's result: each registered scan's pose time and KISS-ICP pose, as registered."""

    stamps: list[int]  # ns: the time of each scan's latest point (``FRAMES["trajectory_stamps"]``)
    poses: np.ndarray  # (N, 4, 4), odometry frame
    scans_read: int

    def stamp_array(self) -> np.ndarray:
        return np.array(self.stamps, dtype=np.int64)


@dataclass
class ClosedLoops:
    """Stage 2's result: the poses the places are cut from, and the store's ``loop_closure`` record."""

    poses: np.ndarray  # (N, 4, 4): the odometry corrected by the pose graph (as registered when off)
    record: LoopClosureRecord
    repairs: list[SpanRepair] = field(default_factory=list)  # each degraded span's repair (loop closure on)

    @property
    def accepted(self) -> int | None:
        """Loop closures accepted; None when loop closure was off."""
        return self.record.accepted

    @property
    def largest_correction(self) -> tuple[float, float]:
        """(m, deg): the largest correction of a local map's anchor (0, 0 when off)."""
        return self.record.largest_correction_m or 0.0, self.record.largest_correction_deg or 0.0

    @property
    def path_length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.poses[:, :3, 3], axis=0), axis=1).sum())


Edge = tuple[int, int, float, str]  # (u, v, distance_m, kind)


@dataclass
class Places:
    """Stage 3's result: the places (their PLY files written under ``root``) and the edges."""

    places: list[Place]
    plys: list[str]  # each place's PLY, relative to ``root``
    edges: list[Edge]
    sensor_height_m: float | None
    root: Path


@dataclass
class BuildRecord:
    """Everything graph.json records of one build: the log, the settings, and each stage's result."""

    log: Path
    log_sha256: str
    topic: str
    truncated: bool
    config: BuildConfig
    trajectory: Trajectory
    closed: ClosedLoops
    places: Places
    odometry_stats: dict[str, int]
    unread_time_fields: list[str]
    reader_stats: dict[str, Any]
    odometry_health: OdometryHealthRecord
    degraded: list[Span]
    cameras: CameraResult | None = None  # None: no camera topic read


def default_store_path(log: str | Path) -> Path:
    """``<log stem>.datagraph`` in the working directory (a bag folder's name for a folder)."""
    p = Path(log)
    return Path.cwd() / f"{p.stem if p.is_file() else p.name}.datagraph"


def build_datagraph(
    log: str | Path,
    out: str | Path | None = None,
    config: BuildConfig | None = None,
    *,
    force: bool = False,
    on_progress: Callable[[int, int | None], None] | None = None,
    on_warning: Callable[[str], None] | None = None,
) -> BuildResult:
    """Build a datagraph store from a lidar log. Returns a summary; raises DatagraphError on bad input.

    ``on_progress(scans_done, scans_total_or_None)`` is called after every scan (on the caller's thread).
    ``on_warning(message)`` for each warning as it is found (all of them: ``BuildResult.warnings``).
    ``timings``: seconds spent reading+decoding, registering, segmenting (each on its own thread with
    ``overlap``, so they can add up to more than ``total``), closing loops, repairing degraded spans
    (``repair``; ``repair_cpu``: its CPU seconds, every thread), writing the graph, and the caller's
    thread waiting on the other two (``wait``).
    """
    config = config or BuildConfig()
    log = Path(log)
    out = Path(out) if out is not None else default_store_path(log)
    report = BuildReport(on_warning)
    timings = dict.fromkeys(
        ("decode", "register", "segment", "loop_closure", "repair", "repair_cpu", "camera", "write", "wait"), 0.0
    )
    t_start = time.perf_counter()
    with open_log(log) as reader:
        # The log's sha256 (provenance) on a lowest-priority thread: it runs when KISS-ICP leaves a core
        # idle instead of adding its reads to the build's own (hashlib and file reads release the GIL).
        fingerprint = Background(log_fingerprint, log, nice=19, name="datagraph-fingerprint")
        topic = reader.select_topic(config.topic)
        cameras = reader.select_cameras(config.camera.topics) if config.camera.enabled else []
        if config.camera.topics is None:  # every image topic: a lidar's own pictures are no camera
            cameras = _without_lidar_pictures(reader, cameras, config.camera, report)
        if cameras:
            check_extrinsic_topics(config.camera, cameras)
        total = reader.scan_count(topic)
        # BLAS on one thread: KISS-ICP's TBB pool has the cores, and with overlap two threads call BLAS.
        with StoreWriter(out, force=force) as writer, single_thread_blas():
            seg = Segmenter(config.segment, writer.nodes_dir)
            odom, health = Odometry(config.odometry), OdometryHealth()
            scans = _Scans(reader, log, topic, total, config.overlap, on_progress)
            if config.loop_closure.enabled:
                trajectory, closed = _with_loop_closure(scans, config, odom, health, seg, writer.tmp, timings, report)
            else:
                trajectory = _without_loop_closure(scans, config, odom, health, seg, timings)
                closed = ClosedLoops(trajectory.poses, LoopClosureRecord(enabled=False))
            places = segment(seg)
            camera_result = None
            if cameras:
                with _timed(timings, "camera"):
                    camera_result = collect_keyframes(
                        reader,
                        cameras,
                        config.camera,
                        trajectory.stamp_array(),
                        closed.poses,
                        places.places,
                        writer.tmp,
                        lidar_frame=scans.frame_id,
                        clouds=[places.root / ply for ply in places.plys],
                    )
                _warn_cameras(report, camera_result)
            t_write = time.perf_counter()
            record = BuildRecord(
                log=log,
                log_sha256=fingerprint.result(),
                topic=topic,
                truncated=reader.truncated,
                config=config,
                trajectory=trajectory,
                closed=closed,
                places=places,
                odometry_stats=asdict(odom.stats),
                unread_time_fields=list(reader.stats.unread_time_fields),
                reader_stats=_reader_stats(reader),
                odometry_health=health.record(
                    trajectory.stamps[0],
                    *closed.largest_correction,
                    [r.record(trajectory.stamps[0]) for r in closed.repairs],
                ),
                degraded=health.spans(),
                cameras=camera_result,
            )
            _warn(report, record, reader.truncation)
            graph = write_store(writer.tmp, record)
            timings["write"] = time.perf_counter() - t_write
            writer.commit(graph)
    timings["total"] = time.perf_counter() - t_start
    return BuildResult(
        store=out,
        nodes=len(record.places.places),
        edges=len(record.places.edges),
        scans_read=trajectory.scans_read,
        scans_registered=len(trajectory.stamps),
        path_length_m=closed.path_length_m,
        truncated=record.truncated,
        loop_closures=closed.accepted,
        keyframes=camera_result.total if camera_result is not None else None,
        timings=timings,
        warnings=report.warnings,
    )


@contextlib.contextmanager
def _timed(timings: dict[str, float], key: str) -> Iterator[None]:
    t = time.perf_counter()
    try:
        yield
    finally:
        timings[key] += time.perf_counter() - t


def _with_loop_closure(
    scans: _Scans,
    config: BuildConfig,
    odom: Odometry,
    health: OdometryHealth,
    seg: Segmenter,
    tmp: Path,
    timings: dict[str, float],
    report: BuildReport,
) -> tuple[Trajectory, ClosedLoops]:
    """Stages 1-3 with loop closure: register while feeding the loop closer and the keyframe spool,
    close the loops, then replay the keyframes into the places at their corrected poses."""
    sc = config.segment
    closer = LoopCloser(config.loop_closure, config.odometry.max_threads, tmp)
    with (
        contextlib.closing(closer),
        KeyframeSpool(
            tmp / "keyframes.spool",
            distance=sc.keyframe_distance / 2,
            angle_deg=sc.keyframe_angle / 2,
            reach=max(sc.snapshot_radius, seg.map.OBSERVE_RANGE) + 1.0,
            voxel=sc.node_voxel,
            thin_at=seg.THIN_AT,
        ) as spool,
    ):

        def keep(index: int, reg: Registered) -> None:  # the places wait for the final poses
            closer.add(reg.stamp_ns, reg.pose, reg.points)
            spool.add(index, reg.pose, reg.points)

        trajectory = read_and_register(scans, odom, health, keep, timings, then_timing="loop_closure")
        with _timed(timings, "loop_closure"):
            closed = close_loops(closer, trajectory, health)
        closer.report(report.warn, strict=config.strict)  # closures dropped as implausible: said, or refused
        cpu = time.process_time()
        with _timed(timings, "repair"):
            closed = repair_degraded(closed, trajectory, health, spool)
        timings["repair_cpu"] = time.process_time() - cpu
        with _timed(timings, "segment"):
            # The free-space map only from scans outside the degraded spans.
            trusted = ~health.inside(trajectory.stamp_array())
            kept = spool.replay(len(trajectory.stamps))
            for stamp, pose, points, ok in zip(trajectory.stamps, closed.poses, kept, trusted):
                seg.add(stamp, pose, points, map_trusted=bool(ok))
    return trajectory, closed


def _without_loop_closure(
    scans: _Scans,
    config: BuildConfig,
    odom: Odometry,
    health: OdometryHealth,
    seg: Segmenter,
    timings: dict[str, float],
) -> Trajectory:
    """Stage 1 without loop closure, each registered scan segmented as it comes (stage 3's work, at
    the poses as registered)."""
    # Inline, scans are segmented in batches (up to 64 scans or 1M points, 24 MB): KISS-ICP then
    # registers scans back to back with its caches and TBB threads warm, and segmentation runs with its
    # own data warm. With ``overlap``, on a thread of its own beside registration.
    places = InOrder(
        seg.add, depth=8 if config.overlap else 0, batch=64, batch_size=1_000_000, name="datagraph-segment"
    )
    with contextlib.closing(places):

        def submit(index: int, reg: Registered) -> None:
            places.submit(reg.stamp_ns, reg.pose, reg.points, size=len(reg.points))

        trajectory = read_and_register(scans, odom, health, submit, timings, then_timing="wait")
        with _timed(timings, "wait"):
            places.join()
    timings["segment"] = places.busy
    if not config.overlap:  # inline: the segmenting was counted as waiting too
        timings["wait"] -= places.busy
    return trajectory


@dataclass
class _Scans:
    """Where stage 1 reads from and whom it tells."""

    reader: LogReader
    log: Path
    topic: str
    total: int | None
    overlap: bool
    on_progress: Callable[[int, int | None], None] | None
    frame_id: str = ""  # the first scan's header frame_id: the lidar's frame


def read_and_register(
    scans: _Scans,
    odom: Odometry,
    health: OdometryHealth,
    then: Callable[[int, Registered], None],
    timings: dict[str, float],
    *,
    then_timing: str,
) -> Trajectory:
    """Stage 1: read every scan of the topic, register it, and pass each registered scan on with its
    index (``then``, timed as ``timings[then_timing]``). Raises LogError when no scan was registered.

    Three steps in order (read scan -> register -> ``then``); with ``overlap`` reading runs on its own
    thread beside registration (KISS-ICP's binding keeps the GIL while it registers, so that gains only
    where cores are spare)."""
    reader = scans.reader
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    read = 0
    source = ReadAhead(_flag_time_spikes(reader.scans(scans.topic)), depth=4 if scans.overlap else 0)
    with contextlib.closing(source):
        while True:
            with _timed(timings, "wait"):
                scan, spike = next(source, (None, False))
            if scan is None:
                break
            read += 1
            scans.frame_id = scans.frame_id or scan.frame_id
            if not reader.read_ahead and len(scan.points) >= NUMPY_DESKEW_FROM:
                # Dense scans: their chunks' decompression is worth a thread, and there is a core for it
                # while this one deskews in numpy. Sparse scans are deskewed by KISS-ICP's TBB pool on
                # every core, where that thread would only contend. So: read ahead from the first dense
                # scan on.
                reader.read_ahead_with(prefetch)
            with _timed(timings, "register"):
                # A scan stamped far ahead of its neighbours (a clock glitch): skip it, or every later
                # scan would look out of time order.
                reg = None if spike else odom.register(scan)
                if spike:
                    odom.stats.skipped_out_of_order += 1
            with _timed(timings, then_timing):
                if reg is not None:
                    if reg.deviation is not None:
                        health.scan(reg.stamp_ns, reg.deviation)
                    then(len(poses), reg)
                    stamps.append(reg.stamp_ns)
                    poses.append(reg.pose)
            if scans.on_progress:
                scans.on_progress(read, scans.total)
    timings["decode"] = source.busy
    if not scans.overlap:  # inline: the reading was counted as waiting too
        timings["wait"] -= source.busy
    if not poses:
        raise _nothing_registered(scans, read, odom.stats)
    return Trajectory(stamps, np.stack(poses), read)


def _nothing_registered(scans: _Scans, read: int, stats: OdometryStats) -> LogError:
    """Why no scan could be registered: a damaged log, scans that fail to decode, or scans that are no
    lidar sweeps."""
    reader, log, topic = scans.reader, scans.log, scans.topic
    if not read and (reader.skipped_chunks or reader.truncated):
        damage = (
            f"{len(reader.skipped_chunks)} unreadable chunk(s) skipped (first: {reader.skipped_chunks[0]})"
            if reader.skipped_chunks
            else reader.truncation
        )
        return LogError(f"no scan of {topic} in {log} could be read: {damage}; the log is damaged")
    if not read and reader.stats.failures:
        first = reader.stats.failures[0]
        return LogError(
            f"no scan of {topic} in {log} could be decoded: {len(reader.stats.failures)} message(s) "
            f"failed (first: message {first.index}: {first.reason})"
        )
    if not read and reader.stats.empty:
        return LogError(
            f"no scan of {topic} in {log} has a point: all {len(reader.stats.empty)} scan(s) are empty (every "
            "point NaN, infinite or 0, 0, 0); the lidar returned nothing"
        )
    return LogError(
        f"no scan of {topic} in {log} could be registered ({read} read, "
        f"{stats.skipped_too_few_points} with too few points); is this the lidar topic?"
    )


def close_loops(closer: LoopCloser, trajectory: Trajectory, health: OdometryHealth) -> ClosedLoops:
    """Stage 2: close the last local map, correct every pose by the optimised pose graph, and give the
    local maps' corrections to the odometry health (a large one marks a degraded span)."""
    closer.finish()
    poses = closer.corrected(trajectory.stamp_array(), trajectory.poses)
    health.local_maps([m.anchor_stamp for m in closer.maps], [m.anchor for m in closer.maps], closer.estimates)
    return ClosedLoops(poses, closer.record())


def repair_degraded(
    closed: ClosedLoops, trajectory: Trajectory, health: OdometryHealth, spool: KeyframeSpool
) -> ClosedLoops:
    """Stage 2's end: each degraded span re-registered onto the trusted map around it (``build.repair``);
    a span repaired is no longer degraded (``health.repaired``), its scans' poses are the repaired ones."""
    spans = health.found()
    if not spans:
        return closed
    poses, repairs = repair_spans(spans, trajectory.stamp_array(), closed.poses, spool)
    for r in repairs:
        if r.repaired:
            health.repaired(r.span)
    return ClosedLoops(poses, closed.record, repairs)


def segment(seg: Segmenter) -> Places:
    """Stage 3's end: every place flushed to its PLY and settled on its representative pose, and the
    edges between them."""
    edges = seg.finish()
    return Places(
        places=seg.places,
        plys=[seg.ply_name(p.id) for p in seg.places],
        edges=edges,
        sensor_height_m=seg.map.sensor_height(),
        root=seg.nodes_dir.parent,
    )


def _warn(report: BuildReport, record: BuildRecord, truncation: str) -> None:
    """What the user should know about the data the store was built from, as the store records it: a
    cut or damaged log, scans that could not be used or deskewed, and where the odometry degraded."""
    topic, rs, stats = record.topic, record.reader_stats, record.odometry_stats
    if record.truncated:
        report.warn(f"{truncation}: built from the {record.trajectory.scans_read} complete scans before the cut")
    if rs["skipped_chunks"]:
        report.warn(
            f"{rs['skipped_chunks']} unreadable chunk(s) of {record.log.name} were skipped with the scans in "
            f"them ({'; '.join(rs['skipped_chunk_examples'])}"
            f"{'; ...' if rs['skipped_chunks'] > len(rs['skipped_chunk_examples']) else ''})"
        )
    if record.unread_time_fields and record.config.odometry.deskew:
        report.warn(
            f"scans on {topic} have field(s) that look like per-point times but are not read: "
            f"{', '.join(record.unread_time_fields)}; those scans are not deskewed (datagraph reads "
            "t/time/timestamp/timestamps/offset_time, or seconds + nanoseconds such as time_sec + time_nsec)"
        )
    if rs["decode_failures"]:
        first = rs["decode_failure_examples"][0]
        report.warn(
            f"{rs['decode_failures']} message(s) on {topic} failed to decode and were skipped "
            f"(first: message {first['index']}: {first['reason']})"
        )
    if rs["empty_scans"]:
        report.warn(f"{rs['empty_scans']} scan(s) on {topic} had no valid point and were skipped")
    if stats["no_deskew_absurd_times"]:
        report.warn(
            f"{stats['no_deskew_absurd_times']} scan(s) on {topic} have per-point times more than "
            f"{MAX_POINT_TIME_S:g} s from their stamp and were registered without deskew"
        )
    too_few, out_of_order = stats["skipped_too_few_points"], stats["skipped_out_of_order"]
    duplicate = stats["skipped_duplicate"]
    if too_few + out_of_order + duplicate:
        report.warn(
            f"{too_few + out_of_order + duplicate} scan(s) skipped: {too_few} with too few points, "
            f"{out_of_order} out of time order"
            + (f", {duplicate} duplicated (the stamp of the scan before again)" if duplicate else "")
        )
    start = record.trajectory.stamps[0]
    not_repaired = {(r.span.t0, r.span.t1): r.why for r in record.closed.repairs if not r.repaired}
    for s in record.degraded:
        why = not_repaired.get((s.t0, s.t1))
        report.warn(
            f"odometry degraded from {(s.t0 - start) / 1e9:.1f} s to {(s.t1 - start) / 1e9:.1f} s "
            f"into the log ({'; '.join(s.reasons)}): nodes built from those scans are marked degraded"
            + (f" (not repaired: {why})" if why else "")
        )
    for r in record.closed.repairs:
        if r.repaired:
            report.warn(
                f"odometry repaired from {(r.span.t0 - start) / 1e9:.1f} s to {(r.span.t1 - start) / 1e9:.1f} s "
                f"into the log ({'; '.join(r.span.reasons)}): its {r.scans} kept scan(s) fit the trusted map "
                f"around it after at most {r.largest_correction_m:.2f} m / {r.largest_correction_deg:.1f} deg; "
                "their poses are re-registered and their nodes are not marked degraded"
            )


def _without_lidar_pictures(
    reader: LogReader, topics: list[str], config: CameraConfig, report: BuildReport
) -> list[str]:
    """``topics`` without the spinning lidar's own pictures (``camera.lidar_pictures``), said in one
    line; a topic given an extrinsic is kept (the user named it)."""
    left_out = {t: size for t, size in lidar_pictures(reader, topics).items() if t not in config.extrinsics}
    if left_out:
        listed = ", ".join(f"{t} ({w} x {h})" for t, (w, h) in left_out.items())
        report.warn(
            f"image topics left out: {listed}: a spinning lidar's range or intensity pictures (a row per "
            "beam), not a camera's; name one with --camera to keep it"
        )
    return [t for t in topics if t not in left_out]


def _warn_cameras(report: BuildReport, cameras: CameraResult) -> None:
    """A camera topic that gave no keyframe, or whose images failed to decode, is said."""
    for t in cameras.topics:
        if t.decode_failures:
            report.warn(
                f"{t.decode_failures} image(s) on {t.topic} failed to decode and were skipped "
                f"(first: {t.first_failure})"
            )
        if not t.keyframes:
            why = (
                "it has no image"
                if not t.images
                else f"none of its {t.images} image(s) was stamped while the robot was in a node "
                f"({t.outside_trajectory} outside the trajectory's time)"
            )
            report.warn(f"camera topic {t.topic} gave no keyframe: {why}")
        model = cameras.models.get(t.topic)
        if t.keyframes and model is not None and model.notes:
            report.warn(
                f"camera topic {t.topic}: {'; '.join(model.notes)}: what a model points at in its images keeps "
                "the node's position"
            )


def write_store(folder: Path, record: BuildRecord) -> GraphFile:
    """Stage 4: the trajectories into ``folder`` (the store being written); returns its graph.json."""
    stamps = record.trajectory.stamp_array()
    write_tum(folder / "trajectory.tum", stamps, record.closed.poses)
    write_kitti(folder / "trajectory.kitti", record.closed.poses)
    write_tum(folder / "trajectory_odometry.tum", stamps, record.trajectory.poses)
    return graph_json(record)


def _flag_time_spikes(scans: Iterator[Scan]) -> Iterator[tuple[Scan, bool]]:
    """(scan, is_spike) with one scan of lookahead. A spike is a scan stamped later than the scan after
    it while that next scan is still in order with the scans before: dropping the spike restores the
    order. (A scan stamped too EARLY is caught by ``Odometry.register``'s out-of-order check.)"""
    last: int | None = None  # stamp of the last scan passed on as good
    pending = next(scans, None)
    if pending is None:
        return
    for nxt in scans:
        spike = pending.stamp_ns > nxt.stamp_ns and (last is None or nxt.stamp_ns > last)
        if not spike:
            last = pending.stamp_ns if last is None else max(last, pending.stamp_ns)
        yield pending, spike
        pending = nxt
    yield pending, False


def _reader_stats(reader: LogReader) -> dict[str, Any]:
    """The log reader's counts, JSON-ready: messages read, scans, decode failures (first few), empty."""
    st = reader.stats
    return {
        "messages_read": st.messages_read,
        "scans_decoded": st.scans,
        "decode_failures": len(st.failures),
        "decode_failure_examples": [{"index": f.index, "reason": f.reason} for f in st.failures[:5]],
        "empty_scans": len(st.empty),
        "skipped_chunks": len(reader.skipped_chunks),
        "skipped_chunk_examples": reader.skipped_chunks[:5],
    }


def _camera_record(cameras: CameraResult | None) -> CameraRecord | None:
    if cameras is None:
        return None
    return CameraRecord(
        topics=[CameraTopicRecord.model_validate(asdict(t) | _model_fields(cameras, t.topic)) for t in cameras.topics],
        keyframes_per_node=cameras.config.keyframes,
        max_size=cameras.config.max_size,
        keyframes=cameras.total,
    )


def _model_fields(cameras: CameraResult, topic: str) -> dict:
    """A camera topic's calibration, extrinsic and notes, as its record's fields."""
    model = cameras.models.get(topic)
    if model is None:
        return {}
    info = asdict(model.info) if model.info is not None else None
    extrinsic = model.extrinsic.record() if model.extrinsic is not None else None
    return {"info": info, "extrinsic": extrinsic, "notes": list(model.notes)}


def graph_json(record: BuildRecord) -> GraphFile:
    """graph.json of the build ``record`` describes (networkx's node-link layout, with the provenance in
    ``graph``; ``formats.graph`` is its schema): the one place it is assembled."""
    places, degraded = record.places, record.degraded
    keyframes = record.cameras.keyframes if record.cameras is not None else {}
    nodes = []
    for p, ply in zip(places.places, places.plys):
        data = (places.root / ply).read_bytes()
        visits = [[t0 / 1e9, t1 / 1e9] for t0, t1 in p.visits]
        assert p.final_pose is not None  # settled by ``segment``
        nodes.append(
            NodeRecord.model_validate(
                {
                    "id": p.id,
                    "position": [round(float(v), 4) for v in p.final_pose[:3, 3]],
                    "orientation": [round(v, 6) for v in rotation_to_quaternion(p.final_pose[:3, :3])],
                    "anchor_position": [round(float(v), 4) for v in p.position],
                    "time_range": [min(v[0] for v in visits), max(v[1] for v in visits)],
                    "visits": visits,
                    "scans": p.scans,
                    "points": p.points,
                    "voxel_size": round(p.voxel, 4),
                    "ply": ply,
                    "content_hash": hashlib.sha256(data).hexdigest(),
                    "degraded": OdometryHealth.overlaps(degraded, p.visits),
                    "keyframes": [k.record() for k in keyframes.get(p.id, [])],
                }
            )
        )
    stamps = record.trajectory.stamps
    t0, t1 = stamps[0] / 1e9, stamps[-1] / 1e9
    config, log = record.config, record.log
    provenance = Provenance(
        format_version=FORMAT_VERSION,
        datagraph_version=__version__,
        created=datetime.now(UTC).isoformat(timespec="seconds"),
        log=LogRecord(path=str(log.resolve()), name=log.name, sha256=record.log_sha256),
        topic=record.topic,
        truncated=record.truncated,
        kiss_icp=KissIcpRecord.model_validate(config.odometry.kiss_settings()),
        odometry=OdometryRecord(redeskew_deg=config.odometry.redeskew_deg),
        segmentation=SegmentationRecord.model_validate(config.segment.model_dump()),
        loop_closure=record.closed.record,
        odometry_health=record.odometry_health,
        sensor_height_m=places.sensor_height_m,
        scans=ScanCounts.model_validate(
            {
                "read": record.trajectory.scans_read,
                **record.odometry_stats,
                "unread_time_fields": record.unread_time_fields,
                "reader": record.reader_stats,
            }
        ),
        time_span=(t0, t1),
        duration_s=t1 - t0,
        path_length_m=round(record.closed.path_length_m, 3),
        frames=FramesRecord(**FRAMES),
        camera=_camera_record(record.cameras),
    )
    edges = [
        EdgeRecord.model_validate({"source": u, "target": v, "distance_m": round(d, 4), "kind": k})
        for u, v, d, k in places.edges
    ]
    return GraphFile(directed=False, multigraph=False, graph=provenance, nodes=nodes, edges=edges)
