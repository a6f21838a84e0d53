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
at most ``MAX_ANSWER_CHARS`` characters (cut, ending in ``ANSWER_CUT``); ``timeout`` bounds each read
and each attempt's whole body (a server that sends a byte now and then is cut off at the deadline).
A reply that cannot be used (not JSON, nested past the parser's depth, no choices) is an LMMError;
text is never refused for its characters (lone surrogates become U+FFFD), nor a reply for its
``usage`` (only finite numbers are kept).

The API key is sent as ``Authorization: Bearer`` and is never printed, logged, put in error
messages, reprs or ``Answer.details`` (so it never reaches the answer cache either). A server that
echoes it (or the URL's ``user:password``, which httpx sends as Basic auth) in its answer or its
errors gets each secret replaced by ``***`` before the answer is returned or the error raised.
"""

from __future__ import annotations

import base64
import email.utils
import json
import logging
import math
import random
import re
import threading
import time
from collections.abc import Mapping
from typing import Any

import httpx
import numpy as np

from datagraph_cli.backends.payload import (
    DescribeFn,
    Prepared,
    RenderFn,
    check_image_size,
    image_tokens,
    make_payload,
    payload_key,
    text_tokens,
)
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
    text = _text(_THINK.sub("", str(content))).strip()
    candidates: list[tuple[str, str]] = [("json", text)]
    candidates += [("fenced", m.group(1).strip()) for m in _FENCE.finditer(text)]
    for how, chunk in candidates:
        try:
            obj = json.loads(chunk)
        except (ValueError, RecursionError):
            continue
        if isinstance(obj, dict) and "answer" in obj:
            return _answer_text(obj.get("answer")), _as_found(obj.get("found")), how
    obj = _first_object(text[:MAX_PARSED_CHARS])
    if obj is not None:
        return _answer_text(obj.get("answer")), _as_found(obj.get("found")), "embedded"
    return text, None, "text"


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
    default: the geometry summary and ``render.views``). ``max_tokens`` bounds the reply (None: the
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
        self.model = str(model).strip()
        self.prompt_version = PROMPT_VERSION
        self.timeout = float(timeout)
        self.max_retries = int(max_retries)
        self.image_size = check_image_size(image_size)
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
        self._client = httpx.Client(
            timeout=httpx.Timeout(self.timeout),
            transport=transport,
            trust_env=not _is_loopback(self.url.host),
            follow_redirects=False,
            verify=self.url.scheme != "http",
        )
        self._closed = threading.Event()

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
        """The question-independent part of a node's request: summary text and PNG views (CPU work)."""
        return make_payload(snapshot, self.image_size, self._describe, self._render)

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
        parts: list[dict[str, Any]] = [{"type": "text", "text": text}]
        images = []
        img_tokens = 0
        for name, w, h, png in prepared.views:
            img_tokens += image_tokens(w, h)
            images.append({"view": name, "width": w, "height": h, "png_bytes": len(png)})
            url = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
            parts.append({"type": "image_url", "image_url": {"url": url}})
        messages: list[dict[str, Any]] = [
            {"role": "system", "content": SYSTEM_PROMPT},
            {"role": "user", "content": parts},
        ]
        facts = {
            "images": images,
            "estimated_input_tokens": text_tokens(SYSTEM_PROMPT) + text_tokens(text) + img_tokens,
            "estimated_image_tokens": img_tokens,
            "estimated_text_tokens": text_tokens(SYSTEM_PROMPT) + text_tokens(text),
        }
        return messages, facts

    # -- the call --------------------------------------------------------------------------------

    def answer(self, snapshot: NodeSnapshot, question: str, prepared: Prepared | None = None) -> Answer:
        """Ask about one node; ``prepared`` (from ``prepare``, or the cache) skips making the payload."""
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
        body_bytes, attempts = self._post(payload)
        latency = time.monotonic() - start
        data = self._decode(body_bytes)
        choice = data["choices"][0] if isinstance(data["choices"][0], Mapping) else {}
        content = _message_text(choice.get("message"))
        text, found, how = parse_reply(content)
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
        if finish:
            details["finish_reason"] = finish
        usage = data.get("usage")
        if isinstance(usage, Mapping):
            details["usage"] = {
                self._scrub(k)[:40]: v
                for k, v in list(usage.items())[:20]
                if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            }
        return Answer(answer=_cut(self._hide(text)), found=found, backend=self.name, model=self.model, details=details)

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
            time.sleep(delay)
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
        with self._client.stream("POST", self.url, content=payload, headers=self._headers()) as response:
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
