"""PNG encoding of the pictures sent to an LMM (the payload's views)."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
from PIL import Image

_PNG_COLOUR_TYPES = {"L": 0, "RGB": 2, "RGBA": 6}  # 8 bits per sample


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bytes(img: Image.Image) -> bytes:
    """PNG-encode an image.

    The views are flat colours on white, where PNG's row filters only make the data less repetitive,
    and Pillow's encoder spends most of its time choosing a filter for every row (at any zlib level).
    So plain 8-bit L/RGB/RGBA images are written here unfiltered at zlib level 3: for the node views
    ~2.4x less CPU than Pillow at level 3, and ~17% fewer bytes. Anything else goes through Pillow."""
    colour_type = _PNG_COLOUR_TYPES.get(img.mode)
    if colour_type is None or img.width * img.height == 0 or img.info.keys() & {"transparency", "icc_profile"}:
        buf = io.BytesIO()
        img.save(buf, format="PNG", optimize=False)
        return buf.getvalue()
    rows = np.zeros((img.height, 1 + len(img.mode) * img.width), dtype=np.uint8)  # each row: filter 0, samples
    rows[:, 1:] = np.frombuffer(img.tobytes(), dtype=np.uint8).reshape(img.height, -1)
    header = struct.pack(">IIBBBBB", img.width, img.height, 8, colour_type, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"IDAT", zlib.compress(rows.data, 3))
        + _png_chunk(b"IEND", b"")
    )
