"""Property: on ANY PointCloud2 metadata a decoder might hand us, decode_pointcloud2 either returns a
consistent result or raises PointCloud2Error (a LogError the reader records and skips) - never another
exception, never an allocation sized by a lie in the header.

tests/test_pointcloud2.py already checks valid clouds against a per-point struct reference decode over
random field layouts, paddings, row padding, byte orders, time fields and buffer types; this covers
the gap: malformed and hostile metadata (uint32 fields as the message types declare them).
"""

from __future__ import annotations

from types import SimpleNamespace as NS

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datagraph_cli.io.pointcloud2 import PointCloud2Error, decode_pointcloud2

U32 = st.one_of(st.integers(0, 64), st.integers(0, 2**32 - 1))
NAMES = st.sampled_from(["x", "y", "z", "t", "time", "timestamp", "intensity", ""])


@st.composite
def hostile(draw):
    fields = draw(
        st.lists(
            st.builds(
                lambda n, o, d, c: NS(name=n, offset=o, datatype=d, count=c), NAMES, U32, st.integers(0, 255), U32
            ),
            max_size=7,
        )
    )
    if draw(st.booleans()):  # usually give it x/y/z so the decoder gets past the first check
        fields += [
            NS(
                name=a,
                offset=draw(st.integers(0, 40)),
                datatype=draw(st.sampled_from([1, 2, 3, 4, 5, 6, 7, 8, 9])),
                count=draw(st.integers(0, 3)),
            )
            for a in "xyz"
        ]
    height, width = draw(U32), draw(U32)
    data = draw(st.binary(max_size=600))
    return NS(
        header=NS(stamp=NS(sec=1_700_000_000, nanosec=0), frame_id="f"),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=draw(st.booleans()),
        point_step=draw(U32),
        row_step=draw(U32),
        data=data,
        is_dense=False,
    )


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(hostile())
def test_hostile_metadata_gives_a_result_or_pointcloud2error(m):
    try:
        points, times = decode_pointcloud2(m)
    except PointCloud2Error as err:
        assert str(err) and "\n" not in str(err)
        return
    assert points.dtype == np.float64 and points.ndim == 2 and points.shape[1] == 3
    assert len(points) <= len(m.data) or len(points) == 0
    assert np.isfinite(points).all()
    assert times.size in (0, len(points))


def test_point_step_beyond_a_c_int_is_a_pointcloud2error():
    """A point_step numpy cannot make a record of (2**31 bytes and more), found by the property above."""
    xyz = [NS(name=a, offset=0, datatype=1, count=0) for a in "xyz"]
    m = NS(
        header=NS(stamp=NS(sec=1_700_000_000, nanosec=0), frame_id="f"),
        height=1,
        width=1,
        fields=xyz,
        is_bigendian=False,
        point_step=2**31,
        row_step=0,
        data=b"",
        is_dense=False,
    )
    with pytest.raises(PointCloud2Error) as err:
        decode_pointcloud2(m)
    assert str(err.value) == "PointCloud2 point_step is 2147483648; expected the size of one point in bytes"
