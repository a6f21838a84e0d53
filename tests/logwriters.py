"""Write scans into every log form with the REAL writers, for tests (``from logwriters import ...``).

A scan to write is ``(stamp_ns, points (N,3), times (N,) seconds relative to the stamp or None)``
(a tuple or any object with those attributes). Layouts (PointField lists seen in the field):

* ``ouster``   x,y,z f32 @0/4/8, pad, intensity f32 @16, ``t`` u32 ns @20, reflectivity u16, ring u8,
               noise u16, range u32, point_step 48;
* ``velodyne`` x,y,z,intensity f32, ring u16 @16, ``time`` f32 s @18, point_step 22 (unaligned);
* ``hesai``    x,y,z,intensity f32, ``timestamp`` f64 ABSOLUTE seconds @16, ring u16 @24, point_step 32;
* ``split``    x,y,z,intensity f32, ``time_sec`` u32 + ``time_nsec`` u32 ABSOLUTE time @16/@20, ring u16
               @24, point_step 32 (a time split across two fields, as some drivers write it);
* ``plain``    x,y,z f32, point_step 16, no time field.

``time_names`` renames the layout's time field(s), in order (``("t_sec", "t_nsec")`` for ``split``,
``("foo_time",)`` for ``velodyne``: a time field no rule reads), filled the same way.

Options: ``big_endian``, ``row_pad`` (bytes of padding after each row), ``height`` (organised cloud,
N must divide), ``log_offset_ns`` (log time = stamp + offset, so header stamp and log time differ),
``extra_topics`` (std_msgs/String on /status interleaved), ``second_topic``/``second_scans``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"

# name, offset, numpy code, PointField datatype
LAYOUTS: dict[str, tuple[int, list[tuple[str, int, str, int]]]] = {
    "ouster": (
        48,
        [
            ("x", 0, "f4", 7),
            ("y", 4, "f4", 7),
            ("z", 8, "f4", 7),
            ("intensity", 16, "f4", 7),
            ("t", 20, "u4", 6),
            ("reflectivity", 24, "u2", 4),
            ("ring", 26, "u1", 2),
            ("noise", 28, "u2", 4),
            ("range", 32, "u4", 6),
        ],
    ),
    "velodyne": (
        22,
        [
            ("x", 0, "f4", 7),
            ("y", 4, "f4", 7),
            ("z", 8, "f4", 7),
            ("intensity", 12, "f4", 7),
            ("ring", 16, "u2", 4),
            ("time", 18, "f4", 7),
        ],
    ),
    "hesai": (
        32,
        [
            ("x", 0, "f4", 7),
            ("y", 4, "f4", 7),
            ("z", 8, "f4", 7),
            ("intensity", 12, "f4", 7),
            ("timestamp", 16, "f8", 8),
            ("ring", 24, "u2", 4),
        ],
    ),
    "split": (
        32,
        [
            ("x", 0, "f4", 7),
            ("y", 4, "f4", 7),
            ("z", 8, "f4", 7),
            ("intensity", 12, "f4", 7),
            ("time_sec", 16, "u4", 6),
            ("time_nsec", 20, "u4", 6),
            ("ring", 24, "u2", 4),
        ],
    ),
    "plain": (16, [("x", 0, "f4", 7), ("y", 4, "f4", 7), ("z", 8, "f4", 7)]),
}
TIME_NAMES = ("t", "time", "timestamp", "time_sec", "time_nsec")


@dataclass
class Cloud:
    """A neutral PointCloud2: what every writer turns into its own message type."""

    stamp_ns: int
    height: int
    width: int
    fields: list[tuple[str, int, int, int]]  # name, offset, datatype, count
    is_bigendian: bool
    point_step: int
    row_step: int
    data: bytes
    frame_id: str = "lidar"


def _unpack(scan: Any) -> tuple[int, np.ndarray, np.ndarray | None]:
    if isinstance(scan, tuple):
        stamp, pts, times = scan
    else:
        stamp, pts, times = scan.stamp_ns, scan.points, scan.times
    if times is not None and len(times) == 0:
        times = None
    return int(stamp), np.asarray(pts, dtype=np.float64), None if times is None else np.asarray(times, float)


def make_cloud(
    scan: Any,
    layout: str = "ouster",
    *,
    big_endian: bool = False,
    row_pad: int = 0,
    height: int = 1,
    frame_id: str = "lidar",
    time_names: tuple[str, ...] | None = None,
) -> Cloud:
    """Lay a scan out as PointCloud2 bytes. Without times the layout's time field is left out."""
    stamp, pts, times = _unpack(scan)
    step, layout_fields = LAYOUTS[layout]
    fields = [f for f in layout_fields if times is not None or f[0] not in TIME_NAMES]
    own = [f[0] for f in fields if f[0] in TIME_NAMES]
    names = dict(zip(own, time_names or own))  # the layout's time field -> the name written
    n = len(pts)
    if n % height:
        raise ValueError(f"{n} points do not fill {height} rows")
    width = n // height
    row_step = width * step + row_pad
    order = ">" if big_endian else "<"
    dtype = np.dtype(
        {
            "names": [f[0] for f in fields],
            "formats": [order + f[2] for f in fields],
            "offsets": [f[1] for f in fields],
            "itemsize": step,
        }
    )
    rec = np.zeros(n, dtype=dtype)
    for i, axis in enumerate("xyz"):
        rec[axis] = pts[:, i]
    rng = np.random.default_rng(n)
    for name, _, _code, _ in fields:
        if name in ("x", "y", "z"):
            continue
        if name == "t":
            rec[name] = np.round(times * 1e9)
        elif name == "time":
            rec[name] = times
        elif name == "timestamp":
            rec[name] = stamp * 1e-9 + times
        elif name in ("time_sec", "time_nsec"):
            total = stamp + np.round(times * 1e9).astype(np.int64)
            rec[name] = total // 10**9 if name == "time_sec" else total % 10**9
        else:
            rec[name] = rng.integers(0, 200, n)
    buf = bytearray(height * row_step)
    raw = rec.tobytes()
    for r in range(height):
        buf[r * row_step : r * row_step + width * step] = raw[r * width * step : (r + 1) * width * step]
        buf[r * row_step + width * step : (r + 1) * row_step] = b"\xab" * row_pad  # garbage padding
    written = [(names.get(f[0], f[0]), f[1], f[3], 1) for f in fields]
    return Cloud(stamp, height, width, written, big_endian, step, row_step, bytes(buf), frame_id)


def expected(scan: Any, layout: str = "ouster") -> tuple[np.ndarray, np.ndarray]:
    """What a correct decoder returns for ``make_cloud(scan, layout)``: float32-rounded valid points,
    times quantised like the layout's time field (empty when there is none or it is constant)."""
    stamp, pts, times = _unpack(scan)
    p32 = pts.astype(np.float32).astype(np.float64)
    valid = np.isfinite(p32).all(axis=1) & (p32 != 0).any(axis=1)
    if times is None or layout == "plain":
        return p32[valid], np.empty(0)
    if layout in ("ouster", "split"):  # integer nanoseconds (split: absolute, made relative exactly)
        t = np.round(times * 1e9).astype(np.uint32).astype(np.float64) * 1e-9
    elif layout == "velodyne":
        t = times.astype(np.float32).astype(np.float64)
    else:  # hesai: absolute float64 seconds made relative again
        t = (stamp * 1e-9 + times) - stamp * 1e-9
    t = t[valid]
    if t.size > 1 and t.max() == t.min():
        t = np.empty(0)
    return p32[valid], t


# ------------------------------------------------------------------------------------------ writers


def _plan(topic: str, scans: Iterable[Any], opts: dict[str, Any]) -> list[tuple[int, str, Any]]:
    """(log_time, topic, Cloud | str) in log-time order, with the optional extra and second topics."""
    offset = opts.get("log_offset_ns", 50_000_000)
    cloud_opts = {k: opts[k] for k in ("big_endian", "row_pad", "height", "frame_id", "time_names") if k in opts}
    layout = opts.get("layout", "ouster")
    out: list[tuple[int, str, Any]] = []
    for i, s in enumerate(scans):
        c = make_cloud(s, layout, **cloud_opts)
        out.append((c.stamp_ns + offset, topic, c))
        if opts.get("extra_topics"):
            out.append((c.stamp_ns + offset + 1000, "/status", f"status {i}"))
    if opts.get("second_topic"):
        for s in opts.get("second_scans") or []:
            c = make_cloud(s, opts.get("second_layout", "velodyne"), **cloud_opts)
            out.append((c.stamp_ns + offset + 2000, opts["second_topic"], c))
    out.sort(key=lambda x: x[0])
    return out


def _typestore(ros1: bool) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _rosbags_msg(ts: Any, c: Cloud, ros1: bool) -> Any:
    T = ts.types
    stamp = T["builtin_interfaces/msg/Time"](sec=c.stamp_ns // 10**9, nanosec=c.stamp_ns % 10**9)
    hdr = (
        T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=c.frame_id)
        if ros1
        else T["std_msgs/msg/Header"](stamp=stamp, frame_id=c.frame_id)
    )
    PF = T["sensor_msgs/msg/PointField"]
    return T[POINTCLOUD2](
        header=hdr,
        height=c.height,
        width=c.width,
        fields=[PF(name=n, offset=o, datatype=d, count=k) for n, o, d, k in c.fields],
        is_bigendian=c.is_bigendian,
        point_step=c.point_step,
        row_step=c.row_step,
        data=np.frombuffer(c.data, dtype=np.uint8),
        is_dense=False,
    )


def write_ros2_mcap(path: str | Path, topic: str, scans: Iterable[Any], **opts: Any) -> Path:
    """A bare ``.mcap`` with ROS 2 (cdr) messages, written by mcap_ros2.writer.Writer
    (``compression``: "zstd" or "none"; ``crcs=False``: chunks without CRCs, as the spec allows)."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    ts = _typestore(False)
    path = Path(path)
    with path.open("wb") as f:
        w = Writer(
            f,
            chunk_size=opts.get("chunk_size", 1024 * 1024),
            compression=CompressionType[opts.get("compression", "zstd").upper()],
            enable_crcs=opts.get("crcs", True),
        )
        pc2 = w.register_msgdef(POINTCLOUD2, ts.generate_msgdef(POINTCLOUD2, ros_version=2)[0])
        string = w.register_msgdef("std_msgs/msg/String", "string data")
        for log_time, name, item in _plan(topic, scans, opts):
            if isinstance(item, str):
                w.write_message(name, string, {"data": item}, log_time=log_time)
                continue
            c = item
            msg = {
                "header": {
                    "stamp": {"sec": c.stamp_ns // 10**9, "nanosec": c.stamp_ns % 10**9},
                    "frame_id": c.frame_id,
                },
                "height": c.height,
                "width": c.width,
                "fields": [{"name": n, "offset": o, "datatype": d, "count": k} for n, o, d, k in c.fields],
                "is_bigendian": c.is_bigendian,
                "point_step": c.point_step,
                "row_step": c.row_step,
                "data": c.data,
                "is_dense": False,
            }
            w.write_message(name, pc2, msg, log_time=log_time)
        w.finish()
    return path


def write_ros1_mcap(path: str | Path, topic: str, scans: Iterable[Any], **opts: Any) -> Path:
    """A ``.mcap`` with the ros1 profile (``ros1msg`` schemas), written by mcap_ros1.writer.Writer."""
    from mcap_ros1._vendor.genpy import dynamic
    from mcap_ros1._vendor.genpy.rostime import Time
    from mcap_ros1.writer import Writer

    ts = _typestore(True)
    PC2 = dynamic.generate_dynamic("sensor_msgs/PointCloud2", ts.generate_msgdef(POINTCLOUD2)[0])
    String = dynamic.generate_dynamic("std_msgs/String", "string data")["std_msgs/String"]
    Cloud2, Field = PC2["sensor_msgs/PointCloud2"], PC2["sensor_msgs/PointField"]
    path = Path(path)
    with path.open("wb") as f:
        w = Writer(f, chunk_size=opts.get("chunk_size", 1024 * 1024))
        for log_time, name, item in _plan(topic, scans, opts):
            if isinstance(item, str):
                w.write_message(name, String(data=item), log_time=log_time)
                continue
            c = item
            msg = Cloud2()
            msg.header.stamp = Time(c.stamp_ns // 10**9, c.stamp_ns % 10**9)
            msg.header.frame_id = c.frame_id
            msg.height, msg.width = c.height, c.width
            msg.fields = [Field(name=n, offset=o, datatype=d, count=k) for n, o, d, k in c.fields]
            msg.is_bigendian, msg.point_step, msg.row_step = c.is_bigendian, c.point_step, c.row_step
            msg.data, msg.is_dense = c.data, False
            w.write_message(name, msg, log_time=log_time)
        w.finish()
    return path


def write_ros1_bag(path: str | Path, topic: str, scans: Iterable[Any], **opts: Any) -> Path:
    """A ROS 1 ``.bag`` (v2.0) written by rosbags.rosbag1.Writer (``compression``: None/'bz2'/'lz4')."""
    from rosbags.rosbag1 import Writer

    ts = _typestore(True)
    path = Path(path)
    w = Writer(path)
    if opts.get("compression"):
        w.set_compression(getattr(Writer.CompressionFormat, opts["compression"].upper()))
    if "chunk_threshold" in opts:
        w.chunk_threshold = opts["chunk_threshold"]
    with w:
        conns: dict[str, Any] = {}
        for log_time, name, item in _plan(topic, scans, opts):
            msgtype = "std_msgs/msg/String" if isinstance(item, str) else POINTCLOUD2
            if name not in conns:
                conns[name] = w.add_connection(name, msgtype, typestore=ts)
            msg = ts.types[msgtype](data=item) if isinstance(item, str) else _rosbags_msg(ts, item, True)
            w.write(conns[name], log_time, ts.serialize_ros1(msg, msgtype))
    return path


def write_ros2_bag(
    folder: str | Path, topic: str, scans: Iterable[Any], *, storage: str = "sqlite3", **opts: Any
) -> Path:
    """A ROS 2 bag folder (metadata.yaml + sqlite3 or mcap storage) by rosbags.rosbag2.Writer
    (``compression="message"``: each message zstd-compressed, as metadata.yaml then says)."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    ts = _typestore(False)
    folder = Path(folder)
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    writer = Writer(folder, version=9, storage_plugin=plugin)
    if opts.get("compression") == "message":
        writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
    with writer as w:
        conns: dict[str, Any] = {}
        for log_time, name, item in _plan(topic, scans, opts):
            msgtype = "std_msgs/msg/String" if isinstance(item, str) else POINTCLOUD2
            if name not in conns:
                conns[name] = w.add_connection(name, msgtype, typestore=ts)
            msg = ts.types[msgtype](data=item) if isinstance(item, str) else _rosbags_msg(ts, item, False)
            w.write(conns[name], log_time, ts.serialize_cdr(msg, msgtype))
    return folder


def write_ros1_messages(path: str | Path, ts: Any, messages: Iterable[tuple[str, str, int, Any]]) -> Path:
    """A ROS 1 ``.bag`` of any messages: (topic, msgtype, log time ns, rosbags message of ``ts``)."""
    from rosbags.rosbag1 import Writer

    with Writer(Path(path)) as w:
        conns: dict[str, Any] = {}
        for topic, msgtype, stamp, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], stamp, ts.serialize_ros1(msg, msgtype))
    return Path(path)


def write_ros2_messages(folder: str | Path, ts: Any, messages: Iterable[tuple[str, str, int, Any]]) -> Path:
    """A ROS 2 bag folder (sqlite3) of any messages: (topic, msgtype, log time ns, rosbags message)."""
    from rosbags.rosbag2 import Writer

    with Writer(Path(folder), version=9) as w:
        conns: dict[str, Any] = {}
        for topic, msgtype, stamp, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], stamp, ts.serialize_cdr(msg, msgtype))
    return Path(folder)


WRITERS = {
    "ros2_mcap": lambda d, topic, scans, **o: write_ros2_mcap(d / "log.mcap", topic, scans, **o),
    "ros1_mcap": lambda d, topic, scans, **o: write_ros1_mcap(d / "log.mcap", topic, scans, **o),
    "ros1_bag": lambda d, topic, scans, **o: write_ros1_bag(d / "log.bag", topic, scans, **o),
    "ros2_bag_sqlite3": lambda d, topic, scans, **o: write_ros2_bag(d / "bag", topic, scans, storage="sqlite3", **o),
    "ros2_bag_mcap": lambda d, topic, scans, **o: write_ros2_bag(d / "bag", topic, scans, storage="mcap", **o),
}


def random_scans(
    n_scans: int = 3,
    n_points: int = 1000,
    *,
    seed: int = 0,
    stamp0_ns: int = 1_700_000_000_123_456_789,
    period_s: float = 0.1,
    invalid: bool = True,
) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Scans with points in a 20 m box, times 0..period, and (``invalid``) NaN and (0,0,0) no-returns."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_scans):
        pts = rng.uniform(-20, 20, (n_points, 3))
        times = np.sort(rng.uniform(0, period_s, n_points))
        if invalid:
            pts[rng.choice(n_points, n_points // 10, replace=False)] = 0.0
            pts[rng.choice(n_points, n_points // 20, replace=False), rng.integers(0, 3)] = np.nan
        out.append((stamp0_ns + int(k * period_s * 1e9), pts, times))
    return out
