"""The build pipeline: read scan -> register (KISS-ICP) -> assign to a place -> flush places -> store."""

from __future__ import annotations

import os
import queue
import sys
import threading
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
from datagraph_cli.build.odometry import NUMPY_DESKEW_FROM, Odometry, OdometryConfig
from datagraph_cli.build.places import SegmentConfig, Segmenter
from datagraph_cli.graph.store import FORMAT_VERSION, StoreWriter
from datagraph_cli.io.logs import log_fingerprint, open_log, prefetch
from datagraph_cli.io.trajectory import rotation_to_quaternion, write_kitti, write_tum

FRAMES = {
    "odometry_frame": "the sensor frame of the first registered scan (x forward, y left, z up for a level lidar)",
    "node_position": "sensor position of the member scan nearest the centre of the node's scans, odometry frame, metres",
    "node_orientation": "quaternion qx qy qz qw of that scan, odometry frame",
    "node_anchor_position": "sensor position of the scan that opened the node (the reference for joining it)",
    "ply": "points in the odometry frame, metres",
    "trajectory_stamps": "time of the latest point of each scan (KISS-ICP deskews to the scan's end); "
    "the header stamp when the scan has no per-point time",
}


class BuildConfig(BaseModel):
    """Everything ``datagraph build`` can be told; the CLI only fills this in."""

    topic: str | None = Field(None, description="PointCloud2 topic; default: the only one in the log")
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    segment: SegmentConfig = Field(default_factory=SegmentConfig)
    # Off by default: on a 2-core machine KISS-ICP's TBB threads keep both cores busy and the helpers'
    # Python work contends for the GIL, so overlapping measured slower (bench/bench_build.py).
    overlap: bool = Field(
        False,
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
    timings = {"decode": 0.0, "register": 0.0, "segment": 0.0, "write": 0.0, "wait": 0.0}
    t_start = time.perf_counter()
    with open_log(log) as reader:
        # The log's sha256 (provenance) on a lowest-priority thread: it runs when KISS-ICP leaves a core
        # idle instead of adding ~0.13 s per 180 MB to the build (hashlib and reads drop the GIL).
        fingerprint = _Background(log_fingerprint, log, nice=19)
        topic = reader.select_topic(config.topic)
        total = reader.scan_count(topic)
        # BLAS on one thread: KISS-ICP's TBB pool has the cores, and with overlap two threads call BLAS.
        with StoreWriter(out, force=force) as writer, single_thread_blas():
            odom = Odometry(config.odometry)
            seg = Segmenter(config.segment, writer.nodes_dir)
            stamps: list[int] = []
            poses: list[np.ndarray] = []
            read = 0
            # read scan -> register -> assign to place: three stages, in order; with ``overlap`` the
            # first and last run on their own threads beside registration (KISS-ICP's binding keeps the
            # GIL while it registers, so they only gain where cores are spare).
            scans = _ReadAhead(_flag_time_spikes(reader.scans(topic)), depth=4 if config.overlap else 0)
            # Inline, scans are segmented in batches (up to 64 scans or 1M points, 24 MB): KISS-ICP then
            # registers scans back to back with its caches and TBB threads warm, and segmentation runs
            # with its own data warm: 0.10 instead of 0.17 s of segmenting on the sample-density log.
            places = _InOrder(seg.add, depth=8 if config.overlap else 0, batch=64, batch_size=1_000_000)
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
                        # Dense scans: decompression worth a thread, and a core for it while this one
                        # deskews in numpy (VLP-16 density: build 10.29 instead of 10.47 s, median of 4
                        # paired rounds). Sparse ones are deskewed by KISS-ICP's TBB pool on both cores,
                        # where that thread only contends: the sample log builds in 3.66 instead of 3.76 s
                        # without it (8 paired rounds). So: from the first dense scan on.
                        reader.read_ahead = True
                    # A scan stamped far ahead of its neighbours (a clock glitch): skip it, or every
                    # later scan would look out of time order.
                    reg = None if spike else odom.register(scan)
                    if spike:
                        odom.stats.skipped_out_of_order += 1
                    t2 = time.perf_counter()
                    timings["register"] += t2 - t1
                    if reg is not None:
                        places.submit(reg.stamp_ns, reg.pose, reg.points, size=len(reg.points))
                        stamps.append(reg.stamp_ns)
                        poses.append(reg.pose)
                    timings["wait"] += time.perf_counter() - t2
                    if on_progress:
                        on_progress(read, total)
                t2 = time.perf_counter()
                places.join()
                timings["wait"] += time.perf_counter() - t2
            finally:
                scans.close()
                places.close()
            timings["decode"], timings["segment"] = scans.busy, places.busy
            if not config.overlap:  # inline: the stage times were counted as waits too
                timings["wait"] -= scans.busy + places.busy
            if not poses:
                from datagraph_cli.errors import LogError

                raise LogError(
                    f"no scan of {topic} in {log} could be registered ({read} read, "
                    f"{odom.stats.skipped_too_few_points} with too few points); is this the lidar topic?"
                )
            t3 = time.perf_counter()
            edges = seg.finish()
            pose_arr = np.stack(poses)
            write_tum(writer.tmp / "trajectory.tum", np.array(stamps, dtype=np.int64), pose_arr)
            write_kitti(writer.tmp / "trajectory.kitti", pose_arr)
            path_length = float(np.linalg.norm(np.diff(pose_arr[:, :3, 3], axis=0), axis=1).sum())
            rstats = _reader_stats(reader)
            truncated = reader.truncated
            if truncated:
                warn(f"{reader.truncation}: built from the {read} complete scans before the cut")
            if rstats["decode_failures"]:
                first = reader.stats.failures[0]
                warn(
                    f"{rstats['decode_failures']} message(s) on {topic} failed to decode and were skipped "
                    f"(first: message {first.index}: {first.reason})"
                )
            if rstats["empty_scans"]:
                warn(f"{rstats['empty_scans']} scan(s) on {topic} had no valid point and were skipped")
            skipped = odom.stats.skipped_too_few_points + odom.stats.skipped_out_of_order
            if skipped:
                warn(
                    f"{skipped} scan(s) skipped: {odom.stats.skipped_too_few_points} with too few points, "
                    f"{odom.stats.skipped_out_of_order} out of time order"
                )
            graph = _graph_json(
                log, topic, config, seg, edges, stamps, path_length, read, odom, rstats, truncated, fingerprint.result()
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
        timings=timings,
    )


_END = object()


class _Background:
    """``fn(*args)`` on a daemon thread (a failed or interrupted build does not wait for it);
    ``result()`` waits for it and returns its value or raises its error. ``nice``: the thread's own
    scheduling niceness where the OS has per-thread niceness (Linux)."""

    def __init__(self, fn: Callable[..., Any], *args: Any, nice: int = 0) -> None:
        self._out: tuple[bool, Any] = (False, None)
        self._nice = nice
        self._thread = threading.Thread(target=self._run, args=(fn, args), name="datagraph-bg", daemon=True)
        self._thread.start()

    def _run(self, fn: Callable[..., Any], args: tuple) -> None:
        if self._nice and sys.platform.startswith("linux"):
            try:  # Linux: PRIO_PROCESS with a thread id sets that thread alone
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self._nice)
            except OSError:
                pass
        try:
            self._out = (True, fn(*args))
        except BaseException as err:  # noqa: BLE001 - raised by result(), on the caller's thread
            self._out = (False, err)

    def result(self) -> Any:
        self._thread.join()
        ok, value = self._out
        if not ok:
            raise value
        return value


class _ReadAhead:
    """Iterate ``source``, up to ``depth`` items ahead on a thread (``logs.prefetch``; depth 0: inline).

    An exception from ``source`` is raised here at the item where it happened. ``close()`` stops the
    thread and closes ``source`` (so its files close); call it in a ``finally``. ``busy``: seconds
    spent inside ``source``.
    """

    def __init__(self, source: Iterator[Any], depth: int) -> None:
        self.busy = 0.0
        self._it = prefetch(self._timed(source), depth) if depth > 0 else self._timed(source)

    def _timed(self, source: Iterator[Any]) -> Iterator[Any]:
        try:
            while True:
                t = time.perf_counter()
                try:
                    item = next(source)
                except StopIteration:
                    return
                finally:
                    self.busy += time.perf_counter() - t
                yield item
        finally:
            source.close()

    def __iter__(self) -> _ReadAhead:
        return self

    def __next__(self) -> Any:
        return next(self._it)

    def close(self) -> None:
        self._it.close()


class _InOrder:
    """Call ``fn(*args)`` in submission order: on one thread with up to ``depth`` calls queued, or with
    ``depth`` 0 on the caller's thread, in batches of up to ``batch`` calls or ``batch_size`` units
    (each ``submit`` says its ``size``); ``join`` runs what is left.

    The first exception ``fn`` raises is re-raised by the ``submit`` or ``join`` that ran it (threaded:
    the next one); later calls are then dropped. ``busy``: seconds spent inside ``fn``.
    """

    def __init__(self, fn: Callable[..., Any], depth: int, batch: int = 1, batch_size: float = float("inf")) -> None:
        self._fn = fn
        self.busy = 0.0
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._batch, self._batch_size = max(1, batch), batch_size
        self._pending: list[tuple] = []
        self._pending_size = 0.0
        if depth > 0:
            self._q: queue.Queue = queue.Queue(maxsize=depth)
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._run, name="datagraph-segment", daemon=True)
            self._thread.start()

    def _call(self, args: tuple) -> None:
        t = time.perf_counter()
        try:
            self._fn(*args)
        finally:
            self.busy += time.perf_counter() - t

    def _run(self) -> None:
        while True:
            args = self._q.get()
            if args is _END or self._stop.is_set():
                return
            if self._error is None:
                try:
                    self._call(args)
                except BaseException as err:  # noqa: BLE001 - re-raised on the caller's thread
                    self._error = err

    def _raise(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def submit(self, *args: Any, size: float = 0.0) -> None:
        if self._thread is None:
            self._pending.append(args)
            self._pending_size += size
            if len(self._pending) >= self._batch or self._pending_size >= self._batch_size:
                self._run_pending()
            return
        self._raise()
        self._q.put(args)

    def _run_pending(self) -> None:
        pending, self._pending, self._pending_size = self._pending, [], 0.0
        for args in pending:
            self._call(args)

    def join(self) -> None:
        """Wait for (or run) every submitted call; raise the first error."""
        if self._thread is None:
            self._run_pending()
        else:
            self._q.put(_END)
            self._thread.join()
            self._raise()

    def close(self) -> None:
        """Stop without finishing the queue (after an error or an interrupt); idempotent."""
        if self._thread is None or not self._thread.is_alive():
            return
        self._stop.set()
        while self._thread.is_alive():
            try:
                self._q.put(_END, timeout=0.05)
            except queue.Full:
                pass
        self._thread.join()


def _flag_time_spikes(scans: Iterator[Any]) -> Iterator[tuple[Any, bool]]:
    """(scan, is_spike) with one scan of lookahead. A spike is a scan stamped later than the scan after
    it while that next scan is still in order with the scans before: dropping the spike restores the
    order. (A scan stamped too EARLY is caught by ``Odometry.register``'s out-of-order check.)"""
    last: int | None = None  # stamp of the last scan passed on as good
    pending = next(scans, None)
    for nxt in scans:
        spike = pending.stamp_ns > nxt.stamp_ns and (last is None or nxt.stamp_ns > last)
        if not spike:
            last = pending.stamp_ns if last is None else max(last, pending.stamp_ns)
        yield pending, spike
        pending = nxt
    if pending is not None:
        yield pending, False


def _reader_stats(reader: Any) -> dict[str, Any]:
    """The log reader's counts, JSON-ready: messages read, scans, decode failures (first few), empty."""
    st = reader.stats
    return {
        "messages_read": st.messages_read,
        "scans_decoded": st.scans,
        "decode_failures": len(st.failures),
        "decode_failure_examples": [{"index": f.index, "reason": f.reason} for f in st.failures[:5]],
        "empty_scans": len(st.empty),
    }


def _graph_json(log, topic, config, seg, edges, stamps, path_length, read, odom, rstats, truncated, log_sha256) -> dict:
    import hashlib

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
        "sensor_height_m": seg.map.sensor_height(),
        "scans": {"read": read, **odom.stats.as_dict(), "reader": rstats},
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
