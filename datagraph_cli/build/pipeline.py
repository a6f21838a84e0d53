"""The build pipeline: read scan -> register (KISS-ICP) -> assign to a place -> flush places -> store.

With loop closure (the default) the places are cut from the optimised trajectory: pass 1 reads,
registers, feeds the loop closer and spools the keyframes; then the pose graph is solved, every pose
corrected, and the spooled keyframes are replayed into the segmenter at their corrected poses.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from datagraph_cli import __version__
from datagraph_cli.blas import single_thread as single_thread_blas
from datagraph_cli.build.health import OdometryHealth, Span
from datagraph_cli.build.loop_closure import LoopCloser, LoopClosureConfig
from datagraph_cli.build.odometry import MAX_POINT_TIME_S, NUMPY_DESKEW_FROM, Odometry, OdometryConfig
from datagraph_cli.build.places import SegmentConfig, Segmenter
from datagraph_cli.build.spool import KeyframeSpool
from datagraph_cli.build.stages import Background, InOrder, ReadAhead, prefetch
from datagraph_cli.errors import LogError
from datagraph_cli.graph.store import FORMAT_VERSION, StoreWriter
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
    strict: bool = Field(
        default=False, description="fail (no store) where the build would warn that loop closures were dropped"
    )
    # Off by default: KISS-ICP's TBB threads keep every core of a small machine busy and the helper
    # threads' Python work contends for the GIL, so overlapping pays only where cores are spare
    # (bench/bench_build.py measures both ways).
    overlap: bool = Field(
        default=False,
        description="read+decode ahead and segment on two helper threads beside "
        "registration (for machines with cores to spare); False: on the caller's "
        "thread, segmenting in batches",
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
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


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
    ``timings``: seconds spent reading+decoding, registering, segmenting (each on its own thread with
    ``overlap``, so they can add up to more than ``total``), writing the graph, and the caller's thread
    waiting on the other two (``wait``).
    """
    config = config or BuildConfig()
    log = Path(log)
    out = Path(out) if out is not None else default_store_path(log)
    warn = on_warning or (lambda _msg: None)
    timings = {"decode": 0.0, "register": 0.0, "segment": 0.0, "loop_closure": 0.0, "write": 0.0, "wait": 0.0}
    t_start = time.perf_counter()
    with open_log(log) as reader:
        # The log's sha256 (provenance) on a lowest-priority thread: it runs when KISS-ICP leaves a core
        # idle instead of adding its reads to the build's own (hashlib and file reads release the GIL).
        fingerprint = Background(log_fingerprint, log, nice=19, name="datagraph-fingerprint")
        topic = reader.select_topic(config.topic)
        total = reader.scan_count(topic)
        # BLAS on one thread: KISS-ICP's TBB pool has the cores, and with overlap two threads call BLAS.
        with StoreWriter(out, force=force) as writer, single_thread_blas():
            odom = Odometry(config.odometry)
            seg = Segmenter(config.segment, writer.nodes_dir)
            health = OdometryHealth()
            closer, spool = None, None
            if config.loop_closure.enabled:
                sc = config.segment
                closer = LoopCloser(config.loop_closure, config.odometry.max_threads)
                spool = KeyframeSpool(
                    writer.tmp / "keyframes.spool",
                    distance=sc.keyframe_distance / 2,
                    angle_deg=sc.keyframe_angle / 2,
                    reach=max(sc.snapshot_radius, seg.map.OBSERVE_RANGE) + 1.0,
                    voxel=sc.node_voxel,
                    thin_at=seg.THIN_AT,
                )
            stamps: list[int] = []
            poses: list[np.ndarray] = []
            read = 0
            # read scan -> register -> assign to place: three stages, in order; with ``overlap`` the
            # first and last run on their own threads beside registration (KISS-ICP's binding keeps the
            # GIL while it registers, so they only gain where cores are spare).
            scans = ReadAhead(_flag_time_spikes(reader.scans(topic)), depth=4 if config.overlap else 0)
            # Inline, scans are segmented in batches (up to 64 scans or 1M points, 24 MB): KISS-ICP then
            # registers scans back to back with its caches and TBB threads warm, and segmentation runs
            # with its own data warm.
            places = InOrder(
                seg.add, depth=8 if config.overlap else 0, batch=64, batch_size=1_000_000, name="datagraph-segment"
            )
            try:
                while True:
                    t0 = time.perf_counter()
                    scan, spike = next(scans, (None, False))
                    t1 = time.perf_counter()
                    timings["wait"] += t1 - t0
                    if scan is None:
                        break
                    read += 1
                    if not reader.read_ahead and len(scan.points) >= NUMPY_DESKEW_FROM:
                        # Dense scans: their chunks' decompression is worth a thread, and there is a
                        # core for it while this one deskews in numpy. Sparse scans are deskewed by
                        # KISS-ICP's TBB pool on every core, where that thread would only contend.
                        # So: read ahead from the first dense scan on.
                        reader.read_ahead_with(prefetch)
                    # A scan stamped far ahead of its neighbours (a clock glitch): skip it, or every
                    # later scan would look out of time order.
                    reg = None if spike else odom.register(scan)
                    if spike:
                        odom.stats.skipped_out_of_order += 1
                    t2 = time.perf_counter()
                    timings["register"] += t2 - t1
                    if reg is not None:
                        if reg.deviation is not None:
                            health.scan(reg.stamp_ns, reg.deviation)
                        if closer is not None and spool is not None:  # places wait for the final poses
                            closer.add(reg.stamp_ns, reg.pose, reg.points)
                            spool.add(len(poses), reg.pose, reg.points)
                        else:
                            places.submit(reg.stamp_ns, reg.pose, reg.points, size=len(reg.points))
                        stamps.append(reg.stamp_ns)
                        poses.append(reg.pose)
                    t3 = time.perf_counter()
                    if closer is not None:
                        timings["loop_closure"] += t3 - t2
                    else:
                        timings["wait"] += t3 - t2
                    if on_progress:
                        on_progress(read, total)
                t2 = time.perf_counter()
                places.join()
                timings["wait"] += time.perf_counter() - t2
            except BaseException:
                if spool is not None:
                    spool.close()
                raise
            finally:
                scans.close()
                places.close()
            timings["decode"], timings["segment"] = scans.busy, places.busy
            if not config.overlap:  # inline: the stage times were counted as waits too
                timings["wait"] -= scans.busy + places.busy
            if not poses:
                if spool is not None:
                    spool.close()
                if not read and (reader.skipped_chunks or reader.truncated):
                    damage = (
                        f"{len(reader.skipped_chunks)} unreadable chunk(s) skipped (first: {reader.skipped_chunks[0]})"
                        if reader.skipped_chunks
                        else reader.truncation
                    )
                    raise LogError(f"no scan of {topic} in {log} could be read: {damage}; the log is damaged")
                if not read and reader.stats.failures:
                    first = reader.stats.failures[0]
                    raise LogError(
                        f"no scan of {topic} in {log} could be decoded: {len(reader.stats.failures)} message(s) "
                        f"failed (first: message {first.index}: {first.reason})"
                    )
                raise LogError(
                    f"no scan of {topic} in {log} could be registered ({read} read, "
                    f"{odom.stats.skipped_too_few_points} with too few points); is this the lidar topic?"
                )
            stamp_arr, odometry_poses = np.array(stamps, dtype=np.int64), np.stack(poses)
            pose_arr = odometry_poses
            if closer is not None and spool is not None:
                t3 = time.perf_counter()
                closer.finish()
                closer.report(warn, strict=config.strict)
                pose_arr = closer.corrected(stamp_arr, odometry_poses)
                health.local_maps(
                    [m.anchor_stamp for m in closer.maps], [m.anchor for m in closer.maps], closer.estimates
                )
                timings["loop_closure"] += time.perf_counter() - t3
                t3 = time.perf_counter()
                # The places, from the final poses: each kept keyframe at its corrected pose; the
                # free-space map only from scans outside the degraded spans.
                trusted = ~health.inside(stamp_arr)
                for stamp, pose, points, ok in zip(stamps, pose_arr, spool.replay(len(poses)), trusted):
                    seg.add(stamp, pose, points, map_trusted=bool(ok))
                timings["segment"] += time.perf_counter() - t3
            t3 = time.perf_counter()
            edges = seg.finish()
            write_tum(writer.tmp / "trajectory.tum", stamp_arr, pose_arr)
            write_kitti(writer.tmp / "trajectory.kitti", pose_arr)
            write_tum(writer.tmp / "trajectory_odometry.tum", stamp_arr, odometry_poses)
            path_length = float(np.linalg.norm(np.diff(pose_arr[:, :3, 3], axis=0), axis=1).sum())
            rstats = _reader_stats(reader)
            truncated = reader.truncated
            if truncated:
                warn(f"{reader.truncation}: built from the {read} complete scans before the cut")
            if rstats["skipped_chunks"]:
                warn(
                    f"{rstats['skipped_chunks']} unreadable chunk(s) of {log.name} were skipped with the scans in "
                    f"them ({'; '.join(rstats['skipped_chunk_examples'])}"
                    f"{'; ...' if rstats['skipped_chunks'] > len(rstats['skipped_chunk_examples']) else ''})"
                )
            unread = reader.stats.unread_time_fields
            if unread and config.odometry.deskew:
                warn(
                    f"scans on {topic} have field(s) that look like per-point times but are not read: "
                    f"{', '.join(unread)}; those scans are not deskewed (datagraph reads "
                    "t/time/timestamp/timestamps/offset_time, or seconds + nanoseconds such as time_sec + time_nsec)"
                )
            if rstats["decode_failures"]:
                first = reader.stats.failures[0]
                warn(
                    f"{rstats['decode_failures']} message(s) on {topic} failed to decode and were skipped "
                    f"(first: message {first.index}: {first.reason})"
                )
            if rstats["empty_scans"]:
                warn(f"{rstats['empty_scans']} scan(s) on {topic} had no valid point and were skipped")
            if odom.stats.no_deskew_absurd_times:
                warn(
                    f"{odom.stats.no_deskew_absurd_times} scan(s) on {topic} have per-point times more than "
                    f"{MAX_POINT_TIME_S:g} s from their stamp and were registered without deskew"
                )
            skipped = odom.stats.skipped_too_few_points + odom.stats.skipped_out_of_order
            if skipped:
                warn(
                    f"{skipped} scan(s) skipped: {odom.stats.skipped_too_few_points} with too few points, "
                    f"{odom.stats.skipped_out_of_order} out of time order"
                )
            spans = health.spans()
            for s in spans:
                warn(
                    f"odometry degraded from {(s.t0 - stamps[0]) / 1e9:.1f} s to {(s.t1 - stamps[0]) / 1e9:.1f} s "
                    f"into the log ({'; '.join(s.reasons)}): nodes built from those scans are marked degraded"
                )
            lc_record = closer.provenance() if closer is not None else {"enabled": False}
            graph = _graph_json(
                log,
                topic,
                config,
                seg,
                edges,
                stamps,
                path_length,
                read,
                odom,
                rstats,
                truncated,
                fingerprint.result(),
                list(unread),
                lc_record,
                spans,
                health.provenance(
                    stamps[0], lc_record.get("largest_correction_m", 0.0), lc_record.get("largest_correction_deg", 0.0)
                ),
            )
            timings["write"] = time.perf_counter() - t3
            writer.commit(graph)
    timings["total"] = time.perf_counter() - t_start
    return BuildResult(
        store=out,
        nodes=len(seg.places),
        edges=len(edges),
        scans_read=read,
        scans_registered=len(poses),
        path_length_m=path_length,
        truncated=truncated,
        loop_closures=graph["graph"]["loop_closure"].get("accepted"),
        timings=timings,
    )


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


def _graph_json(
    log,
    topic,
    config,
    seg,
    edges,
    stamps,
    path_length,
    read,
    odom,
    rstats,
    truncated,
    log_sha256,
    unread_time_fields,
    loop_closure,
    degraded_spans: list[Span],
    odometry_health: dict,
) -> dict:
    nodes = []
    for p in seg.places:
        ply = seg.ply_name(p.id)
        data = (seg.nodes_dir.parent / ply).read_bytes()
        visits = [[t0 / 1e9, t1 / 1e9] for t0, t1 in p.visits]
        nodes.append(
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
                "degraded": OdometryHealth.overlaps(degraded_spans, p.visits),
            }
        )
    t0, t1 = stamps[0] / 1e9, stamps[-1] / 1e9
    provenance = {
        "format_version": FORMAT_VERSION,
        "datagraph_version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "log": {"path": str(log.resolve()), "name": log.name, "sha256": log_sha256},
        "topic": topic,
        "truncated": truncated,
        "kiss_icp": config.odometry.kiss_settings(),
        "segmentation": config.segment.model_dump(),
        "loop_closure": loop_closure,
        "odometry_health": odometry_health,
        "sensor_height_m": seg.map.sensor_height(),
        "scans": {"read": read, **odom.stats.as_dict(), "unread_time_fields": unread_time_fields, "reader": rstats},
        "time_span": [t0, t1],
        "duration_s": t1 - t0,
        "path_length_m": round(path_length, 3),
        "frames": FRAMES,
    }
    return {
        "directed": False,
        "multigraph": False,
        "graph": provenance,
        "nodes": nodes,
        "edges": [{"source": u, "target": v, "distance_m": round(d, 4), "kind": k} for u, v, d, k in edges],
    }
