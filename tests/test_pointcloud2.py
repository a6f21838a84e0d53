"""decode_pointcloud2 against a straightforward per-point struct decode, over random layouts."""

from __future__ import annotations

import math
import struct
from types import SimpleNamespace as NS

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from logwriters import expected, make_cloud

from datagraph_cli.errors import LogError
from datagraph_cli.io.pointcloud2 import PointCloud2Error, decode_pointcloud2

STAMP = 1_700_000_000_250_000_000
STRUCT = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
SIZE = {k: struct.calcsize(v) for k, v in STRUCT.items()}


def msg(fields, data, *, height=1, width=None, point_step, row_step=None, big=False, stamp_ns=STAMP, ros1=False):
    width = width if width is not None else len(data) // point_step // height
    stamp = (
        NS(secs=stamp_ns // 10**9, nsecs=stamp_ns % 10**9)
        if ros1
        else NS(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    )
    return NS(
        header=NS(stamp=stamp, frame_id="f"),
        height=height,
        width=width,
        fields=[NS(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
        is_bigendian=big,
        point_step=point_step,
        row_step=row_step if row_step is not None else width * point_step,
        data=data,
    )


def reference_decode(m, stamp_ns):
    """Per point, per field, with struct: the obviously-correct decoder."""
    order = ">" if m.is_bigendian else "<"
    f = {x.name: x for x in m.fields}
    tname = next((n for n in ("t", "time", "timestamp", "timestamps", "offset_time") if n in f), None)
    pts, ts = [], []

    def get(name: str, base: int):
        return struct.unpack_from(order + STRUCT[f[name].datatype], m.data, base + f[name].offset)[0]

    for r in range(m.height):
        for c in range(m.width):
            base = r * m.row_step + c * m.point_step
            p = [float(get(a, base)) for a in "xyz"]
            if not all(math.isfinite(v) for v in p) or p == [0.0, 0.0, 0.0]:
                continue
            pts.append(p)
            if tname:
                v = get(tname, base)
                if f[tname].datatype <= 6:  # integer: nanoseconds
                    ts.append(
                        (v - stamp_ns) * 1e-9
                        if abs(v * 1e-9) > 1 and abs(v * 1e-9 - stamp_ns * 1e-9) < abs(v * 1e-9) / 2
                        else v * 1e-9
                    )
                else:
                    ts.append(v - stamp_ns * 1e-9 if abs(v) > 1 and abs(v - stamp_ns * 1e-9) < abs(v) / 2 else v)
    t = np.array(ts, dtype=float)
    if tname is None or not np.isfinite(t).all() or (t.size > 1 and t.max() == t.min()):
        t = np.empty(0)
    return np.array(pts, dtype=float).reshape(-1, 3), t


@st.composite
def clouds(draw):
    """A random PointField layout, padding, byte order, time field and type, organisation."""
    xyz_type = draw(st.sampled_from([7, 8, 3, 5]))
    time_name = draw(st.sampled_from([None, "t", "time", "timestamp", "timestamps", "offset_time"]))
    time_type = draw(st.sampled_from([6, 8, 7, 5])) if time_name else None
    absolute = draw(st.booleans()) and time_type == 8  # PointField has no uint64: absolute times are f64
    extra = draw(st.lists(st.sampled_from([2, 4, 7]), max_size=3))
    names = ["x", "y", "z"] + ([time_name] if time_name else []) + [f"e{i}" for i in range(len(extra))]
    types = [xyz_type] * 3 + ([time_type] if time_name else []) + extra
    order = draw(st.permutations(list(range(len(names)))))
    fields, off = [], 0
    for i in order:
        off += draw(st.integers(0, 3))  # padding, unaligned on purpose
        fields.append((names[i], off, types[i], 1))
        off += SIZE[types[i]]
    point_step = off + draw(st.integers(0, 8))
    height = draw(st.integers(1, 4))
    width = draw(st.integers(1, 12))
    row_step = width * point_step + draw(st.integers(0, 9))
    big = draw(st.booleans())
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    ord_ = ">" if big else "<"
    data = bytearray(rng.integers(0, 256, height * row_step, dtype=np.uint8).tobytes())
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            kind = rng.integers(0, 10)
            for n, o, d, _ in fields:
                fmt = ord_ + STRUCT[d]
                if n in "xyz":
                    v = 0 if kind == 0 else (float("nan") if kind == 1 and d >= 7 else rng.integers(-50, 50))
                    v = v if d >= 7 else int(v if v == v else 0)
                elif n == time_name:
                    rel = rng.uniform(0, 0.1)
                    if d in (5, 6):
                        v = int(rel * 1e9)
                    elif d == 8:
                        v = rel + (STAMP * 1e-9 if absolute else 0)
                    else:
                        v = rel
                else:
                    continue
                struct.pack_into(fmt, data, base + o, v)
    return msg(fields, bytes(data), height=height, width=width, point_step=point_step, row_step=row_step, big=big)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(clouds(), st.sampled_from(["bytes", "bytearray", "memoryview", "numpy"]))
def test_matches_reference_decode(m, kind):
    want_p, want_t = reference_decode(m, STAMP)
    wrap = {
        "bytes": bytes,
        "bytearray": bytearray,
        "memoryview": memoryview,
        "numpy": lambda b: np.frombuffer(b, dtype=np.uint8),
    }[kind]
    m.data = wrap(m.data)
    p, t = decode_pointcloud2(m, STAMP)
    assert p.dtype == np.float64 and p.shape == want_p.shape
    np.testing.assert_array_equal(p, want_p)
    assert t.dtype == np.float64
    assert t.shape == want_t.shape
    np.testing.assert_allclose(t, want_t, rtol=0, atol=1e-9)
    assert t.size in (0, len(p))


def f32_cloud(points, times=None, tname="t", ttype=6, **kw):
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]
    step = 16
    if times is not None:
        fields.append((tname, 12, ttype, 1))
    rec = np.zeros(
        len(points),
        dtype=np.dtype(
            {
                "names": ["x", "y", "z", "t"],
                "formats": ["<f4"] * 3 + [{6: "<u4", 7: "<f4"}[ttype]],
                "offsets": [0, 4, 8, 12],
                "itemsize": step,
            }
        ),
    )
    pts = np.asarray(points, float)
    for i, a in enumerate("xyz"):
        rec[a] = pts[:, i]
    if times is not None:
        rec["t"] = times
    return msg(fields, rec.tobytes(), point_step=step, **kw)


def test_drops_nan_inf_and_origin_with_their_times():
    pts = [[1, 2, 3], [0, 0, 0], [np.nan, 1, 1], [4, 5, 6], [np.inf, 0, 0], [0, 0, 1e-3]]
    p, t = decode_pointcloud2(f32_cloud(pts, [10, 20, 30, 40, 50, 60]))
    np.testing.assert_array_equal(p, np.array([[1, 2, 3], [4, 5, 6], [0, 0, np.float32(1e-3)]]))
    np.testing.assert_allclose(t, [10e-9, 40e-9, 60e-9])


def test_header_stamp_ros1_and_ros2_attrs():
    p2, _ = decode_pointcloud2(f32_cloud([[1, 1, 1]], None))
    p1, _ = decode_pointcloud2(f32_cloud([[1, 1, 1]], None, ros1=True))
    np.testing.assert_array_equal(p1, p2)


def test_absolute_float_seconds_made_relative():
    rel = np.array([0.0, 0.05, 0.1])
    m = msg([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("timestamp", 16, 8, 1)], b"", point_step=24, width=3)
    rec = np.zeros(
        3, dtype=np.dtype({"names": ["x", "timestamp"], "formats": ["<f4", "<f8"], "offsets": [0, 16], "itemsize": 24})
    )
    rec["x"] = 1
    rec["timestamp"] = STAMP * 1e-9 + rel
    m.data = rec.tobytes()
    _, t = decode_pointcloud2(m)
    np.testing.assert_allclose(t, rel, atol=1e-6)


def test_relative_times_near_zero_stamp_stay_relative():
    _, t = decode_pointcloud2(
        f32_cloud([[1, 1, 1], [2, 2, 2]], [0.01, 0.09], tname="time", ttype=7, stamp_ns=50_000_000)
    )
    np.testing.assert_allclose(t, [0.01, 0.09], rtol=1e-6)


def test_unusable_times_are_empty():
    _, t = decode_pointcloud2(f32_cloud([[1, 1, 1], [2, 2, 2]], [np.nan, 0.1], tname="time", ttype=7))
    assert t.size == 0
    _, t = decode_pointcloud2(f32_cloud([[1, 1, 1], [2, 2, 2]], [0, 0]))
    assert t.size == 0  # all equal: no timing, and KISS-ICP deskew would abort on it
    _, t = decode_pointcloud2(f32_cloud([[1, 1, 1], [2, 2, 2]], None))
    assert t.size == 0


def test_first_time_field_in_priority_order_wins():
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("offset_time", 12, 6, 1), ("time", 16, 7, 1)]
    rec = np.zeros(
        2,
        dtype=np.dtype(
            {"names": ["x", "o", "time"], "formats": ["<f4", "<u4", "<f4"], "offsets": [0, 12, 16], "itemsize": 20}
        ),
    )
    rec["x"] = 1
    rec["o"] = [1000, 2000]
    rec["time"] = [0.5, 0.25]
    _, t = decode_pointcloud2(msg(fields, rec.tobytes(), point_step=20))
    np.testing.assert_allclose(t, [0.5, 0.25])


def test_organised_cloud_with_row_padding():
    h, w = 3, 4
    pts = np.arange(1, h * w * 3 + 1, dtype=float).reshape(h * w, 3)
    base = f32_cloud(pts, np.arange(h * w))
    rows = [base.data[r * w * 16 : (r + 1) * w * 16] + b"\xff" * 7 for r in range(h)]
    m = msg(
        [(f.name, f.offset, f.datatype, f.count) for f in base.fields],
        b"".join(rows),
        height=h,
        width=w,
        point_step=16,
        row_step=w * 16 + 7,
    )
    p, t = decode_pointcloud2(m)
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_allclose(t, np.arange(h * w) * 1e-9)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (
            lambda m: setattr(m, "data", m.data[:-1]),
            "PointCloud2 data is 31 bytes, shorter than declared 1x2 points (point_step 16, row_step 32) = 32 bytes",
        ),
        (lambda m: setattr(m, "fields", m.fields[1:]), "PointCloud2 has no x field (fields: y, z); expected x, y, z"),
        (
            lambda m: setattr(m, "point_step", 8),
            "PointCloud2 field 'z' (offset 8, 4 bytes) does not fit in point_step 8",
        ),
        (
            lambda m: setattr(m, "fields", m.fields + [NS(name="time", offset=12, datatype=9, count=1)]),
            "PointCloud2 field 'time' has unknown datatype 9; expected 1-8 (INT8..FLOAT64)",
        ),
    ],
)
def test_malformed_messages_raise_pointcloud2error(mutate, message):
    m = f32_cloud([[1, 2, 3], [4, 5, 6]], None)
    mutate(m)
    with pytest.raises(PointCloud2Error) as err:
        decode_pointcloud2(m)
    assert str(err.value) == message
    assert isinstance(err.value, LogError)


def test_full_ouster_frame_matches_what_was_written():
    """A whole 64x2048 organised Ouster-layout frame (point_step 48, ``t`` u32 ns), a third of it
    no-returns: the decoder keeps exactly the valid points, in order, with their times."""
    rng = np.random.default_rng(1)
    n = 64 * 2048
    pts = rng.uniform(-30, 30, (n, 3))
    pts[::3] = 0
    scan = (STAMP, pts, np.linspace(0, 0.1, n))
    c = make_cloud(scan, "ouster", height=64)
    m = msg(c.fields, c.data, height=64, width=2048, point_step=48)
    want_p, want_t = expected(scan, "ouster")
    p, t = decode_pointcloud2(m)
    assert len(want_p) == n - len(range(0, n, 3))
    np.testing.assert_array_equal(p, want_p)
    np.testing.assert_allclose(t, want_t, rtol=0, atol=1e-9)
