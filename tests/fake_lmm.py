"""A fake OpenAI-compatible chat-completions server on 127.0.0.1: the one the tests and the benchmark use.

A real ``http.server`` (HTTP/1.1, keep-alive, as real servers are) that records every request and
answers it by script::

    with FakeLMM() as srv:                      # in a thread of this process
        srv.script = ["500", "ok"]              # the next requests' actions; then "ok" for ever
        backend = OpenAIBackend(srv.url, "m")
        ...
        srv.requests[0].images                  # the PNG bytes the request carried

or as a process (the benchmark): ``python tests/fake_lmm.py --delay 1.0 --log requests.jsonl``
prints its URL on the first line of stdout and serves until killed; each request is appended to the
log as one JSON line (``Request.summary()``).

Actions: ``ok`` (after ``delay`` seconds, ``content`` or ``{"answer": "nothing like that in node N",
"found": false}``), ``500`` / ``502`` / ``503``, ``500-echo`` (a 500 quoting the bearer token it was
sent), ``429`` (Retry-After: 0), ``429-long`` (Retry-After: 100), ``401`` (echoes the token, as
OpenAI does), ``404`` (model not found), ``reset`` (the connection closed without a reply), ``die``
(the server stops listening mid-request), ``slow`` (no reply for 4 s), ``notjson``, ``nochoices``,
``text`` (plain prose), ``fenced`` (JSON inside a code fence), ``cutoff`` (a reply cut off at
max_tokens while thinking).

Answers with detections: ``by_node`` maps a node id to the "ok" reply text for that node; ``targets``
(``[(label, x, y)]``, odometry frame) makes every "ok" reply point at the targets this node's top
view shows (points drawn at its pixel), as a model would: by the id of a listed object within ``match_m`` of the target
(``point_by = "id"``, the default) or by its top-view pixel (``point_by = "pixel"``), read from the
object list and the pixel transform the request carries (with ``pixel_size`` as their ``size``, when
set); ``unknown_nodes`` answer found null;
``outside`` maps a node to extra ``(label, x, y)`` it reports by pixel wherever they are (outside its
view, too).

Hostile replies: ``echo-headers`` (the answer quotes every request header, Authorization included),
``drip`` (a good reply sent one byte every ``drip_s`` seconds), ``drip-headers`` (the status line,
then one header line every ``drip_s`` seconds, 200 of them, then a good reply), ``gzip-bomb`` (a gzip body that
inflates to ``bomb_bytes`` of zeros), ``big-body`` (a 5 MB reply), ``huge-answer`` (a 1 MB answer
text), ``nan-usage`` (NaN token counts), ``surrogate`` / ``surrogate-text`` (an escaped lone
surrogate in a JSON answer / in prose), ``nested-body`` / ``nested-content`` / ``nested-error`` (JSON
nested 100000 deep as the body, inside the answer text, or as a 400's error message). An "ok" reply
waits for ``gate`` when one is set. Every wait is bounded and ends when the server stops.

A "vision" model (``vision = (label, (r, g, b))``) looks only at the photographs (JPEG parts): found
when one shows the colour; with ``vision_point`` its detection points at the colour's middle pixel
in the photograph that shows most of it, by that photograph's name.
"""

from __future__ import annotations

import argparse
import base64
import functools
import io
import json
import math
import re
import socket
import sys
import threading
import time
import zlib
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

FAKE_KEY = "sk-test-DISTINCTIVE-9f3b2c7e1a"  # a key the tests send and then look for everywhere
MAX_BODY = 64 * 1024 * 1024
_NODE = re.compile(r"Area: node (\d+)")
_OBJECT = re.compile(r"^(\d+): \((-?[\d.]+), (-?[\d.]+)\)", re.MULTILINE)
_PHOTO = re.compile(r"(camera \S+ \d+) \(t = ")
_TOP = re.compile(r"x = (-?[\d.]+) \+ u / ([\d.]+), y = (-?[\d.]+) - v / ([\d.]+) m")


@dataclass
class Request:
    """One request as the server saw it."""

    t: float  # time.monotonic() when the body had been read
    path: str
    auth: str | None  # the Authorization header
    action: str
    body: bytes
    data: Any = None  # the body parsed as JSON (None when it is not)
    text: str = ""  # the user message's text parts
    images: list[bytes] = field(default_factory=list)  # the PNG bytes of the image_url parts
    image_url_chars: int = 0  # characters of the data: URLs
    text_chars: int = 0  # characters of every text part and string content (system prompt included)

    @property
    def node(self) -> int | None:
        """The node asked about ("Area: node N" in the user text)."""
        m = _NODE.search(self.text)
        return int(m.group(1)) if m else None

    @property
    def question(self) -> str:
        """The question ("Question: ..." in the user text)."""
        return self.text.split("Question:", 1)[1].split("\n", 1)[0].strip() if "Question:" in self.text else ""

    @property
    def objects(self) -> dict[int, tuple[float, float]]:
        """The listed objects' centres ("N: (x, y) ..." lines of the user text), by id."""
        return {int(m.group(1)): (float(m.group(2)), float(m.group(3))) for m in _OBJECT.finditer(self.text)}

    def pixel(self, x: float, y: float) -> tuple[float, float] | None:
        """The top-view pixel of (x, y) by the transform the user text states, or None."""
        m = _TOP.search(self.text)
        if m is None:
            return None
        x0, s, y0 = float(m.group(1)), float(m.group(2)), float(m.group(3))
        return (x - x0) * s, (y0 - y) * s

    def shows(self, u: float, v: float, radius: int = 4) -> bool:
        """Whether the first image (the top view) has points drawn within ``radius`` px of (u, v):
        anything but the background there, as a model would see something."""
        from PIL import Image

        from datagraph_cli.render.style import BACKGROUND

        if not self.images:
            return False
        img = Image.open(io.BytesIO(self.images[0])).convert("RGB")
        x, y = int(u), int(v)
        if not (0 <= x < img.width and 0 <= y < img.height):
            return False
        box = img.crop((max(0, x - radius), max(0, y - radius), x + radius + 1, y + radius + 1))
        return any(c != tuple(BACKGROUND) for _, c in box.getcolors(box.width * box.height) or [])

    @property
    def photos(self) -> list[bytes]:
        """The JPEG images the request carried (camera keyframes; the lidar views are PNG)."""
        return [b for b in self.images if b.startswith(b"\xff\xd8\xff")]

    @property
    def photo_names(self) -> list[str]:
        """The photographs' names, in the order the user text lists them ("camera front 0 (t = ...")."""
        return _PHOTO.findall(self.text)

    def colour_at(self, rgb: tuple[int, int, int], tolerance: int) -> tuple[int, float, float] | None:
        """(photograph index, u, v): the photograph with most pixels of the colour, and the median
        column and row of them there (None when no photograph shows it)."""
        import numpy as np
        from PIL import Image

        best = None
        for i, jpeg in enumerate(self.photos):
            px = np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB"), dtype=np.int16)
            rows, cols = np.nonzero(np.all(np.abs(px - np.array(rgb, dtype=np.int16)) <= tolerance, axis=-1))
            if len(rows) and (best is None or len(rows) > best[0]):
                best = (len(rows), i, float(np.median(cols)), float(np.median(rows)))
        return None if best is None else best[1:]

    def colour_pixels(self, rgb: tuple[int, int, int], tolerance: int) -> list[int]:
        """Per photograph, how many of its pixels are within ``tolerance`` (each channel) of ``rgb``."""
        import numpy as np
        from PIL import Image

        out = []
        for jpeg in self.photos:
            px = np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB"), dtype=np.int16)
            out.append(int(np.all(np.abs(px - np.array(rgb, dtype=np.int16)) <= tolerance, axis=-1).sum()))
        return out

    def summary(self) -> dict[str, Any]:
        """What the benchmark logs: sizes and counts, not the bytes."""
        return {
            "t": self.t,
            "bytes": len(self.body),
            "images": len(self.images),
            "image_url_chars": self.image_url_chars,
            "text_chars": self.text_chars,
            "node": self.node,
        }


def _read(req: Request) -> None:
    """Fill in what the body says: the user text, the images, the sizes."""
    try:
        req.data = json.loads(req.body)
    except ValueError:
        return
    messages = req.data.get("messages") if isinstance(req.data, dict) else None
    for msg in messages if isinstance(messages, list) else []:
        content = msg.get("content") if isinstance(msg, dict) else None
        if isinstance(content, str):
            req.text_chars += len(content)
            continue
        for part in content if isinstance(content, list) else []:
            if not isinstance(part, dict):
                continue
            if part.get("type") == "text":
                text = str(part.get("text", ""))
                req.text_chars += len(text)
                if msg.get("role") == "user":
                    req.text = f"{req.text}\n{text}" if req.text else text
            elif part.get("type") == "image_url":
                url = str((part.get("image_url") or {}).get("url", ""))
                req.image_url_chars += len(url)
                try:
                    req.images.append(base64.b64decode(url.split(",", 1)[1], validate=True))
                except (IndexError, ValueError):
                    req.images.append(b"")


class FakeLMM(ThreadingHTTPServer):
    """The server. ``script``: actions for the next requests, in order (then "ok"); ``delay``: seconds
    before an "ok" reply; ``content``: the reply text of "ok" (default: a JSON answer, found false);
    ``requests``: every request, in arrival order; ``max_in_flight``: most requests handled at once."""

    daemon_threads = True
    request_queue_size = 64

    def __init__(self, *, delay: float = 0.0, content: str | None = None, log: Path | None = None) -> None:
        super().__init__(("127.0.0.1", 0), _Handler)
        self.delay = float(delay)
        self.content = content
        self.script: list[str] = []
        self.requests: list[Request] = []
        self.lock = threading.Lock()
        self.in_flight = 0
        self.max_in_flight = 0
        self.stop = threading.Event()
        self.gate: threading.Event | None = None  # when set: "ok" replies wait for it to open
        self.drip_s = 0.25  # seconds between the bytes of a "drip" reply
        self.dripped = 0  # bytes of "drip" replies actually sent
        self.bomb_bytes = 512 * 1024 * 1024  # what a "gzip-bomb" body inflates to
        self.by_node: dict[int, str] = {}  # node -> the "ok" reply text for it
        self.delay_by_node: dict[int, float] = {}  # node -> seconds its "ok" reply takes (else ``delay``)
        self.targets: list[tuple[str, float, float]] = []  # what "ok" replies point at, where seen
        self.point_by = "id"  # "id": a listed object near the target (else its pixel); "pixel": always
        self.match_m = 0.3  # a listed object this near a target is the target
        self.unknown_nodes: set[int] = set()  # with targets: these nodes answer found null
        self.outside: dict[int, list[tuple[str, float, float]]] = {}  # node -> reported by pixel, anywhere
        self.pixel_size: list[float] | None = None  # the size [l, w, h] pixel detections give (None: none)
        # A "vision" model: "ok" replies say found when a photograph (a JPEG image part) shows at least
        # ``min_pixels`` pixels within ``tolerance`` of ``(label, (r, g, b))``; it never looks at the text.
        self.vision: tuple[str, tuple[int, int, int]] | None = None
        self.vision_min_pixels = 20
        self.vision_tolerance = 60
        # With ``vision``: point at the colour in the photograph that shows most of it, by the
        # photograph's name and the pixel at the middle of its colour ({"image", "pixel"}).
        self.vision_point = False
        self._log = open(log, "a", encoding="utf-8") if log is not None else None  # closed in close()
        self._thread = threading.Thread(target=self.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def url(self) -> str:
        """The base URL, as a user gives it (``--lmm-url``)."""
        return f"http://127.0.0.1:{self.server_address[1]}/v1"

    def __enter__(self) -> FakeLMM:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.stop.set()
        if self._thread.is_alive():
            self.shutdown()
            self._thread.join(timeout=5)
        self.server_close()
        if self._log is not None:
            self._log.close()

    def take(self, req: Request) -> str:
        """The next action, recording ``req`` under it."""
        with self.lock:
            req.action = self.script.pop(0) if self.script else "ok"
            self.requests.append(req)
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
            if self._log is not None:
                self._log.write(json.dumps(req.summary()) + "\n")
                self._log.flush()
        return req.action

    def done(self) -> None:
        with self.lock:
            self.in_flight -= 1

    def go_down(self) -> None:
        """Stop listening now: the next connection is refused."""
        self.socket.close()
        threading.Thread(target=self.shutdown, daemon=True).start()


@functools.lru_cache(maxsize=2)
def gzip_bomb(size: int) -> bytes:
    """A gzip stream of ``size`` zero bytes (about size / 1000 bytes long)."""
    z = zlib.compressobj(9, zlib.DEFLATED, 31)
    block = bytes(1024 * 1024)
    out = [z.compress(block) for _ in range(size // len(block))]
    return b"".join(out) + z.compress(bytes(size % len(block))) + z.flush()


def _nested(depth: int) -> str:
    return "[" * depth + "]" * depth


def completion(content: str, finish: str = "stop", usage: bool = True) -> dict[str, Any]:
    """A chat-completions reply carrying ``content``."""
    data: dict[str, Any] = {
        "id": "fake",
        "object": "chat.completion",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": finish}],
    }
    if usage:
        data["usage"] = {"prompt_tokens": 700, "completion_tokens": 30, "total_tokens": 730}
    return data


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # keep-alive, as a real server (httpx reuses connections)
    disable_nagle_algorithm = True  # as real servers: the reply is not held for the client's delayed ACK
    timeout = 30  # per socket operation: a stuck client cannot hold a handler thread for ever
    server: FakeLMM

    def log_message(self, *args: object) -> None:  # keep test output quiet
        pass

    def _send(self, code: int, body: bytes, ctype: str = "application/json", headers: tuple = ()) -> None:
        try:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            for k, v in headers:
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):
            pass

    def _json(self, code: int, data: Any, headers: tuple = ()) -> None:
        self._send(code, json.dumps(data).encode(), headers=headers)

    def do_POST(self) -> None:
        srv = self.server
        length = int(self.headers.get("Content-Length", "0") or 0)
        if not 0 <= length <= MAX_BODY:
            self.close_connection = True
            self._json(400, {"error": {"message": "bad request"}})
            return
        body = self.rfile.read(length)
        req = Request(time.monotonic(), self.path, self.headers.get("Authorization"), "", body)
        _read(req)
        action = srv.take(req)
        try:
            if self.path.rstrip("/") != "/v1/chat/completions":
                self._json(404, {"error": {"message": "no such route"}})
            else:
                self._act(action, req)
        finally:
            srv.done()

    def _act(self, action: str, req: Request) -> None:
        srv = self.server
        token = (req.auth or "").removeprefix("Bearer ")
        if action == "ok":
            delay = srv.delay_by_node.get(req.node, srv.delay) if req.node is not None else srv.delay
            srv.stop.wait(max(0.0, delay - (time.monotonic() - req.t)))  # the model "thinking"
            if srv.gate is not None:  # held until the test opens it (or the server stops)
                while not srv.gate.wait(0.05) and not srv.stop.is_set():
                    pass
            reply = {"answer": f"nothing like that in node {req.node}", "found": False}
            content = srv.content if srv.content is not None else json.dumps(reply)
            if req.node in srv.by_node:
                content = srv.by_node[req.node]
            elif srv.vision is not None:
                content = json.dumps(_looking(srv, req))
            elif srv.targets or srv.outside:
                content = json.dumps(_pointing(srv, req))
            self._json(200, completion(content))
        elif action in ("500", "502", "503"):
            self._json(int(action), {"error": {"message": "upstream overloaded"}})
        elif action == "500-echo":
            self._json(500, {"error": {"message": f"upstream rejected {token}"}})
        elif action == "429":
            self._json(429, {"error": {"message": "slow down"}}, headers=(("Retry-After", "0"),))
        elif action == "429-long":
            self._json(429, {"error": {"message": "slow down"}}, headers=(("Retry-After", "100"),))
        elif action == "401":
            self._json(401, {"error": {"message": f"Incorrect API key provided: {token}"}})
        elif action == "404":
            self._json(404, {"error": {"message": 'model "nope" not found, try pulling it first'}})
        elif action == "reset":
            self.close_connection = True  # no reply at all
        elif action == "die":
            srv.go_down()
            self.close_connection = True
        elif action == "slow":
            srv.stop.wait(4.0)
            self._json(200, completion('{"answer": "late", "found": null}'))
        elif action == "notjson":
            self._send(200, b"<html><body>proxy login required</body></html>", ctype="text/html")
        elif action == "nochoices":
            self._json(200, {"object": "chat.completion", "choices": []})
        elif action == "text":
            self._json(200, completion("I think there is a table near the right wall.", usage=False))
        elif action == "fenced":
            fenced = '{"answer": "a table, about 1 m long", "found": true}'
            self._json(200, completion(f"Here you go:\n```json\n{fenced}\n```"))
        elif action == "cutoff":
            self._json(200, completion("<think>First I look at the top view, the walls are", finish="length"))
        elif action == "echo-headers":
            seen = "; ".join(f"{k}: {v}" for k, v in self.headers.items())
            self._json(200, completion(json.dumps({"answer": f"you sent {seen}", "found": None})))
        elif action == "drip":
            self._drip(json.dumps(completion('{"answer": "slowly", "found": false}')).encode())
        elif action == "drip-headers":
            self._drip_headers(json.dumps(completion('{"answer": "eventually", "found": false}')).encode())
        elif action == "gzip-bomb":
            self._send(200, gzip_bomb(srv.bomb_bytes), headers=(("Content-Encoding", "gzip"),))
        elif action == "big-body":
            self._json(200, completion(json.dumps({"answer": "x" * (5 * 1024 * 1024), "found": True})))
        elif action == "huge-answer":
            self._json(200, completion(json.dumps({"answer": "y" * (1024 * 1024), "found": True})))
        elif action == "nan-usage":
            data = completion('{"answer": "a table", "found": true}')
            data["usage"] = {"prompt_tokens": float("nan"), "completion_tokens": float("inf"), "total_tokens": 3}
            self._json(200, data)
        elif action == "surrogate":
            self._json(200, completion('{"answer": "odd \\ud800 text", "found": true}'))
        elif action == "surrogate-text":
            self._json(200, completion("plain \ud800 prose"))
        elif action == "nested-body":
            self._send(200, _nested(100_000).encode())
        elif action == "nested-content":
            self._json(200, completion('{"answer": ' + _nested(100_000) + ', "found": true}'))
        elif action == "nested-error":
            self._send(400, ('{"error": {"message": ' + _nested(100_000) + "}}").encode())
        else:
            self._json(500, {"error": {"message": f"unknown action {action!r}"}})

    def _drip(self, body: bytes) -> None:
        """Headers now, then the body one byte every ``drip_s`` seconds (until the client hangs up)."""
        srv = self.server
        try:
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.flush()
            for i in range(len(body)):
                if srv.stop.wait(srv.drip_s):
                    return
                self.wfile.write(body[i : i + 1])
                self.wfile.flush()
                with srv.lock:
                    srv.dripped += 1
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True

    def _drip_headers(self, body: bytes, lines: int = 200) -> None:
        """The status line now, then one header line every ``drip_s`` seconds, then the body."""
        srv = self.server
        try:
            self.wfile.write(b"HTTP/1.1 200 OK\r\n")
            self.wfile.flush()
            for i in range(lines):
                if srv.stop.wait(srv.drip_s):
                    return
                self.wfile.write(f"X-Filler-{i}: waiting\r\n".encode())
                self.wfile.flush()
                with srv.lock:
                    srv.dripped += 1
            self.wfile.write(f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n".encode())
            self.wfile.write(body)
            self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError):
            pass
        self.close_connection = True


def _looking(srv: FakeLMM, req: Request) -> dict[str, Any]:
    """A vision model's reply: found when a photograph shows the colour of ``srv.vision``."""
    assert srv.vision is not None
    label, rgb = srv.vision
    counts = req.colour_pixels(rgb, srv.vision_tolerance)
    if not counts:
        return {"answer": "no photograph to look at", "found": None}
    seen = [i for i, n in enumerate(counts) if n >= srv.vision_min_pixels]
    if not seen:
        return {"answer": f"no {label} in the {len(counts)} photographs", "found": False}
    detection: dict[str, Any] = {"label": label, "confidence": 0.9, "evidence": f"{max(counts)} pixels of its colour"}
    at = req.colour_at(rgb, srv.vision_tolerance) if srv.vision_point else None
    if at is not None:
        detection |= {"image": req.photo_names[at[0]], "pixel": [round(at[1], 1), round(at[2], 1)]}
    return {
        "answer": f"a {label} in photograph(s) {', '.join(map(str, seen))} ({max(counts)} pixels)",
        "found": True,
        "detections": [detection],
    }


def _pointing(srv: FakeLMM, req: Request) -> dict[str, Any]:
    """A reply pointing at the targets the request's top view shows (see the module's docstring)."""
    if req.node in srv.unknown_nodes:
        return {"answer": "the view is too sparse to tell", "found": None, "detections": []}
    listed = req.objects
    found = []
    for label, x, y in srv.targets:
        near = [(math.dist(c, (x, y)), i) for i, c in listed.items() if math.dist(c, (x, y)) <= srv.match_m]
        uv = req.pixel(x, y)
        if srv.point_by == "id" and near:
            found.append({"label": label, "object": min(near)[1], "confidence": 0.9, "evidence": "listed"})
        elif uv is not None and req.shows(*uv):
            found.append({"label": label, "pixel": [round(uv[0], 1), round(uv[1], 1)], "confidence": 0.7})
            if srv.pixel_size is not None:
                found[-1]["size"] = srv.pixel_size
    for label, x, y in srv.outside.get(req.node or -1, []):
        uv = req.pixel(x, y)
        if uv is not None:
            found.append({"label": label, "pixel": [round(uv[0], 1), round(uv[1], 1)], "confidence": 0.5})
    what = ", ".join(sorted({d["label"] for d in found})) or "nothing asked about"
    return {"answer": f"{len(found)} seen in node {req.node}: {what}", "found": bool(found), "detections": found}


def closed_port() -> int:
    """A port on 127.0.0.1 that nothing listens on."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="A fake chat-completions server on 127.0.0.1 (prints its URL).")
    ap.add_argument("--delay", type=float, default=0.0, help="seconds before each reply (the model's latency)")
    ap.add_argument("--log", type=Path, help="append one JSON line per request to this file")
    args = ap.parse_args(argv)
    with FakeLMM(delay=args.delay, log=args.log) as srv:
        print(srv.url, flush=True)
        try:
            srv._thread.join()
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
