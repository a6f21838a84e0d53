"""Decode a sensor_msgs/PointCloud2 into points and per-point times, by its PointField list.

Works on any object with the PointCloud2 attributes (mcap_ros2 and mcap_ros1 decoded messages,
rosbags typed messages). One numpy structured view over the buffer (field offsets, itemsize
``point_step``, rows ``row_step`` bytes apart, byte order from ``is_bigendian``); no per-point Python.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from datagraph_cli.errors import LogError

# sensor_msgs/PointField datatype constants -> numpy type code (byte order added later).
POINTFIELD_TYPES: dict[int, str] = {
    1: "i1",  # INT8
    2: "u1",  # UINT8
    3: "i2",  # INT16
    4: "u2",  # UINT16
    5: "i4",  # INT32
    6: "u4",  # UINT32
    7: "f4",  # FLOAT32
    8: "f8",  # FLOAT64
}

# Per-point time fields, first match wins. Integer types are nanoseconds, float types seconds.
TIME_FIELDS = ("t", "time", "timestamp", "timestamps", "offset_time")
# A time split across two fields, as some drivers write it: (seconds, nanoseconds), read as seconds +
# 1e-9 * nanoseconds (in integer nanoseconds when both are integers, exact), after every single field.
SPLIT_TIME_FIELDS = (
    ("time_sec", "time_nsec"),
    ("t_sec", "t_nsec"),
    ("timestamp_sec", "timestamp_nsec"),
    ("sec", "nsec"),
    ("sec", "nanosec"),
)

# A per-point offset from the header stamp never exceeds this (a spinning lidar turns at >= 1 Hz);
# larger values close to the stamp are absolute times.
_MAX_RELATIVE_S = 1.0

_EMPTY = np.empty(0, dtype=np.float64)


class PointCloud2Error(LogError):
    """A PointCloud2 message is malformed (short data, missing x/y/z, fields outside point_step)."""


def header_stamp_ns(msg: Any) -> int:
    """The header stamp in integer nanoseconds: ROS 2 ``sec``/``nanosec`` or ROS 1 ``secs``/``nsecs``."""
    stamp = msg.header.stamp
    if hasattr(stamp, "sec"):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)


def _as_bytes(data: Any) -> np.ndarray:
    """The message buffer as a 1-D uint8 array, without copying when the buffer allows it."""
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            data = data.view(np.uint8) if data.dtype.itemsize == 1 else data.astype(np.uint8)
        return np.ascontiguousarray(data).reshape(-1)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    return np.asarray(data, dtype=np.uint8).reshape(-1)  # a list of ints from some decoders


def _field_dtype(fields: dict[str, Any], names: list[str], point_step: int, order: str) -> np.dtype:
    formats, offsets = [], []
    for name in names:
        f = fields[name]
        code = POINTFIELD_TYPES.get(int(f.datatype))
        if code is None:
            raise PointCloud2Error(
                f"PointCloud2 field {name!r} has unknown datatype {f.datatype}; expected 1-8 (INT8..FLOAT64)"
            )
        fmt = np.dtype(order + code)
        size = fmt.itemsize * max(int(f.count), 1)
        if int(f.offset) < 0 or int(f.offset) + size > point_step:
            raise PointCloud2Error(
                f"PointCloud2 field {name!r} (offset {f.offset}, {size} bytes) does not fit in point_step {point_step}"
            )
        formats.append(fmt)  # count > 1: the first element is used
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def _relative_seconds(raw: np.ndarray, stamp_ns: int | None) -> np.ndarray:
    """Per-point times to float64 seconds relative to the stamp; empty when unusable."""
    if raw.size == 0:
        return _EMPTY
    integer = raw.dtype.kind in "iu"
    probe = float(raw[raw.size // 2])  # one sample decides absolute vs relative
    probe_s = probe * 1e-9 if integer else probe
    if integer:
        if stamp_ns is not None and _looks_absolute(probe_s, stamp_ns * 1e-9):
            times = (raw.astype(np.int64) - np.int64(stamp_ns)) * 1e-9
        else:
            times = raw * 1e-9  # float64 result
    else:
        times = raw.astype(np.float64)
        if not np.isfinite(times).all():
            return _EMPTY
        if stamp_ns is not None and _looks_absolute(probe_s, stamp_ns * 1e-9):
            times -= stamp_ns * 1e-9
    if times.size > 1 and times.max() == times.min():
        return _EMPTY  # all equal: no per-point timing (and KISS-ICP deskew aborts on it)
    return times


def time_fields(names: list[str]) -> tuple[str, ...]:
    """The field(s) the per-point time is read from: one of ``TIME_FIELDS``, else a pair of
    ``SPLIT_TIME_FIELDS`` (seconds, nanoseconds), else none."""
    single = next((t for t in TIME_FIELDS if t in names), None)
    if single is not None:
        return (single,)
    return next(((s, ns) for s, ns in SPLIT_TIME_FIELDS if s in names and ns in names), ())


def looks_like_time(name: str) -> bool:
    """A field name a driver would give a per-point time: it contains "time" or "stamp", or is
    "t", "ts" or "offset" (any case)."""
    low = name.lower()
    return "time" in low or "stamp" in low or low in ("t", "ts", "offset")


def unread_time_fields(names: list[str]) -> list[str]:
    """The fields of a cloud that look like a per-point time while no rule reads one (then the scan is
    not deskewed although it may carry times: worth saying)."""
    if time_fields(names):
        return []
    return [n for n in names if looks_like_time(n)]


def _looks_absolute(probe_s: float, stamp_s: float) -> bool:
    return abs(probe_s) > _MAX_RELATIVE_S and abs(probe_s - stamp_s) < 0.5 * abs(probe_s)


def decode_pointcloud2(msg: Any, stamp_ns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Decode ``msg`` into (points (N,3) float64, times (N,) float64 seconds relative to the stamp).

    ``stamp_ns`` defaults to the message's header stamp. Points with a NaN/inf coordinate or at
    exactly (0,0,0) (no-returns) are dropped together with their times. ``times`` is empty when the
    cloud has no time field (``t``, ``time``, ``timestamp``, ``timestamps``, ``offset_time``, or a
    seconds + nanoseconds pair such as ``time_sec`` + ``time_nsec``: ``time_fields``) or it is
    unusable (non-finite, or the same value for every point).
    """
    if stamp_ns is None:
        stamp_ns = header_stamp_ns(msg)
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        raise PointCloud2Error(
            f"PointCloud2 has no {'/'.join(missing)} field (fields: {', '.join(fields) or 'none'}); expected x, y, z"
        )
    n = height * width
    if n == 0:
        return np.empty((0, 3), dtype=np.float64), _EMPTY
    if not 0 < point_step < 2**31:  # numpy's record size is a C int
        raise PointCloud2Error(f"PointCloud2 point_step is {point_step}; expected the size of one point in bytes")
    if height == 1 and row_step < width * point_step:
        row_step = width * point_step  # some writers leave row_step 0 for unorganised clouds
    if row_step < width * point_step:
        raise PointCloud2Error(
            f"PointCloud2 row_step {row_step} is smaller than width*point_step = {width * point_step}"
        )
    time_names = time_fields(list(fields))
    names = ["x", "y", "z", *time_names]
    dtype = _field_dtype(fields, names, point_step, ">" if msg.is_bigendian else "<")

    buf = _as_bytes(msg.data)
    needed = (height - 1) * row_step + width * point_step
    if buf.size < needed:
        raise PointCloud2Error(
            f"PointCloud2 data is {buf.size} bytes, shorter than declared {height}x{width} points "
            f"(point_step {point_step}, row_step {row_step}) = {needed} bytes"
        )
    # One strided view: rows row_step bytes apart, points point_step bytes apart.
    cloud: np.ndarray = np.ndarray((height, width), dtype=dtype, buffer=buf, strides=(row_step, point_step))

    grid = np.empty((height, width, 3), dtype=np.float64)
    for i, axis in enumerate("xyz"):
        col = cloud[axis]
        grid[:, :, i] = col if col.ndim == 2 else col[..., 0]
    points: np.ndarray = grid.reshape(n, 3)
    raw_t = None
    if time_names:
        cols = [cloud[name] for name in time_names]
        cols = [(c if c.ndim == 2 else c[..., 0]).reshape(n) for c in cols]
        raw_t = cols[0]
        if len(cols) == 2:  # seconds + nanoseconds
            secs, nsecs = cols
            if secs.dtype.kind in "iu" and nsecs.dtype.kind in "iu":
                raw_t = secs.astype(np.int64) * np.int64(1_000_000_000) + nsecs.astype(np.int64)  # ns, exact
            else:
                raw_t = secs.astype(np.float64) + nsecs.astype(np.float64) * 1e-9

    # Drop NaN/inf and exact (0,0,0) no-returns, with their times.
    # (|x|+|y|+|z| is NaN/inf for any NaN/inf coordinate and 0 only at the origin: one pass over
    # the points, where isfinite().all(axis=1) & any(axis=1) make several.)
    norm1 = np.abs(points[:, 0])
    norm1 += np.abs(points[:, 1])
    norm1 += np.abs(points[:, 2])
    valid = (norm1 > 0) & (norm1 < np.inf)
    if not valid.all():
        points = points[valid]
        if raw_t is not None:
            raw_t = raw_t[valid]
    times = _relative_seconds(raw_t, stamp_ns) if raw_t is not None else _EMPTY
    return points, times
