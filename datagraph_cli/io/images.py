"""Camera images from a log: ``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage`` -> ``CameraFrame``.

``decode_frame(msg, msgtype)`` reads one message of either type. Raw images: ``rgb8``, ``bgr8``,
``rgba8``, ``bgra8``, ``mono8`` (``8UC1``) and 16-bit mono (``mono16``, ``16UC1``, scaled to 8 bits
by the image's own 0.5-99.5 percentile range: a depth or thermal image's values are not grey levels).
Compressed images: JPEG and PNG (16-bit PNG scaled as mono16), told by their bytes, not by the
``format`` text (drivers write ``jpeg``, ``rgb8; jpeg compressed bgr8``, ``png``...).

A frame keeps its source (the compressed bytes, or the raw pixels) and decodes on demand: the build
looks at every frame small (``gray``, for sharpness) and at few of them whole (``image``).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np

from datagraph_cli.io.pointcloud2 import header_stamp_ns

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)

RAW_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8uc1", "mono16", "16uc1")
JPEG_MAGIC = b"\xff\xd8\xff"
# Frames are judged (sharpness) at this long side: a JPEG decodes at 1/2, 1/4 or 1/8 scale for the
# price of a fraction of its pixels, and motion blur of a few pixels at full size still shows.
GRAY_SIDE = 160
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass(slots=True)
class CameraFrame:
    """One camera image: its header stamp, frame, position on its topic, size, and its source.

    ``compressed``: the JPEG or PNG bytes (``kind`` ``jpeg``/``png``), else ``pixels``: (H, W, 3) RGB
    or (H, W) grey, uint8."""

    stamp_ns: int
    frame_id: str
    index: int
    width: int
    height: int
    kind: str  # "jpeg", "png" or "raw"
    compressed: bytes | None = None
    pixels: np.ndarray | None = None

    def image(self) -> Any:
        """The whole image as a PIL image (RGB or L)."""
        from PIL import Image

        if self.pixels is not None:
            return Image.fromarray(self.pixels)
        assert self.compressed is not None
        return _open_compressed(self.compressed)

    def gray(self, max_side: int = GRAY_SIDE) -> np.ndarray:
        """The image in grey (float32, 0-255), at most about ``max_side`` px on its long side (a JPEG
        is decoded at a reduced scale straight away, which is what makes looking at every frame cheap)."""
        from PIL import Image

        if self.pixels is not None:
            img = Image.fromarray(self.pixels)
        else:
            assert self.compressed is not None
            img = Image.open(io.BytesIO(self.compressed))
            if self.kind == "jpeg":
                scale = max(1, max(self.width, self.height) // max_side)
                img.draft("L", (max(1, self.width // scale), max(1, self.height // scale)))
            img = _as_8bit(img)
        img = img.convert("L")
        if max(img.size) > 1.5 * max_side:
            s = max_side / max(img.size)
            img = img.resize((max(1, round(img.width * s)), max(1, round(img.height * s))), Image.Resampling.BILINEAR)
        return np.asarray(img, dtype=np.float32)


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian of a grey image: high for a sharp image, low for a blurred one (motion
    blur spreads every edge). Comparable between frames of one camera at one size, not across cameras."""
    g = np.asarray(gray, dtype=np.float32)
    if g.shape[0] < 3 or g.shape[1] < 3:
        return 0.0
    lap = g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1] - 4.0 * g[1:-1, 1:-1]
    return float(lap.var())


def decode_frame(msg: Any, msgtype: str, index: int) -> CameraFrame:
    """One Image or CompressedImage message as a ``CameraFrame``; ValueError naming what is wrong."""
    stamp_ns = header_stamp_ns(msg)
    frame_id = str(msg.header.frame_id)
    if msgtype == COMPRESSED_IMAGE:
        data = bytes(msg.data)
        kind = "jpeg" if data.startswith(JPEG_MAGIC) else "png" if data.startswith(PNG_MAGIC) else ""
        if not kind:
            raise ValueError(f"compressed image format {str(msg.format)!r} is neither JPEG nor PNG")
        width, height = jpeg_size(data) if kind == "jpeg" else png_size(data)
        return CameraFrame(stamp_ns, frame_id, index, width, height, kind, compressed=data)
    pixels = raw_pixels(
        str(msg.encoding), int(msg.height), int(msg.width), int(msg.step), bool(msg.is_bigendian), msg.data
    )
    return CameraFrame(stamp_ns, frame_id, index, pixels.shape[1], pixels.shape[0], "raw", pixels=pixels)


def png_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk."""
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise ValueError("PNG without an IHDR chunk")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's first start-of-frame marker (ValueError when it has none)."""
    pos, n = 2, len(data)
    while pos + 9 <= n:
        if data[pos] != 0xFF:
            raise ValueError("JPEG markers out of step")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            pos += 2
            continue
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOFn
            height = int.from_bytes(data[pos + 5 : pos + 7], "big")
            width = int.from_bytes(data[pos + 7 : pos + 9], "big")
            if not width or not height:
                raise ValueError("JPEG with a zero-sized frame")
            return width, height
        pos += 2 + length
    raise ValueError("JPEG without a frame header (SOF marker)")


def raw_pixels(encoding: str, height: int, width: int, step: int, bigendian: bool, data: Any) -> np.ndarray:
    """A raw ``sensor_msgs/Image``'s pixels as (H, W, 3) RGB or (H, W) grey uint8."""
    enc = encoding.strip().lower()
    if enc not in RAW_ENCODINGS:
        raise ValueError(f"image encoding {encoding!r} is not read (rgb8, bgr8, rgba8, bgra8, mono8, mono16)")
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(enc, 1)
    depth = 2 if enc in ("mono16", "16uc1") else 1
    if height <= 0 or width <= 0 or step < width * channels * depth:
        raise ValueError(f"image of {width}x{height} px with a row step of {step} bytes is inconsistent")
    buf = np.frombuffer(memoryview(data).cast("B") if not isinstance(data, np.ndarray) else data, dtype=np.uint8)
    if len(buf) < height * step:
        raise ValueError(f"image data holds {len(buf)} bytes, {height} rows of {step} need {height * step}")
    rows = buf[: height * step].reshape(height, step)[:, : width * channels * depth]
    if depth == 2:
        values = rows.copy().view(">u2" if bigendian else "<u2").reshape(height, width)
        return scale_16bit(values)
    if channels == 1:
        return np.ascontiguousarray(rows.reshape(height, width))
    px = rows.reshape(height, width, channels)[:, :, :3]
    if enc.startswith("bgr"):
        px = px[:, :, ::-1]
    return np.ascontiguousarray(px)


def scale_16bit(values: np.ndarray) -> np.ndarray:
    """16-bit grey to 8 bits by the image's 0.5-99.5 percentile range (zeros, a depth camera's
    "no return", left out of the range)."""
    v = values.astype(np.float32)
    valid = v[v > 0]
    if not len(valid):
        return np.zeros(values.shape, dtype=np.uint8)
    lo, hi = np.percentile(valid, [0.5, 99.5])
    if hi <= lo:
        hi = lo + 1.0
    return np.clip((v - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)


def _as_8bit(img: Any) -> Any:
    """A PIL image in an 8-bit mode (RGB or L): 16-bit grey PNGs are scaled as mono16."""
    from PIL import Image

    if img.mode in ("RGB", "L"):
        return img
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        return Image.fromarray(scale_16bit(np.asarray(img)))
    return img.convert("RGB")


def _open_compressed(data: bytes) -> Any:
    from PIL import Image

    img = Image.open(io.BytesIO(data))
    img.load()
    return _as_8bit(img)
