"""The OpenAI-compatible backend: one node's question as one ``/chat/completions`` request.

``OpenAIBackend`` talks to any OpenAI-compatible endpoint (Ollama, vLLM, llama.cpp server, LM Studio,
a cloud API). Per node it sends a system prompt, the question, and the node's payload
(``backends.payload``: a text summary of its measured geometry and PNG views of its point cloud),
and reads the reply (``parse_reply``: a JSON object, fenced or embedded JSON, or plain text).

Thread-safe: the backend keeps only immutable settings and one shared ``httpx.Client`` (documented
by httpx as safe to share between threads); the query engine calls it from several threads at once.

Retries: HTTP 429/5xx and broken connections are retried with exponential backoff (equal jitter) or
the server's Retry-After, both capped; refused connections, DNS failures and timeouts are not (they
are configuration problems). Every failure is one ``LMMError`` line naming the server and the fix.

Bounds on a reply, whatever the server sends: the body is read as a stream and given up past
``MAX_REPLY_BYTES`` decompressed (an error body is cut at ``MAX_ERROR_BYTES``); the answer text kept is
at most ``MAX_ANSWER_CHARS`` characters (cut, ending in ``ANSWER_CUT``); ``timeout`` bounds each whole
attempt, connect to last body byte (a server that sends a header line or a byte now and then is cut
off at the deadline).
A reply that cannot be used (not JSON, nested past the parser's depth, no choices) is an LMMError;
text is never refused for its characters (lone surrogates become U+FFFD), nor a reply for its
``usage`` (only finite numbers are kept).

The API key is sent as ``Authorization: Bearer`` and is never printed, logged, put in error
messages, reprs or ``Answer.details`` (so it never reaches the answer cache either). A server that
echoes it (or the URL's ``user:password``, which httpx sends as Basic auth) in its answer or its
errors gets each secret replaced by ``***`` before the answer is returned or the error raised. A URL
with ``user:password`` and an API key together are refused: both would be the Authorization header.
"""

from __future__ import annotations

import base64
import email.utils
import hashlib
import json
import logging
import math
import random
import re
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np

from datagraph_cli.backends.deadline import DeadlineBackend, attempt_deadline, deadline_transport
from datagraph_cli.backends.payload import (
    CAMERA_PROMPT_VERSION,
    CameraView,
    DescribeFn,
    Prepared,
    RenderFn,
    camera_views,
    check_image_size,
    check_max_images,
    check_views,
    image_tokens,
    make_payload,
    payload_key,
    text_tokens,
)
from datagraph_cli.errors import InputError, LMMError
from datagraph_cli.types import MAX_EVIDENCE_CHARS, MAX_LABEL_CHARS, Answer, Detection, NodeSnapshot, finite_floats

log = logging.getLogger(__name__)

# Bump whenever SYSTEM_PROMPT, the user message layout or the images sent change: it is part of the
# answer-cache key, so a bump invalidates answers given to the old prompt.
PROMPT_VERSION = "openai-2"

SYSTEM_PROMPT = (
    "You are reviewing a robot's lidar map after a mission. You see ONE area (one place) of the map: "
    "a summary of its measured geometry and objects, and images of its 3D point cloud (coloured by "
    "height; a top-down view and an oblique view). Answer only from what this area shows; if it does "
    'not show enough to decide, say so and use null. Reply with one JSON object only: {"answer": '
    '"<one or two sentences>", "found": true | false | null, "detections": [...]}; found: the thing asked '
    "about is here (true), clearly absent (false), or you cannot tell (null); detections: each thing "
    'found, once: {"label": "<what>", "object": <listed id>} or, if not listed, {"label": "<what>", '
    '"pixel": [u, v]} in the top view; add "confidence" (0-1) and a short "evidence".'
)

# Said after SYSTEM_PROMPT when the request carries camera keyframes.
CAMERA_PROMPT = (
    " Some images are photographs from the robot's camera, taken while it was in this area (named "
    "'camera ...' in the list of images, with the time and the robot's heading): use them for what a "
    "point cloud cannot show (colour, text, a door's state, smoke). A thing seen in a photograph is "
    "reported by its listed object id when one matches, else as "
    '{"label": "<what>", "image": "<the photograph\'s name, e.g. camera front 0>", "pixel": [u, v]} at the '
    "thing in that photograph (u, v px from its top left)."
)
CAMERA_ONLY_PROMPT = (
    "You are reviewing a robot's camera images after a mission. You see ONE area (one place) of the map: "
    "a summary of its measured geometry and objects, and photographs from the robot's camera taken there. "
    "Answer only from what this area shows; if it does not show enough to decide, say so and use null. "
    'Reply with one JSON object only: {"answer": "<one or two sentences>", "found": true | false | null, '
    '"detections": [...]}; found: the thing asked about is here (true), clearly absent (false), or you '
    'cannot tell (null); detections: each thing found, once: {"label": "<what>", "object": <listed id>} or '
    '{"label": "<what>", "image": "<the photograph\'s name, e.g. camera front 0>", "pixel": [u, v]} at the '
    'thing in that photograph (u, v px from its top left); add "confidence" (0-1) and a short "evidence".'
)

MAX_DETECTIONS = 50  # detections read from one reply
SNAPSHOT_MARGIN_M = 0.5  # a pixel detection farther than this from every point of the node is outside it

RETRY_STATUS = frozenset({429, 500, 502, 503, 504, 507, 529})
# Transport errors that mean "the connection broke mid-request" (reset, closed without reply): retried.
# ConnectError (refused, DNS) and timeouts are not: they are configuration problems, and retrying a
# 120 s timeout four times would stall a query for ten minutes.
RETRY_TRANSPORT = (httpx.ReadError, httpx.WriteError, httpx.RemoteProtocolError, httpx.PoolTimeout)

MAX_REPLY_BYTES = 4 * 1024 * 1024  # a reply body, decompressed: a chat completion is a few KB
MAX_ERROR_BYTES = 64 * 1024  # an error body: only its message is quoted
MAX_ANSWER_CHARS = 16 * 1024  # the answer text kept (printed and cached)
MAX_PARSED_CHARS = 64 * 1024  # the reply text searched for a JSON object
ANSWER_CUT = " [... answer cut at 16 KB]"


# --------------------------------------------------------------------------------------------------
# Reply parsing

_THINK = re.compile(r"<think>.*?(?:</think>|\Z)", re.DOTALL | re.IGNORECASE)  # closed or cut off
_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.DOTALL)
_SURROGATE = re.compile("[\ud800-\udfff]")


def _text(value: str) -> str:
    """``value`` with lone surrogates (JSON escapes such as "\\ud800") replaced: encodable as UTF-8."""
    return _SURROGATE.sub("\ufffd", value)


def _as_found(value: Any) -> bool | None:
    if isinstance(value, bool):
        return value
    if isinstance(value, str):
        v = value.strip().lower()
        if v in ("true", "yes", "found", "present"):
            return True
        if v in ("false", "no", "absent", "not found"):
            return False
    return None


def _first_object(text: str) -> dict | None:
    """The first JSON object embedded anywhere in ``text`` that has an "answer" key, else None."""
    decoder = json.JSONDecoder()
    for m in re.finditer(r"\{", text):
        try:
            obj, _ = decoder.raw_decode(text, m.start())
        except (ValueError, RecursionError):  # RecursionError: nested past the parser's depth
            continue
        if isinstance(obj, dict) and "answer" in obj:
            return obj
    return None


def parse_reply(content: str) -> tuple[str, bool | None, str]:
    """Model reply text -> (answer, found, how) where how is "json", "fenced", "embedded" or "text".

    Accepts a bare JSON object, one inside ```json fences, or one with prose around it. Anything
    else is kept verbatim as the answer with found None. ``<think>`` blocks (reasoning models) are
    dropped first. An object embedded in prose is looked for in the first ``MAX_PARSED_CHARS`` only
    (each "{" is a parse attempt). Never raises.
    """
    answer, found, how, _ = parse_reply_object(content)
    return answer, found, how


def parse_reply_object(content: str) -> tuple[str, bool | None, str, dict | None]:
    """``parse_reply`` and the JSON object the answer was read from (None for plain text)."""
    text = _text(_THINK.sub("", str(content))).strip()
    candidates: list[tuple[str, str]] = [("json", text)]
    candidates += [("fenced", m.group(1).strip()) for m in _FENCE.finditer(text)]
    for how, chunk in candidates:
        try:
            obj = json.loads(chunk)
        except (ValueError, RecursionError):
            continue
        if isinstance(obj, dict) and "answer" in obj:
            return _answer_text(obj.get("answer")), _as_found(obj.get("found")), how, obj
    obj = _first_object(text[:MAX_PARSED_CHARS])
    if obj is not None:
        return _answer_text(obj.get("answer")), _as_found(obj.get("found")), "embedded", obj
    return text, None, "text", None


def read_detections(
    raw: Any, snapshot: NodeSnapshot, prepared: Prepared, photos: Sequence[CameraView] = ()
) -> tuple[list[Detection], list[str]]:
    """A reply's ``detections`` checked and placed in the odometry frame: (detections, why each
    dropped one was dropped or its size not believed).

    ``{"object": id}`` takes the listed object's measured centre and size; ``{"image": name,
    "pixel": [u, v]}`` is a pixel of one of the ``photos`` sent (``photo_detection``); ``{"pixel": [u, v]}`` is a
    pixel of the top view, turned into x, y by its transform, dropped when it lies outside the image
    or farther than ``SNAPSHOT_MARGIN_M`` from every point of the node (outside its snapshot); its z
    is the floor's (plus half its ``size`` [l, w, h] when given; a size larger than the node's
    snapshot is not believed, the detection kept without it). A detection needs a ``label``;
    ``confidence`` outside 0-1 is dropped to None; ``evidence`` is cut to a short text."""
    if not isinstance(raw, list):
        return [], [] if raw is None else ["detections is not a list"]
    objects = {o["id"]: o for o in prepared.objects if isinstance(o, dict) and "id" in o}
    points = np.asarray(snapshot.points, dtype=float).reshape(-1, 3)
    floor = prepared.floor_z if prepared.floor_z is not None else float(np.asarray(snapshot.position).ravel()[2])
    found: list[Detection] = []
    dropped: list[str] = []
    for item in raw[:MAX_DETECTIONS]:
        label = item.get("label") if isinstance(item, Mapping) else None
        if not isinstance(label, str) or not _text(label).strip():
            dropped.append("a detection without a label")
            continue
        label = _text(label).strip()[:MAX_LABEL_CHARS]
        size = finite_floats(item.get("size"), 3)
        size = size if size is not None and min(size) > 0 else None
        oid = item.get("object")
        placed: PhotoPlace | None = None
        if oid is not None and not isinstance(oid, bool) and isinstance(oid, (int, float)) and oid in objects:
            o = objects[oid]
            position, size = [float(c) for c in o["centre"]], [float(c) for c in o["size"]]
        elif oid is not None:
            dropped.append(f"{label}: object {str(oid)[:20]} is not in the node's object list")
            continue
        elif item.get("image") is not None:
            at = photo_detection(label, item, photos, snapshot, points)
            if isinstance(at, str):
                dropped.append(at)
                continue
            placed, size = at, _believed_size(label, size, points, dropped)
            position = placed.position
        else:
            uv = finite_floats(item.get("pixel"), 2)
            top = prepared.top
            if uv is None or not top:
                dropped.append(f"{label}: neither a listed object nor a top-view pixel")
                continue
            if not (0 <= uv[0] < top["width"] and 0 <= uv[1] < top["height"]):
                dropped.append(f"{label}: pixel {uv[0]:g}, {uv[1]:g} is outside the top view")
                continue
            s = float(top["px_per_m"])
            x = top["centre"][0] + (uv[0] - top["width"] / 2) / s
            y = top["centre"][1] + (top["height"] / 2 - uv[1]) / s
            near = len(points) and float(np.min(np.hypot(points[:, 0] - x, points[:, 1] - y))) <= SNAPSHOT_MARGIN_M
            if not near:
                dropped.append(f"{label}: pixel {uv[0]:g}, {uv[1]:g} is at ({x:.1f}, {y:.1f}), outside the node")
                continue
            size = _believed_size(label, size, points, dropped)
            position = [x, y, floor + (size[2] / 2 if size else 0.0)]
        confidence = finite_floats([item.get("confidence")], 1)
        conf = confidence[0] if confidence is not None else None
        evidence = item.get("evidence")
        det = Detection(
            label,
            position,
            size,
            conf if conf is not None and 0.0 <= conf <= 1.0 else None,
            _text(evidence).strip()[:MAX_EVIDENCE_CHARS] if isinstance(evidence, str) else "",
        )
        if placed is not None:
            det.image, det.pixel, det.placed_by, det.placement = placed.image, placed.pixel, placed.by, placed.note
        found.append(det)
    return found, dropped


@dataclass(frozen=True)
class PhotoPlace:
    """Where a detection pointed at in a photograph was put: ``by`` "lidar" (the node's points the
    pixel shows) or "node" (its position, ``note`` says why), the keyframe and its pixel."""

    position: list[float]
    by: str
    note: str
    image: str
    pixel: list[float]


def photo_detection(
    label: str, item: Mapping[str, Any], photos: Sequence[CameraView], snapshot: NodeSnapshot, points: np.ndarray
) -> PhotoPlace | str:
    """A detection ``{"image": name, "pixel": [u, v]}`` placed by the photograph's keyframe, or why it
    is dropped (text): no photograph of that name was sent, or the pixel is not in it.

    The pixel (in the photograph as sent, maybe scaled down) is taken to the keyframe's size; with the
    camera's calibration and extrinsic the detection is at the node's lidar points that project
    nearest it (``geometry.camera.place_at_pixel``: the front surface along the pixel's ray), else at
    the node's position, saying why."""
    from datagraph_cli.geometry.camera import place_at_pixel

    name = item.get("image")
    wanted = _text(name).strip().lower() if isinstance(name, str) else ""
    photo = next((p for p in photos if wanted and wanted in (p.name.lower(), str(p.keyframe.file).lower())), None)
    if photo is None or photo.keyframe is None:
        return f"{label}: image {str(name)[:40]!r} is not one of the photographs sent"
    uv = finite_floats(item.get("pixel"), 2)
    if uv is None:
        return f"{label}: in {photo.name} with no pixel [u, v]"
    if not (0 <= uv[0] < photo.width and 0 <= uv[1] < photo.height):
        return f"{label}: pixel {uv[0]:g}, {uv[1]:g} is outside {photo.name} ({photo.width}x{photo.height})"
    kf = photo.keyframe
    # pixel centres onto pixel centres: the photograph was sent scaled from the keyframe
    pixel = [(uv[0] + 0.5) * kf.width / photo.width - 0.5, (uv[1] + 0.5) * kf.height / photo.height - 0.5]
    node_at = [float(c) for c in np.asarray(snapshot.position, dtype=float).ravel()[:3]]
    geometry = kf.geometry
    if geometry is None or isinstance(geometry, str) or kf.pose is None:
        why = geometry if isinstance(geometry, str) else "the keyframe has no camera geometry"
        return PhotoPlace(node_at, "node", f"kept the node's position: {why}", kf.file, pixel)
    place = place_at_pixel(points, kf.pose, geometry, pixel[0], pixel[1])
    if place.position is None:
        return PhotoPlace(node_at, "node", f"kept the node's position: {place.note}", kf.file, pixel)
    return PhotoPlace(place.position, "lidar", place.note, kf.file, pixel)


def _believed_size(label: str, size: list[float] | None, points: np.ndarray, dropped: list[str]) -> list[float] | None:
    """``size``, or None (and why, in ``dropped``) when it is larger than the node (``_larger_than_node``)."""
    if size is not None and (larger := _larger_than_node(size, points)):
        dropped.append(f"{label}: size {' x '.join(f'{v:.3g}' for v in size)} m is {larger}: kept without it")
        return None
    return size


def _larger_than_node(size: list[float], points: np.ndarray) -> str | None:
    """Why a reply's ``size`` [l, w, h] cannot be an object of the node's snapshot (None: it can): a
    footprint side longer than the snapshot is across, or a height above its height (each with
    ``SNAPSHOT_MARGIN_M`` to spare). A size in millimetres would otherwise merge a building's objects."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    across = float(np.hypot(*(hi[:2] - lo[:2]))) + 2 * SNAPSHOT_MARGIN_M
    height = float(hi[2] - lo[2]) + 2 * SNAPSHOT_MARGIN_M
    if max(size[0], size[1]) > across or size[2] > height:
        return f"larger than the node ({across:.1f} m across, {height:.1f} m high)"
    return None


def _answer_text(value: Any) -> str:
    if isinstance(value, str):
        return _text(value).strip()
    if value is None:
        return ""
    try:
        return _text(json.dumps(value, ensure_ascii=False))
    except (ValueError, RecursionError):
        return "(the model's answer was not text)"


def _message_text(message: Any) -> str:
    """``choices[0].message.content`` as text: a string, or a list of {"type": "text"} parts."""
    if not isinstance(message, Mapping):
        return ""
    content = message.get("content")
    if isinstance(content, str):
        return content
    if isinstance(content, list):
        return "".join(p["text"] for p in content if isinstance(p, Mapping) and isinstance(p.get("text"), str))
    return ""


def _cut(text: str) -> str:
    """At most ``MAX_ANSWER_CHARS`` characters, marked when cut."""
    if len(text) <= MAX_ANSWER_CHARS:
        return text
    return text[: MAX_ANSWER_CHARS - len(ANSWER_CUT)] + ANSWER_CUT


# --------------------------------------------------------------------------------------------------
# URL handling


def chat_completions_url(url: str) -> httpx.URL:
    """Normalise a base URL to the chat-completions endpoint.

    ``http://h:11434/v1`` -> ``http://h:11434/v1/chat/completions``; a URL already ending in
    ``/chat/completions`` is kept; a bare ``http://h:8000`` gets ``/v1/chat/completions``.
    """
    raw = url.strip()
    if "://" not in raw:
        shown = raw.rsplit("@", 1)[-1]  # never echo user:password@
        raise InputError(f"LMM URL {shown!r} has no scheme: use e.g. http://{shown}/v1", param="url")
    try:
        parsed = httpx.URL(raw)
    except httpx.InvalidURL:
        raise InputError("the LMM URL is not a valid URL", param="url") from None
    if parsed.scheme not in ("http", "https") or not parsed.host:
        raise InputError(f"the LMM URL must be http:// or https:// with a host, got {_display(parsed)}", param="url")
    path = parsed.path.rstrip("/")
    if not path.endswith("/chat/completions"):
        path = (path or "/v1") + "/chat/completions"
    return parsed.copy_with(path=path, query=None, fragment=None)


def _host_port(url: httpx.URL) -> str:
    port = url.port or (443 if url.scheme == "https" else 80)
    host = f"[{url.host}]" if ":" in url.host else url.host
    return f"{host}:{port}"


def _display(url: httpx.URL) -> str:
    """The URL without user:password, for messages."""
    return str(url.copy_with(username=None, password=None)) if url.userinfo else str(url)


def _secrets(api_key: str | None, url: httpx.URL) -> list[str]:
    """What must never be printed or cached: the key, the URL's user:password and password, and the
    Basic-auth form httpx sends them in; longest first, so a secret inside another goes with it."""
    found = [api_key or ""]
    if url.userinfo:
        pair = f"{url.username}:{url.password}"
        found += [url.userinfo.decode("ascii", "replace"), pair, base64.b64encode(pair.encode()).decode(), url.password]
    # Very short passwords are left: replacing every "ab" in an answer would garble it.
    return sorted({s for s in found if len(s) >= 4}, key=len, reverse=True)


def _env_proxy(url: httpx.URL) -> str | None:
    """The proxy the environment sets for ``url`` (HTTPS_PROXY, HTTP_PROXY, ALL_PROXY; NO_PROXY), or None."""
    import urllib.request

    if urllib.request.proxy_bypass(url.host):
        return None
    proxies = urllib.request.getproxies()
    return proxies.get(url.scheme) or proxies.get("all")


def _is_loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


# --------------------------------------------------------------------------------------------------
# Retries


def backoff_delay(attempt: int, retry_after: float | None, base: float, cap: float) -> float:
    """Seconds to wait after failed attempt ``attempt`` (1, 2, ...): the server's Retry-After when it
    sent one, else ``base * 2**(attempt - 1)`` with equal jitter (half fixed, half random); both
    capped at ``cap``."""
    if retry_after is not None:
        return min(cap, retry_after)
    step = min(cap, base * 2 ** (attempt - 1))
    return step / 2 + random.uniform(0, step / 2)


def _parse_retry_after(value: str | None) -> float | None:
    """Retry-After header (seconds or an HTTP date) -> seconds from now, or None."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


# --------------------------------------------------------------------------------------------------
# The backend


class OpenAIBackend:
    """Ask an OpenAI-compatible chat-completions endpoint about one node at a time.

    Parameters: ``url`` base URL (``http://127.0.0.1:11434/v1``) or the full
    ``.../chat/completions`` URL; ``model`` as the server names it; ``api_key`` sent as Bearer
    (optional: local servers need none); ``timeout`` seconds per HTTP attempt; ``max_retries``
    extra attempts after the first on HTTP 429/5xx and broken connections, waiting
    ``backoff_base * 2**k`` seconds (k = 0, 1, ...; equal jitter: half fixed, half random), or the
    server's Retry-After, both capped at ``backoff_max`` (``backoff_delay``); ``image_size`` px of
    each rendered view; ``describe`` and ``render`` make the payload (``payload.make_payload``;
    default: the geometry summary and ``render.views``). ``views``: ``lidar`` (the rendered views),
    ``camera`` (the node's camera keyframes, scaled to ``image_size``) or ``both``; None: both when the
    node has keyframes. ``max_images``: the request's image budget (lidar views first, then as many
    keyframes as fit, spread over the node's). ``max_tokens`` bounds the reply (None: the
    server's default). ``transport`` is an optional ``httpx.BaseTransport`` (tests, custom TLS).

    It is a ``PreparingBackend`` (``backends.base``): the query engine makes each node's payload
    with ``prepare`` ahead of the call and passes it to ``answer``; ``payload_key`` says under which
    key the ask half may cache it.
    """

    name = "openai"

    def __init__(
        self,
        url: str,
        model: str,
        *,
        api_key: str | None = None,
        timeout: float = 120.0,
        max_retries: int = 4,
        image_size: int = 512,
        temperature: float = 0.0,
        max_tokens: int | None = 1024,
        backoff_base: float = 1.0,
        backoff_max: float = 30.0,
        views: str | None = None,
        max_images: int = 6,
        describe: DescribeFn | None = None,
        render: RenderFn | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        if not model or not str(model).strip():
            raise InputError("the openai backend needs a `model` name (or DATAGRAPH_MODEL set)", param="model")
        if not math.isfinite(timeout):  # nan slips through a comparison; inf overflows the deadline
            raise InputError(f"`timeout` must be a finite number of seconds, got {timeout}", param="timeout")
        if timeout <= 0:
            raise InputError(f"`timeout` must be > 0 seconds, got {timeout}", param="timeout")
        if max_retries < 0:
            raise InputError(f"`max_retries` must be >= 0, got {max_retries}", param="max_retries")
        self.url = chat_completions_url(url)
        if self.url.userinfo and api_key:  # both would be the Authorization header: one would win unseen
            raise InputError(
                "the LMM URL carries user:password and an API key is set (DATAGRAPH_API_KEY): both go as the "
                "Authorization header; drop one of them",
                param="url",
            )
        self.model = str(model).strip()
        self.prompt_version = PROMPT_VERSION
        self.timeout = float(timeout)
        self.max_retries = int(max_retries)
        self.image_size = check_image_size(image_size)
        self.views = check_views(views)
        self.max_images = check_max_images(max_images)
        self.temperature = float(temperature)
        self.max_tokens = max_tokens
        self.backoff_base = float(backoff_base)
        self.backoff_max = float(backoff_max)
        self._describe = describe  # None: the default (the payload is then cacheable)
        self._render = render
        self._api_key = api_key or None
        self._where = _host_port(self.url)
        self._secrets = _secrets(self._api_key, self.url)
        # Env proxies (HTTP_PROXY) are honoured for remote endpoints only: a local server's traffic,
        # key included, must not detour through a proxy.
        # A plain-http endpoint never uses TLS (and redirects are not followed): no CA bundle to load.
        # The transport keeps one deadline over each attempt, headers included (``deadline``).
        remote = not _is_loopback(self.url.host)
        self._sockets: DeadlineBackend | None = None
        if transport is None:
            transport, self._sockets = deadline_transport(
                verify=self.url.scheme != "http", trust_env=remote, proxy=_env_proxy(self.url) if remote else None
            )
        self._client = httpx.Client(
            timeout=httpx.Timeout(self.timeout), transport=transport, trust_env=False, follow_redirects=False
        )
        self._closed = threading.Event()

    # -- lifecycle -------------------------------------------------------------------------------

    def close(self) -> None:
        if not self._closed.is_set():
            self._closed.set()
            if self._sockets is not None:  # calls still under way (Ctrl-C) end now, not at their timeout
                self._sockets.abort()
            self._client.close()

    def __enter__(self) -> OpenAIBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        key = "set" if self._api_key else "none"
        return f"OpenAIBackend(url={_display(self.url)!r}, model={self.model!r}, api_key={key})"

    # -- request building ------------------------------------------------------------------------

    def prepare(self, snapshot: NodeSnapshot) -> Prepared:
        """The question-independent part of a node's request: summary text and PNG views (CPU work)."""
        return make_payload(snapshot, self.image_size, self._describe, self._render)

    def sends(self, snapshot: NodeSnapshot) -> tuple[bool, bool]:
        """(lidar views, camera keyframes) this backend sends for the node: ``views``, and the lidar
        views for a node without keyframes whatever ``views`` says."""
        mode = self.views or ("both" if snapshot.images else "lidar")
        camera = mode in ("camera", "both") and bool(snapshot.images)
        return (mode != "camera" or not camera), camera

    def answer_content(self, snapshot: NodeSnapshot) -> str:
        """What the answer cache keys the node's data by: the PLY's hash, and when keyframes are sent
        theirs with how they are sent (views, budget, size)."""
        lidar, camera = self.sends(snapshot)
        if not camera or not snapshot.content_hash:
            return snapshot.content_hash
        parts = [snapshot.content_key(), lidar, self.max_images, self.image_size, CAMERA_PROMPT_VERSION]
        return hashlib.sha256(json.dumps(parts).encode()).hexdigest()

    def payload_key(self, snapshot: NodeSnapshot) -> str | None:
        """The cache key of this node's payload, or None: no content hash, or custom describe or
        render functions (nothing says their output depends only on the node's content)."""
        if not snapshot.content_hash or self._describe is not None or self._render is not None:
            return None
        return payload_key(snapshot.content_hash, self.image_size, self.prompt_version)

    def build_messages(
        self, snapshot: NodeSnapshot, question: str, prepared: Prepared | None = None
    ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        """The chat messages for one node, and facts about them (images, sizes, token estimate)."""
        messages, facts, _ = self._request(snapshot, question, prepared)
        return messages, facts

    def _request(
        self, snapshot: NodeSnapshot, question: str, prepared: Prepared | None = None
    ) -> tuple[list[dict[str, Any]], dict[str, Any], list[CameraView]]:
        """``build_messages``, and the photographs sent (what a detection may point at)."""
        if prepared is None:
            prepared = self.prepare(snapshot)
        send_lidar, send_camera = self.sends(snapshot)
        lidar_views = prepared.views if send_lidar else []
        budget = self.max_images - len(lidar_views)
        cams = camera_views(snapshot.images, budget, self.image_size) if send_camera else []
        summary = prepared.summary
        pos = np.asarray(snapshot.position, dtype=float).reshape(-1)[:3]
        names = ", ".join([view[0] for view in lidar_views] + [c.caption for c in cams])
        listed = "".join(f"{part}\n" for part in (prepared.object_lines(), prepared.top_line()) if part)
        if not send_lidar:
            listed = prepared.object_lines() + "\n" if prepared.objects else ""
        text = (
            f"Question: {question.strip()}\n\n"
            f"Area: node {snapshot.node_id}, centre "
            f"({pos[0]:.2f}, {pos[1]:.2f}, {pos[2]:.2f}) m in the map frame (z up).\n"
            f"Measured geometry of this area:\n{summary}\n{listed}\n"
            f"Images, in order: {names}."
        )
        parts: list[dict[str, Any]] = [{"type": "text", "text": text}]
        images = []
        img_tokens = 0
        for name, w, h, png in lidar_views:
            img_tokens += image_tokens(w, h)
            images.append({"view": name, "width": w, "height": h, "png_bytes": len(png)})
            url = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
            parts.append({"type": "image_url", "image_url": {"url": url}})
        for c in cams:
            img_tokens += image_tokens(c.width, c.height)
            images.append({"view": c.name, "width": c.width, "height": c.height, "jpeg_bytes": len(c.jpeg)})
            url = "data:image/jpeg;base64," + base64.b64encode(c.jpeg).decode("ascii")
            parts.append({"type": "image_url", "image_url": {"url": url}})
        system = SYSTEM_PROMPT if send_lidar else CAMERA_ONLY_PROMPT
        if cams and send_lidar:
            system += CAMERA_PROMPT
        messages: list[dict[str, Any]] = [
            {"role": "system", "content": system},
            {"role": "user", "content": parts},
        ]
        facts = {
            "images": images,
            "estimated_input_tokens": text_tokens(system) + text_tokens(text) + img_tokens,
            "estimated_image_tokens": img_tokens,
            "estimated_text_tokens": text_tokens(system) + text_tokens(text),
        }
        if snapshot.images:
            facts["camera_keyframes"] = {"sent": len(cams), "of": len(snapshot.images)}
        return messages, facts, cams

    # -- the call --------------------------------------------------------------------------------

    def answer(self, snapshot: NodeSnapshot, question: str, prepared: Prepared | None = None) -> Answer:
        """Ask about one node; ``prepared`` (from ``prepare``, or the cache) skips making the payload."""
        if prepared is None:
            prepared = self.prepare(snapshot)
        messages, facts, photos = self._request(snapshot, question, prepared)
        body: dict[str, Any] = {
            "model": self.model,
            "messages": messages,
            "temperature": self.temperature,
            "stream": False,
        }
        if self.max_tokens:
            body["max_tokens"] = int(self.max_tokens)
        payload = json.dumps(body, ensure_ascii=False).encode("utf-8")
        start = time.monotonic()
        body_bytes, attempts = self._post(payload)
        latency = time.monotonic() - start
        data = self._decode(body_bytes)
        choice = data["choices"][0] if isinstance(data["choices"][0], Mapping) else {}
        content = _message_text(choice.get("message"))
        text, found, how, obj = parse_reply_object(content)
        seen, dropped = read_detections(obj.get("detections") if obj else None, snapshot, prepared, photos)
        finish = choice.get("finish_reason")
        finish = self._scrub(finish)[:40] if isinstance(finish, str) else None
        if not text:
            cut = finish == "length"
            text = "(the reply was cut off at max_tokens)" if cut else "(the model returned an empty reply)"
            found, how = None, "empty"
        details: dict[str, Any] = {
            "endpoint": _display(self.url),
            "payload_bytes": len(payload),
            **facts,
            "attempts": attempts,
            "latency_s": round(latency, 3),
            "parsed": how,
        }
        if dropped:
            details["detections_dropped"] = [self._scrub(why) for why in dropped[:MAX_DETECTIONS]]
        if finish:
            details["finish_reason"] = finish
        usage = data.get("usage")
        if isinstance(usage, Mapping):
            details["usage"] = {
                self._scrub(k)[:40]: v
                for k, v in list(usage.items())[:20]
                if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            }
        for d in seen:
            d.label, d.evidence = self._hide(d.label), self._hide(d.evidence)
        return Answer(
            answer=_cut(self._hide(text)),
            found=found,
            backend=self.name,
            model=self.model,
            details=details,
            detections=seen,
        )

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        return headers

    def _post(self, payload: bytes) -> tuple[bytes, int]:
        """POST with retries. Returns (a 2xx reply's body, attempts) or raises LMMError."""
        attempts_allowed = self.max_retries + 1
        last = ""
        for attempt in range(1, attempts_allowed + 1):
            retry_after: float | None = None
            try:
                code, headers, body = self._attempt(payload)
            except httpx.TimeoutException as exc:
                raise self._timeout_error(exc) from None
            except httpx.ConnectError as exc:
                raise self._connect_error(exc) from None
            except RETRY_TRANSPORT as exc:
                last = f"connection broken ({type(exc).__name__}: {self._scrub(str(exc)) or 'no detail'})"
            except httpx.HTTPError as exc:
                what = f"{type(exc).__name__}: {self._scrub(str(exc))}"
                raise LMMError(
                    f"request to LMM server {self._where} failed ({what}): check the endpoint (`url`)"
                ) from None
            else:
                if 200 <= code < 300:
                    return body, attempt
                if code not in RETRY_STATUS:
                    raise self._status_error(code, body)
                last = f"HTTP {code}{self._server_message(body, prefix=': ')}"
                retry_after = _parse_retry_after(headers.get("Retry-After"))
            if attempt == attempts_allowed:
                break
            delay = backoff_delay(attempt, retry_after, self.backoff_base, self.backoff_max)
            log.info("LMM %s: %s; retry %d/%d in %.2f s", self._where, last, attempt, self.max_retries, delay)
            if self._closed.wait(delay):
                break  # closed while waiting to retry
        hint = (
            "the server is rate-limiting: lower `concurrency` or wait"
            if last.startswith("HTTP 429")
            else "the server is failing or overloaded: check its log, lower `concurrency`"
        )
        raise LMMError(f"LMM server {self._where} still failing after {attempts_allowed} attempts ({last}): {hint}")

    def _attempt(self, payload: bytes) -> tuple[int, httpx.Headers, bytes]:
        """One POST: (status, headers, body). The body is streamed and bounded: a success's past
        MAX_REPLY_BYTES is an LMMError, an error's is cut at MAX_ERROR_BYTES; past ``timeout``
        seconds from the start the attempt is given up (ReadTimeout), however slowly bytes arrive."""
        deadline = time.monotonic() + self.timeout
        with (
            attempt_deadline(self.timeout),
            self._client.stream("POST", self.url, content=payload, headers=self._headers()) as response,
        ):
            ok = response.is_success
            limit = MAX_REPLY_BYTES if ok else MAX_ERROR_BYTES
            chunks: list[bytes] = []
            size = 0
            for chunk in response.iter_bytes():
                if size + len(chunk) > limit:
                    if ok:
                        raise LMMError(
                            f"reply from LMM server {self._where} is larger than {limit // (1024 * 1024)} MB: is "
                            f"the endpoint (`url`) an OpenAI-compatible chat-completions endpoint?"
                        )
                    chunks.append(chunk[: limit - size])
                    break
                chunks.append(chunk)
                size += len(chunk)
                if time.monotonic() > deadline:
                    raise httpx.ReadTimeout("the attempt's deadline passed while the body was arriving")
            return response.status_code, response.headers, b"".join(chunks)

    # -- errors ----------------------------------------------------------------------------------

    def _hide(self, text: str) -> str:
        """``text`` with every secret (the key, the URL's credentials) replaced by ``***``."""
        for secret in self._secrets:
            text = text.replace(secret, "***")
        return text

    def _scrub(self, text: Any) -> str:
        """One line, bounded, encodable, without the secrets."""
        try:
            text = str(text)
        except RecursionError:  # a server's error object nested past the parser's depth
            text = "(an unreadable error object)"
        return self._hide(_text(" ".join(text[:4096].split())))[:200]

    def _server_message(self, body: bytes, prefix: str = "") -> str:
        """The server's own error message (OpenAI {"error": {"message"}} or Ollama {"error": str})."""
        try:
            data = json.loads(body)
            err = data.get("error", data) if isinstance(data, dict) else data
            msg = err.get("message") if isinstance(err, dict) else err
            msg = msg if isinstance(msg, str) else json.dumps(msg)
        except (ValueError, RecursionError):
            msg = body.decode("utf-8", "replace")
        msg = self._scrub(msg or "")
        return f"{prefix}{msg}" if msg else ""

    def _timeout_error(self, exc: httpx.TimeoutException) -> LMMError:
        if isinstance(exc, httpx.ConnectTimeout):
            what = f"could not connect to LMM server {self._where} within {self.timeout:g} s"
            return LMMError(f"{what}: is the host reachable? check the endpoint (`url`)")
        return LMMError(
            f"LMM server {self._where} did not answer within {self.timeout:g} s: raise `timeout`, "
            f"lower `image_size` or `concurrency`, or use a smaller model"
        )

    def _connect_error(self, exc: httpx.ConnectError) -> LMMError:
        detail = str(exc).lower()
        if (
            "name or service not known" in detail
            or "nodename nor servname" in detail
            or "getaddrinfo" in detail
            or "temporary failure in name resolution" in detail
            or "no address associated" in detail
        ):
            return LMMError(
                f"cannot resolve LMM host {self.url.host!r} ({self._where}): check the host name of the endpoint "
                f"(`url`)"
            )
        if "refused" in detail:
            return LMMError(
                f"connection refused by LMM server {self._where}: is the server running? check the endpoint (`url`)"
            )
        return LMMError(
            f"cannot connect to LMM server {self._where} ({self._scrub(str(exc)) or type(exc).__name__}): "
            f"is the server running? check the endpoint (`url`)"
        )

    def _status_error(self, code: int, body: bytes) -> LMMError:
        where = self._where
        if code in (401, 403):
            # The server's text is left out on purpose: OpenAI echoes part of a rejected key.
            fix = (
                "check DATAGRAPH_API_KEY (or OPENAI_API_KEY)"
                if self._api_key
                else "no API key was sent: set DATAGRAPH_API_KEY"
            )
            return LMMError(f"LMM server {where} refused the request (HTTP {code}): {fix}")
        msg = self._server_message(body, prefix=" - ")
        if code == 404:
            return LMMError(
                f"LMM server {where} answered HTTP 404 for {self.url.path} with model {self.model!r}{msg}: "
                f"check the endpoint (`url`, usually ending in /v1) and the `model` name (e.g. in `ollama list`)"
            )
        if code == 413:
            return LMMError(f"LMM server {where} rejected the request as too large (HTTP 413){msg}: lower `image_size`")
        return LMMError(
            f"LMM server {where} rejected the request (HTTP {code}){msg}: check that model {self.model!r} "
            f"accepts images and the server speaks the OpenAI chat-completions API"
        )

    def _decode(self, body: bytes) -> dict:
        try:
            data = json.loads(body)
        except RecursionError:
            raise LMMError(
                f"reply from LMM server {self._where} is JSON nested too deeply to read: is the endpoint (`url`) an "
                f"OpenAI-compatible endpoint (e.g. http://127.0.0.1:11434/v1)?"
            ) from None
        except ValueError:
            snippet = self._scrub(body[:80].decode("utf-8", "replace")) or "empty body"
            raise LMMError(
                f"reply from LMM server {self._where} is not JSON ({snippet!r}): is the endpoint (`url`) an "
                f"OpenAI-compatible endpoint (e.g. http://127.0.0.1:11434/v1)?"
            ) from None
        choices = data.get("choices") if isinstance(data, dict) else None
        if not isinstance(choices, list) or not choices:
            extra = ""
            if isinstance(data, dict) and data.get("error"):
                err = data["error"]
                extra = " - " + self._scrub(err.get("message", err) if isinstance(err, dict) else err)
            raise LMMError(
                f"reply from LMM server {self._where} has no choices{extra}: is the endpoint (`url`) an "
                f"OpenAI-compatible chat-completions endpoint and the `model` right?"
            )
        return data
