"""LMM backends: put one question to a model about one node (place) of the datagraph.

A backend turns ``(NodeSnapshot, question)`` into an ``Answer``. Two are registered:

* ``builtin`` - ``datagraph_cli.backends.builtin.BuiltinBackend``: answers from measured geometry, offline.
* ``openai``  - :class:`OpenAIBackend`: any OpenAI-compatible ``/chat/completions`` endpoint
  (Ollama, vLLM, llama.cpp server, LM Studio, a cloud API). Per node it sends a system prompt,
  the question, a text summary of the node's measured geometry and PNG renders of its point cloud.

Nothing leaves the machine unless the user configured an endpoint (``--lmm-url`` or
``DATAGRAPH_LMM_URL``); see :func:`resolve_backend_settings`.

Backends are called from a thread pool (``--concurrency N``) and must be thread-safe.
``OpenAIBackend`` keeps only immutable settings and one shared ``httpx.Client`` (documented by
httpx as safe to share between threads).

The API key is sent as ``Authorization: Bearer`` and is never printed, logged, put in error
messages, reprs or ``Answer.details`` (so it never reaches the answer cache either).
"""

from __future__ import annotations

import base64
import email.utils
import hashlib
import json
import logging
import math
import os
import random
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import httpx
import numpy as np

from datagraph_cli.errors import InputError, LMMError
from datagraph_cli.types import Answer, NodeSnapshot

log = logging.getLogger(__name__)

# Bump whenever SYSTEM_PROMPT, the user message layout or the images sent change: it is part of the
# answer-cache key, so a bump invalidates answers given to the old prompt.
PROMPT_VERSION = "openai-1"

SYSTEM_PROMPT = (
    "You are reviewing a robot's lidar map after a mission. You see ONE area (one place) of the map: "
    "a short text summary of its measured geometry and rendered images of its 3D point cloud "
    "(points coloured by height; a top-down view and an oblique view). "
    "Answer the user's question only from what this area shows; do not guess about other areas. "
    "If the area does not show enough to decide, say so and use null. "
    'Reply with one JSON object and nothing else: {"answer": "<one or two sentences>", '
    '"found": true | false | null} where found is true if the thing asked about is present in this '
    "area, false if it is clearly absent, null if you cannot tell."
)

DescribeFn = Callable[[np.ndarray, np.ndarray], str]  # (points, position) -> summary text
RenderFn = Callable[..., Sequence[tuple[str, Any]]]

RETRY_STATUS = frozenset({429, 500, 502, 503, 504, 507, 529})
# Transport errors that mean "the connection broke mid-request" (reset, closed without reply): retried.
# ConnectError (refused, DNS) and timeouts are not: they are configuration problems, and retrying a
# 120 s timeout four times would stall a query for ten minutes.
RETRY_TRANSPORT = (httpx.ReadError, httpx.WriteError, httpx.RemoteProtocolError, httpx.PoolTimeout)


@runtime_checkable
class Backend(Protocol):
    """What the query engine needs from a backend. ``answer`` is called from several threads at once."""

    name: str
    model: str
    prompt_version: str

    def answer(self, snapshot: NodeSnapshot, question: str) -> Answer: ...


# --------------------------------------------------------------------------------------------------
# Token estimate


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
# Reply parsing

_THINK = re.compile(r"<think>.*?(?:</think>|\Z)", re.DOTALL | re.IGNORECASE)  # closed or cut off
_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.DOTALL)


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
        except ValueError:
            continue
        if isinstance(obj, dict) and "answer" in obj:
            return obj
    return None


def parse_reply(content: str) -> tuple[str, bool | None, str]:
    """Model reply text -> (answer, found, how) where how is "json", "fenced", "embedded" or "text".

    Accepts a bare JSON object, one inside ```json fences, or one with prose around it. Anything
    else is kept verbatim as the answer with found None. ``<think>`` blocks (reasoning models) are
    dropped first. Never raises.
    """
    text = _THINK.sub("", content).strip()
    candidates: list[tuple[str, str]] = [("json", text)]
    candidates += [("fenced", m.group(1).strip()) for m in _FENCE.finditer(text)]
    for how, chunk in candidates:
        try:
            obj = json.loads(chunk)
        except ValueError:
            continue
        if isinstance(obj, dict) and "answer" in obj:
            return _answer_text(obj.get("answer")), _as_found(obj.get("found")), how
    obj = _first_object(text)
    if obj is not None:
        return _answer_text(obj.get("answer")), _as_found(obj.get("found")), "embedded"
    return text, None, "text"


def _answer_text(value: Any) -> str:
    if isinstance(value, str):
        return value.strip()
    if value is None:
        return ""
    return json.dumps(value, ensure_ascii=False)


def _message_text(message: Any) -> str:
    """``choices[0].message.content`` as text: a string, or a list of {"type": "text"} parts."""
    if not isinstance(message, Mapping):
        return ""
    content = message.get("content")
    if isinstance(content, str):
        return content
    if isinstance(content, list):
        return "".join(p.get("text", "") for p in content if isinstance(p, Mapping))
    return ""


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
        raise InputError(f"LMM URL {shown!r} has no scheme: use e.g. http://{shown}/v1 (--lmm-url)")
    try:
        parsed = httpx.URL(raw)
    except httpx.InvalidURL:
        raise InputError("LMM URL is not a valid URL: fix --lmm-url or DATAGRAPH_LMM_URL") from None
    if parsed.scheme not in ("http", "https") or not parsed.host:
        raise InputError(f"LMM URL must be http:// or https:// with a host, got {_display(parsed)}: fix --lmm-url")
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


def _is_loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


# --------------------------------------------------------------------------------------------------
# The OpenAI-compatible backend


def _default_describe(points: np.ndarray, position: np.ndarray) -> str:
    # Imported lazily: this module must import without the geometry layer's dependencies.
    from datagraph_cli.geometry.measure import measure, summary_text

    return summary_text(measure(points, position))


def _default_render(points, position, orientation, size=512):
    from datagraph_cli.render import views as render

    return render.render_node_views(points, position, orientation, size=size)


def _png(image: Any) -> bytes:
    from datagraph_cli.render.png import png_bytes

    return png_bytes(image)  # unfiltered, zlib level 3: see there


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


@dataclass(frozen=True)
class Prepared:
    """The question-independent part of one node's request: the geometry summary and the PNG views."""

    summary: str
    views: list[tuple[str, int, int, bytes]]  # (name, width, height, PNG bytes)

    def to_bytes(self) -> bytes:
        head = {"summary": self.summary, "views": [[n, w, h, len(png)] for n, w, h, png in self.views]}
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
            return cls(str(head["summary"]), views)
        except (ValueError, KeyError, TypeError):
            return None


def check_image_size(size: int) -> int:
    """The view size in px as an int, or InputError when outside 16..4096."""
    if not 16 <= int(size) <= 4096:
        raise InputError(f"image size must be 16..4096 px, got {size}: fix --lmm-image-size")
    return int(size)


def payload_key(content_hash: str, image_size: int, prompt_version: str = PROMPT_VERSION) -> str:
    """Cache key of a node's prepared payload (default describe and render): its content, the image
    size, the prompt and datagraph versions. The endpoint and model do not enter: the same payload
    serves every model."""
    from datagraph_cli import __version__

    parts = ["payload", content_hash, int(image_size), prompt_version, __version__]
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()


def make_payload(
    snapshot: NodeSnapshot, image_size: int, describe: DescribeFn | None = None, render: RenderFn | None = None
) -> Prepared:
    """A node's question-independent payload: the geometry summary and the PNG views (CPU only)."""
    describe, render = describe or _default_describe, render or _default_render
    points = np.asarray(snapshot.points, dtype=np.float64).reshape(-1, 3)
    summary = describe(points, snapshot.position).strip()
    views = list(render(points, snapshot.position, snapshot.orientation, size=int(image_size)))
    if not views:
        raise LMMError(f"the renderer returned no views for node {snapshot.node_id}: nothing to show the model")
    return Prepared(summary, [(name, *image.size, _png(image)) for name, image in views])


class OpenAIBackend:
    """Ask an OpenAI-compatible chat-completions endpoint about one node at a time.

    Parameters: ``url`` base URL (``http://127.0.0.1:11434/v1``) or the full
    ``.../chat/completions`` URL; ``model`` as the server names it; ``api_key`` sent as Bearer
    (optional: local servers need none); ``timeout`` seconds per HTTP attempt; ``max_retries``
    extra attempts after the first on HTTP 429/5xx and broken connections, waiting
    ``backoff_base * 2**k`` seconds (k = 0, 1, ...; equal jitter: half fixed, half random), or the
    server's Retry-After, both capped at ``backoff_max``; ``image_size`` px of each rendered view;
    ``describe(points, position) -> str`` and ``render(points, position, orientation, size=) ->
    [(name, PIL image)]`` default to ``analyst.summary_text(analyst.measure(points, position))`` and
    ``render.render_node_views``. ``max_tokens`` bounds the reply (None: the server's default).
    ``transport`` is an optional ``httpx.BaseTransport`` (tests, custom TLS).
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
        describe: DescribeFn | None = None,
        render: RenderFn | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        if not model or not str(model).strip():
            raise InputError("the openai backend needs a model name: pass --model or set DATAGRAPH_MODEL")
        if timeout <= 0:
            raise InputError(f"LMM timeout must be > 0 seconds, got {timeout}: fix --lmm-timeout")
        if max_retries < 0:
            raise InputError(f"max retries must be >= 0, got {max_retries}")
        self.url = chat_completions_url(url)
        self.model = str(model).strip()
        self.prompt_version = PROMPT_VERSION
        self.timeout = float(timeout)
        self.max_retries = int(max_retries)
        self.image_size = check_image_size(image_size)
        self.temperature = float(temperature)
        self.max_tokens = max_tokens
        self.backoff_base = float(backoff_base)
        self.backoff_max = float(backoff_max)
        self._describe = describe or _default_describe
        self._render = render or _default_render
        self._api_key = api_key or None
        self._where = _host_port(self.url)
        # Env proxies (HTTP_PROXY) are honoured for remote endpoints only: a local server's traffic,
        # key included, must not detour through a proxy.
        # A plain-http endpoint never uses TLS (and redirects are not followed): skip loading the CA
        # bundle, ~20-40 ms of every query's start.
        self._client = httpx.Client(
            timeout=httpx.Timeout(self.timeout),
            transport=transport,
            trust_env=not _is_loopback(self.url.host),
            follow_redirects=False,
            verify=self.url.scheme != "http",
        )
        self._closed = threading.Event()
        self.payload_cache: Any = None  # optional: get_payload(key) / put_payload(key, bytes)
        # optional, with payload_cache: (snapshot, key) -> the payload's bytes made elsewhere (ask's
        # worker processes), or None: make it here
        self.payload_maker: Callable[[NodeSnapshot, str], bytes | None] | None = None

    # -- lifecycle -------------------------------------------------------------------------------

    def close(self) -> None:
        if not self._closed.is_set():
            self._closed.set()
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
        """The question-independent part of a node's request: summary text and PNG views (CPU work).

        The query engine calls this ahead of the model calls (see ``query``). With ``payload_cache``
        set (an ``AnswerCache``; ``ask`` sets the store's) and the default describe/render, the result
        is kept per node content, image size and version, so later questions skip the work
        (``datagraph prepare`` fills it for a whole store ahead of time). A miss is made by
        ``payload_maker`` when it is set and delivers, else here.
        """
        key = self._payload_key(snapshot)
        if key is None:
            return make_payload(snapshot, self.image_size, self._describe, self._render)
        blob = self.payload_cache.get_payload(key)
        prepared = Prepared.from_bytes(blob) if blob is not None else None
        if prepared is None and self.payload_maker is not None:
            blob = self.payload_maker(snapshot, key)
            prepared = Prepared.from_bytes(blob) if blob is not None else None
            if prepared is not None:
                self.payload_cache.put_payload(key, blob)
        if prepared is None:
            prepared = make_payload(snapshot, self.image_size, self._describe, self._render)
            self.payload_cache.put_payload(key, prepared.to_bytes())
        return prepared

    def _payload_key(self, snapshot: NodeSnapshot) -> str | None:
        if self.payload_cache is None or not snapshot.content_hash:
            return None
        if self._describe is not _default_describe or self._render is not _default_render:
            return None  # custom functions: nothing says their output depends only on the content
        return payload_key(snapshot.content_hash, self.image_size, self.prompt_version)

    def build_messages(
        self, snapshot: NodeSnapshot, question: str, prepared: Prepared | None = None
    ) -> tuple[list[dict], dict[str, Any]]:
        """The chat messages for one node, and facts about them (images, sizes, token estimate)."""
        if prepared is None:
            prepared = self.prepare(snapshot)
        summary = prepared.summary
        pos = np.asarray(snapshot.position, dtype=float).reshape(-1)[:3]
        names = ", ".join(view[0] for view in prepared.views)
        text = (
            f"Question: {question.strip()}\n\n"
            f"Area: node {snapshot.node_id}, centre "
            f"({pos[0]:.2f}, {pos[1]:.2f}, {pos[2]:.2f}) m in the map frame (z up).\n"
            f"Measured geometry of this area:\n{summary}\n\n"
            f"Images, in order: {names}."
        )
        parts: list[dict] = [{"type": "text", "text": text}]
        images = []
        img_tokens = 0
        for name, w, h, png in prepared.views:
            img_tokens += image_tokens(w, h)
            images.append({"view": name, "width": w, "height": h, "png_bytes": len(png)})
            url = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
            parts.append({"type": "image_url", "image_url": {"url": url}})
        messages = [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": parts}]
        facts = {
            "images": images,
            "estimated_input_tokens": text_tokens(SYSTEM_PROMPT) + text_tokens(text) + img_tokens,
            "estimated_image_tokens": img_tokens,
            "estimated_text_tokens": text_tokens(SYSTEM_PROMPT) + text_tokens(text),
        }
        return messages, facts

    # -- the call --------------------------------------------------------------------------------

    def answer(
        self,
        snapshot: NodeSnapshot,
        question: str,
        prepared: Prepared | None = None,
        on_sent: Callable[[], None] | None = None,
    ) -> Answer:
        """Ask about one node; ``prepared`` (from ``prepare``) skips the summary and rendering.
        ``on_sent()`` is called once the request body has gone out (then the reply is awaited)."""
        messages, facts = self.build_messages(snapshot, question, prepared)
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
        response, attempts = self._post(payload, on_sent)
        latency = time.monotonic() - start
        data = self._decode(response)
        choice = data["choices"][0] if isinstance(data["choices"][0], Mapping) else {}
        content = _message_text(choice.get("message"))
        text, found, how = parse_reply(content)
        finish = choice.get("finish_reason")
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
        if finish:
            details["finish_reason"] = finish
        usage = data.get("usage")
        if isinstance(usage, Mapping):
            details["usage"] = {k: v for k, v in usage.items() if isinstance(v, (int, float))}
        return Answer(answer=text, found=found, backend=self.name, model=self.model, details=details)

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        return headers

    def _post(self, payload: bytes, on_sent: Callable[[], None] | None = None) -> tuple[httpx.Response, int]:
        """POST with retries. Returns (2xx response, attempts) or raises LMMError."""
        attempts_allowed = self.max_retries + 1
        last = ""
        extensions = None
        if on_sent is not None:

            def trace(event: str, _info: Mapping[str, Any]) -> None:  # httpcore's trace extension
                if event.endswith("send_request_body.complete"):
                    on_sent()

            extensions = {"trace": trace}
        for attempt in range(1, attempts_allowed + 1):
            retry_after: float | None = None
            try:
                response = self._client.post(self.url, content=payload, headers=self._headers(), extensions=extensions)
            except httpx.TimeoutException as exc:
                raise self._timeout_error(exc) from None
            except httpx.ConnectError as exc:
                raise self._connect_error(exc) from None
            except RETRY_TRANSPORT as exc:
                last = f"connection broken ({type(exc).__name__}: {self._scrub(str(exc)) or 'no detail'})"
            except httpx.HTTPError as exc:
                raise LMMError(
                    f"request to LMM server {self._where} failed ({type(exc).__name__}: {self._scrub(str(exc))}): check --lmm-url"
                ) from None
            else:
                if response.is_success:
                    return response, attempt
                if response.status_code not in RETRY_STATUS:
                    raise self._status_error(response)
                last = f"HTTP {response.status_code}{self._server_message(response, prefix=': ')}"
                retry_after = _parse_retry_after(response.headers.get("Retry-After"))
                response.close()
            if attempt == attempts_allowed:
                break
            delay = self._delay(attempt, retry_after)
            log.info("LMM %s: %s; retry %d/%d in %.2f s", self._where, last, attempt, self.max_retries, delay)
            time.sleep(delay)
        hint = (
            "the server is rate-limiting: lower --concurrency or wait"
            if last.startswith("HTTP 429")
            else "the server is failing or overloaded: check its log, lower --concurrency"
        )
        raise LMMError(f"LMM server {self._where} still failing after {attempts_allowed} attempts ({last}): {hint}")

    def _delay(self, attempt: int, retry_after: float | None) -> float:
        if retry_after is not None:
            return min(self.backoff_max, retry_after)
        step = min(self.backoff_max, self.backoff_base * 2 ** (attempt - 1))
        return step / 2 + random.uniform(0, step / 2)

    # -- errors ----------------------------------------------------------------------------------

    def _scrub(self, text: str) -> str:
        """One line, bounded, without the API key."""
        text = " ".join(str(text).split())
        if self._api_key:
            text = text.replace(self._api_key, "***")
        return text[:200]

    def _server_message(self, response: httpx.Response, prefix: str = "") -> str:
        """The server's own error message (OpenAI {"error": {"message"}} or Ollama {"error": str})."""
        try:
            response.read()
            data = response.json()
            err = data.get("error", data) if isinstance(data, dict) else data
            msg = err.get("message") if isinstance(err, dict) else err
            msg = msg if isinstance(msg, str) else json.dumps(msg)
        except (ValueError, AttributeError, httpx.HTTPError):
            msg = response.text if response.is_stream_consumed else ""
        msg = self._scrub(msg or "")
        return f"{prefix}{msg}" if msg else ""

    def _timeout_error(self, exc: httpx.TimeoutException) -> LMMError:
        if isinstance(exc, httpx.ConnectTimeout):
            what = f"could not connect to LMM server {self._where} within {self.timeout:g} s"
            return LMMError(f"{what}: is the host reachable? check --lmm-url")
        return LMMError(
            f"LMM server {self._where} did not answer within {self.timeout:g} s: raise --lmm-timeout, "
            f"lower --lmm-image-size or --concurrency, or use a smaller model"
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
                f"cannot resolve LMM host {self.url.host!r} ({self._where}): check the host name in --lmm-url"
            )
        if "refused" in detail:
            return LMMError(f"connection refused by LMM server {self._where}: is the server running? check --lmm-url")
        return LMMError(
            f"cannot connect to LMM server {self._where} ({self._scrub(str(exc)) or type(exc).__name__}): "
            f"is the server running? check --lmm-url"
        )

    def _status_error(self, response: httpx.Response) -> LMMError:
        code = response.status_code
        where = self._where
        if code in (401, 403):
            # The server's text is left out on purpose: OpenAI echoes part of a rejected key.
            fix = (
                "check DATAGRAPH_API_KEY (or OPENAI_API_KEY)"
                if self._api_key
                else "no API key was sent: set DATAGRAPH_API_KEY"
            )
            return LMMError(f"LMM server {where} refused the request (HTTP {code}): {fix}")
        msg = self._server_message(response, prefix=" - ")
        if code == 404:
            return LMMError(
                f"LMM server {where} answered HTTP 404 for {self.url.path} with model {self.model!r}{msg}: "
                f"check --lmm-url (usually ends in /v1) and the model name (--model; e.g. `ollama list`)"
            )
        if code == 413:
            return LMMError(
                f"LMM server {where} rejected the request as too large (HTTP 413){msg}: lower --lmm-image-size"
            )
        return LMMError(
            f"LMM server {where} rejected the request (HTTP {code}){msg}: check that model {self.model!r} "
            f"accepts images and the server speaks the OpenAI chat-completions API"
        )

    def _decode(self, response: httpx.Response) -> dict:
        try:
            data = response.json()
        except ValueError:
            snippet = self._scrub(response.text[:80]) or "empty body"
            raise LMMError(
                f"reply from LMM server {self._where} is not JSON ({snippet!r}): is --lmm-url an "
                f"OpenAI-compatible endpoint (e.g. http://127.0.0.1:11434/v1)?"
            ) from None
        choices = data.get("choices") if isinstance(data, dict) else None
        if not isinstance(choices, list) or not choices:
            extra = ""
            if isinstance(data, dict) and data.get("error"):
                err = data["error"]
                extra = " - " + self._scrub(err.get("message", err) if isinstance(err, dict) else err)
            raise LMMError(
                f"reply from LMM server {self._where} has no choices{extra}: is --lmm-url an "
                f"OpenAI-compatible chat-completions endpoint and --model right?"
            )
        return data


# --------------------------------------------------------------------------------------------------
# Registry and settings


def _builtin(*, url: str | None = None, model: str | None = None, api_key: str | None = None, **opts: Any) -> Backend:
    import inspect

    from datagraph_cli.backends.builtin import BuiltinBackend  # colleague's module, imported lazily

    # The builtin backend is offline: url, api_key and the LMM model name (often set in the
    # environment for the openai backend) are ignored, as are openai-only options.
    params = inspect.signature(BuiltinBackend).parameters
    takes_all = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    return BuiltinBackend(**{k: v for k, v in opts.items() if k != "model" and (takes_all or k in params)})


def _openai(*, url: str | None = None, model: str | None = None, api_key: str | None = None, **opts: Any) -> Backend:
    if not url:
        raise InputError(
            "the openai backend needs an endpoint: pass --lmm-url or set DATAGRAPH_LMM_URL "
            "(e.g. http://127.0.0.1:11434/v1 for Ollama)"
        )
    return OpenAIBackend(url, model or "", api_key=api_key, **opts)


BACKENDS: dict[str, Callable[..., Backend]] = {"builtin": _builtin, "openai": _openai}


def make_backend(
    name: str, *, url: str | None = None, model: str | None = None, api_key: str | None = None, **opts: Any
) -> Backend:
    """Build a backend by registry name ("builtin" or "openai"); opts go to its constructor."""
    key = (name or "").strip().lower()
    factory = BACKENDS.get(key)
    if factory is None:
        raise InputError(f"unknown LMM backend {name!r}: choose one of {', '.join(sorted(BACKENDS))} (--lmm)")
    return factory(url=url, model=model, api_key=api_key, **opts)


@dataclass(frozen=True)
class BackendSettings:
    """Resolved backend choice. ``api_key`` is hidden from repr."""

    name: str
    url: str | None
    model: str | None
    api_key: str | None = None

    def __repr__(self) -> str:
        key = "set" if self.api_key else "none"
        return f"BackendSettings(name={self.name!r}, url={self.url!r}, model={self.model!r}, api_key={key})"

    __str__ = __repr__


def _env(env: Mapping[str, str], name: str) -> str | None:
    value = env.get(name, "")
    return value.strip() or None


def resolve_backend_settings(
    lmm: str | None, url: str | None, model: str | None, env: Mapping[str, str] = os.environ
) -> BackendSettings:
    """Apply the environment to the CLI's --lmm / --lmm-url / --model (options win over env vars).

    DATAGRAPH_LMM picks the backend, DATAGRAPH_LMM_URL the endpoint, DATAGRAPH_MODEL the model,
    DATAGRAPH_API_KEY the key. The default backend is ``builtin`` unless an endpoint URL is
    configured, in which case it is ``openai``. OPENAI_API_KEY is the fallback key, as in the openai
    SDK; either key is sent only to the endpoint the user configured.
    """
    url = (url or "").strip() or _env(env, "DATAGRAPH_LMM_URL")
    model = (model or "").strip() or _env(env, "DATAGRAPH_MODEL")
    name = ((lmm or "").strip() or _env(env, "DATAGRAPH_LMM") or ("openai" if url else "builtin")).lower()
    if name not in BACKENDS:
        raise InputError(
            f"unknown LMM backend {name!r}: choose one of {', '.join(sorted(BACKENDS))} (--lmm or DATAGRAPH_LMM)"
        )
    if name == "builtin":
        return BackendSettings("builtin", None, None, None)  # DATAGRAPH_MODEL names an LMM, not the analyst
    if not url:
        raise InputError(
            "--lmm openai needs an endpoint: pass --lmm-url or set DATAGRAPH_LMM_URL "
            "(e.g. http://127.0.0.1:11434/v1 for Ollama)"
        )
    chat_completions_url(url)  # validates early, with a clear message
    if not model:
        raise InputError("the openai backend needs a model: pass --model or set DATAGRAPH_MODEL (e.g. qwen2.5vl:7b)")
    # The key goes only to the endpoint the user configured (never anywhere by default).
    key = _env(env, "DATAGRAPH_API_KEY") or _env(env, "OPENAI_API_KEY")
    return BackendSettings("openai", url, model, key)
