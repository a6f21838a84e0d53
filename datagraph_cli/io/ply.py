"""Binary PLY point clouds: the node snapshot format (readable by Open3D, CloudCompare, MeshLab).

Written by hand with numpy because it is tiny, exact about what it writes (float32 x y z, little
endian), and lets the reader refuse malformed or hostile files with a clear error instead of
Open3D's silent empty cloud.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from datagraph_cli.errors import StoreError

_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_MAX_HEADER = 64 * 1024
# A node's points lie within a lidar's range of its trajectory: a coordinate beyond this (or NaN/inf) is
# no position the build wrote, and squaring it (distances, voxel keys) would overflow the geometry.
MAX_COORDINATE_M = 1e6


def write_ply(path: str | os.PathLike, points: np.ndarray) -> int:
    """Write (N,3) points as binary little-endian float32 PLY. Returns the number of bytes written."""
    pts = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 3)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment datagraph node snapshot (odometry frame, metres)\n"
        f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    ).encode("ascii")
    with open(path, "wb") as f:
        f.write(header)
        f.write(pts.data)  # the array's own buffer: tobytes() would copy it first
    return len(header) + pts.nbytes


def read_ply(path: str | os.PathLike) -> np.ndarray:
    """Read the vertices of a binary PLY file as (N,3) float64; StoreError when it is not a readable PLY."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise StoreError(f"cannot read node cloud {path}: {exc.strerror or exc}; rebuild the store") from None
    return parse_ply(data, str(path))


def parse_ply(data: bytes, name: str = "<bytes>") -> np.ndarray:
    """Parse binary PLY bytes into (N,3) float64 vertices; StoreError when malformed or unsupported,
    when a vertex property is declared twice, or when a coordinate is NaN, inf or farther than
    ``MAX_COORDINATE_M`` from the origin (a node's error, not the query's end)."""
    end = data.find(b"end_header\n", 0, _MAX_HEADER)
    if not data.startswith(b"ply\n") or end < 0:
        raise StoreError(f"not a PLY file: {name} (no 'ply' magic or end_header); rebuild the store")
    try:
        props: list[tuple[str, str]] = []  # vertex property name, numpy type code
        fmt, count, in_vertex = None, None, False
        for line in data[:end].decode("ascii", "replace").splitlines()[1:]:
            words = line.split()
            if not words:
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                in_vertex = words[1] == "vertex"
                if in_vertex:
                    count = int(words[2])
                elif count is None:
                    raise StoreError(f"unsupported PLY layout in {name}: vertex must be the first element")
            elif words[0] == "property" and in_vertex:
                if words[1] == "list" or words[1] not in _TYPES:
                    raise StoreError(f"unsupported PLY vertex property in {name}: {line.strip()}")
                if any(words[2] == prop for prop, _ in props):
                    raise StoreError(f"PLY file {name} declares vertex property {words[2]!r} twice; rebuild the store")
                props.append((words[2], _TYPES[words[1]]))
    except (ValueError, IndexError):
        raise StoreError(f"malformed PLY header in {name}; rebuild the store") from None
    if fmt not in ("binary_little_endian", "binary_big_endian") or count is None:
        raise StoreError(f"unsupported PLY format in {name}: {fmt}; expected binary PLY with vertices")
    if count < 0:
        raise StoreError(f"malformed PLY header in {name}: a vertex count of {count}; rebuild the store")
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(n, order + t) for n, t in props])
    if not {"x", "y", "z"} <= set(dtype.names or ()):
        raise StoreError(f"PLY file {name} has no x/y/z vertex properties")
    body = end + len(b"end_header\n")
    if len(data) - body < count * dtype.itemsize:
        raise StoreError(
            f"PLY file {name} is truncated ({len(data) - body} of {count * dtype.itemsize} bytes); rebuild the store"
        )
    verts = np.frombuffer(data, dtype=dtype, count=count, offset=body)
    points = np.column_stack([verts["x"], verts["y"], verts["z"]]).astype(np.float64)
    bad = ~(np.abs(points) <= MAX_COORDINATE_M)  # NaN compares False: caught here too
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        raise StoreError(
            f"PLY file {name}: vertex {row} has coordinate {points[row, col]:g}, not a finite position within "
            f"{MAX_COORDINATE_M:g} m of the origin; rebuild the store"
        )
    return points
