"""A node's LMM payload: the question-independent part of the openai backend's request.

The payload (``Prepared``) is the node's geometry summary (``geometry.measure``'s ``summary_text``),
the list of its measured objects (ids, centres, sizes: what a model can point at by id), PNG views of
its point cloud (``render.views``: top-down and oblique) and the top view's pixel-to-metre transform
(what a model can point at by pixel). Making it is CPU work only, so it is made ahead of the model
call, kept in the store's cache (``payloads`` table, under ``payload_key``) and shared by every
question and every model.

Also here: the token estimates reported with each answer (``image_tokens``, ``text_tokens``).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datagraph_cli.errors import InputError, LMMError
from datagraph_cli.types import NodeSnapshot

DescribeFn = Callable[[np.ndarray, np.ndarray], str]  # (points, position) -> summary text
RenderFn = Callable[..., Sequence[tuple[str, Any]]]  # (points, position, orientation, size=) -> [(name, PIL image)]


MAX_LISTED_OBJECTS = 8  # objects listed to the model: the node's own, nearest first (a bounded prompt)


@dataclass(frozen=True)
class Prepared:
    """The question-independent part of one node's request: the geometry summary, the PNG views, and
    what detections are checked against.

    ``objects``: the measured objects listed to the model, each ``{"id", "centre": [x, y, z],
    "size": [length, width, height], "shape"}`` (odometry frame, m): the node's own (as the builtin
    analyst counts them: not beyond a wall or door opening, not nearer another place). ``top``: the top view's transform
    ``{"centre": [x, y], "px_per_m", "width", "height"}`` (``render.views.top_view_pixel``), or None.
    ``floor_z``: the floor's height at the node, or None."""

    summary: str
    views: list[tuple[str, int, int, bytes]]  # (name, width, height, PNG bytes)
    objects: list[dict[str, Any]] = field(default_factory=list)
    top: dict[str, Any] | None = None
    floor_z: float | None = None

    def to_bytes(self) -> bytes:
        """One blob: a JSON head line (summary, objects, transform, view names and sizes), then the
        PNGs back to back."""
        head = {
            "summary": self.summary,
            "views": [[n, w, h, len(png)] for n, w, h, png in self.views],
            "objects": self.objects,
            "top": self.top,
            "floor_z": self.floor_z,
        }
        return json.dumps(head).encode() + b"\n" + b"".join(png for *_, png in self.views)

    @classmethod
    def from_bytes(cls, blob: bytes) -> Prepared | None:
        """None when the blob is not one (a damaged cache entry is just recomputed)."""
        try:
            head_raw, _, rest = bytes(blob).partition(b"\n")
            head = json.loads(head_raw)
            views, at = [], 0
            for name, w, h, n in head["views"]:
                png = rest[at : at + int(n)]
                if len(png) != int(n) or not png.startswith(b"\x89PNG"):
                    return None
                views.append((str(name), int(w), int(h), png))
                at += int(n)
            if at != len(rest) or not views:
                return None
            objects, top, floor_z = head.get("objects") or [], head.get("top"), head.get("floor_z")
            if not isinstance(objects, list) or not (top is None or isinstance(top, dict)):
                return None
            return cls(str(head["summary"]), views, objects, top, None if floor_z is None else float(floor_z))
        except (ValueError, KeyError, TypeError):
            return None

    def object_lines(self) -> str:
        """The object list as the model reads it, one line per object (empty without objects)."""
        if not self.objects:
            return ""
        rows = [
            f"{o['id']}: ({o['centre'][0]:.2f}, {o['centre'][1]:.2f}) "
            f"{o['size'][0]:.2f}x{o['size'][1]:.2f}x{o['size'][2]:.2f} {o['shape']}"
            for o in self.objects
        ]
        head = "Objects here (id: (x, y) length x width x height m, shape):"
        return head + "\n" + "\n".join(rows)

    def top_line(self) -> str:
        """How a top-view pixel maps to metres, as the model reads it (empty without the transform)."""
        t = self.top
        if not t:
            return ""
        s, (cx, cy) = float(t["px_per_m"]), t["centre"]
        x0, y0 = cx - t["width"] / 2 / s, cy + t["height"] / 2 / s
        return f"Top view pixel (u, v) from its top left: x = {x0:.2f} + u / {s:.2f}, y = {y0:.2f} - v / {s:.2f} m."


def check_image_size(size: int) -> int:
    """The view size in px as an int, or InputError when outside 16..4096."""
    if not 16 <= int(size) <= 4096:
        raise InputError(f"`image_size` must be 16..4096 px, got {size}", param="image_size")
    return int(size)


def payload_key(content_hash: str, image_size: int, prompt_version: str) -> str:
    """Cache key of a node's payload made by the default describe and render: its content, the image
    size, the prompt and datagraph versions. The endpoint and model do not enter: the same payload
    serves every model."""
    from datagraph_cli import __version__

    parts = ["payload", content_hash, int(image_size), prompt_version, __version__]
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()


def _measured(points: np.ndarray, position: np.ndarray) -> tuple[str, list[dict[str, Any]], float | None]:
    """The default description: the summary text, the objects to list (the node's own, at most
    ``MAX_LISTED_OBJECTS``, nearest the node first; the summary then counts them without describing
    them again) and the floor's height."""
    # Imported when first used: the geometry layer is not needed until a payload is made.
    from datagraph_cli.geometry.measure import measure, summary_text

    m = measure(points, position)
    at = np.asarray(position, float).ravel()[:2]
    own = [o for o in m.objects if o.in_node_area and o.nearer_node is None]
    own.sort(key=lambda o: float(np.hypot(o.centre[0] - at[0], o.centre[1] - at[1])))
    objects = [
        {"id": o.id, "centre": o.centre, "size": [o.length, o.width, o.height], "shape": o.shape}
        for o in own[:MAX_LISTED_OBJECTS]
    ]
    return summary_text(m, describe_objects=not objects), objects, m.floor_z


def _default_render(points: np.ndarray, position: np.ndarray, orientation: np.ndarray, size: int = 512) -> Any:
    from datagraph_cli.render.views import render_node_views

    return render_node_views(points, position, orientation, size=size)


def _png(image: Any) -> bytes:
    from datagraph_cli.render.png import png_bytes

    return png_bytes(image)


def make_payload(
    snapshot: NodeSnapshot, image_size: int, describe: DescribeFn | None = None, render: RenderFn | None = None
) -> Prepared:
    """A node's payload: the geometry summary, the objects, the PNG views and the top view's
    transform (CPU only).

    ``describe(points, position) -> str`` and ``render(points, position, orientation, size=) ->
    [(name, PIL image)]`` default to ``geometry.measure.summary_text(measure(points, position))``
    (with the measured objects listed) and ``render.views.render_node_views``; a custom ``describe``
    lists no objects. The transform is the ``top`` view's ``info["transform"]`` when it has one."""
    render = render or _default_render
    points = np.asarray(snapshot.points, dtype=np.float64).reshape(-1, 3)
    objects: list[dict[str, Any]] = []
    floor_z = None
    if describe is None:
        summary, objects, floor_z = _measured(points, snapshot.position)
    else:
        summary = describe(points, snapshot.position)
    views = list(render(points, snapshot.position, snapshot.orientation, size=int(image_size)))
    if not views:
        raise LMMError(f"the renderer returned no views for node {snapshot.node_id}: nothing to show the model")
    top = None
    for name, image in views:
        t = getattr(image, "info", {}).get("transform")
        if name == "top" and isinstance(t, dict):
            top = {
                "centre": list(t["centre"]),
                "px_per_m": float(t["px_per_m"]),
                "width": image.width,
                "height": image.height,
            }
    images = [(name, int(image.width), int(image.height), _png(image)) for name, image in views]
    return Prepared(summary.strip(), images, objects, top, floor_z)


def image_tokens(width: int, height: int) -> int:
    """Estimated input tokens of one image, by OpenAI's published rule for high-detail images.

    Scale down to fit 2048 x 2048, then down so the shortest side is at most 768 px, then count
    512 px tiles: ``85 + 170 * tiles``. A 512 x 512 image is 1 tile -> 255 tokens; 1024 x 1024 ->
    768 x 768 -> 4 tiles -> 765. Other models (LLaVA, Qwen-VL, Gemma) count differently; this is
    an order-of-magnitude estimate for budgeting, not a bill.
    """
    w, h = float(width), float(height)
    if max(w, h) > 2048:
        s = 2048 / max(w, h)
        w, h = w * s, h * s
    if min(w, h) > 768:
        s = 768 / min(w, h)
        w, h = w * s, h * s
    tiles = math.ceil(w / 512) * math.ceil(h / 512)
    return 85 + 170 * tiles


def text_tokens(text: str) -> int:
    """Estimated tokens of text: characters / 4 (the usual rule of thumb for English)."""
    return math.ceil(len(text) / 4)


# --------------------------------------------------------------------------------------------------
# Camera keyframes

VIEWS = ("lidar", "camera", "both")
CAMERA_PROMPT_VERSION = "camera-2"  # bump when the keyframes' part of a request changes


def check_views(views: str | None) -> str | None:
    """``views`` as given (None: both when the node has keyframes, else lidar), InputError otherwise."""
    if views is None:
        return None
    v = str(views).strip().lower()
    if v not in VIEWS:
        raise InputError(f"`views` must be one of {', '.join(VIEWS)}, got {views!r}", param="views")
    return v


def check_max_images(max_images: int) -> int:
    if not 1 <= int(max_images) <= 32:
        raise InputError(f"`max_images` must be 1..32 images per request, got {max_images}", param="max_images")
    return int(max_images)


@dataclass(frozen=True)
class CameraView:
    """One keyframe as sent: its name in the request, size, JPEG bytes, what it shows, and the
    keyframe it is (``types.KeyframeImage``: a detection pointed at in it is placed by it)."""

    name: str
    width: int
    height: int
    jpeg: bytes
    caption: str
    keyframe: Any = None


def pick_keyframes(images: Sequence[Any], budget: int) -> list[Any]:
    """At most ``budget`` of a node's keyframes, spread evenly over them (store order: by camera,
    then time)."""
    if budget <= 0:
        return []
    if len(images) <= budget:
        return list(images)
    step = len(images) / budget
    return [images[int(i * step)] for i in range(budget)]


def camera_views(images: Sequence[Any], budget: int, size: int) -> list[CameraView]:
    """The keyframes to send (``pick_keyframes``), each read from the store, checked against its
    sha256 (StoreError otherwise: the store was changed after it was built) and scaled to at most
    ``size`` px on its long side (a JPEG already that small is sent as stored)."""
    import io

    from PIL import Image

    out = []
    for k in pick_keyframes(images, budget):
        data = k.read()
        width, height = k.width, k.height
        if max(width, height) > size:
            img = Image.open(io.BytesIO(data))
            img.thumbnail((size, size), Image.Resampling.LANCZOS)
            buf = io.BytesIO()
            img.convert("RGB" if img.mode != "L" else "L").save(buf, "JPEG", quality=85)
            data, (width, height) = buf.getvalue(), img.size
        name = f"camera {k.camera} {Path(k.file).stem.rsplit('_', 1)[-1]}"
        caption = f"{name} (t = {k.stamp:.1f} s, robot heading {k.heading_deg:.0f} deg)"
        out.append(CameraView(name, int(width), int(height), data, caption, k))
    return out
