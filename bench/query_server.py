"""A delayed OpenAI-compatible chat-completions server on 127.0.0.1, for bench_query.py.

Every POST to ``.../chat/completions`` is answered after a fixed ``delay`` seconds with a JSON
reply (``found`` false, so a query never stops early). The server records, per request, when it
arrived, the body size, the number of images and of text characters in the user message. Waits are
bounded (``stop`` ends them) and the server listens on 127.0.0.1 only.

    with DelayedServer(delay=1.0) as srv:
        ...  # point --lmm-url at srv.url
        print(srv.calls, srv.bodies)
"""

from __future__ import annotations

import json
import re
import threading
import time
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

MAX_BODY = 64 * 1024 * 1024
_NODE = re.compile(r"Area: node (\d+)")


@dataclass
class Received:
    """One request as the server saw it."""

    t: float  # time.monotonic() when the body was read
    bytes: int  # request body size
    images: int  # image_url parts in the messages
    image_b64_bytes: int  # characters of the data: URLs (base64 PNG)
    text_chars: int  # characters of all text parts and string contents (system prompt + user text)
    node: int | None  # from "Area: node N" in the user text


class DelayedServer(ThreadingHTTPServer):
    daemon_threads = True
    request_queue_size = 64

    def __init__(self, delay: float) -> None:
        super().__init__(("127.0.0.1", 0), _Handler)
        self.delay = float(delay)
        self.lock = threading.Lock()
        self.received: list[Received] = []
        self.stop = threading.Event()
        self._thread = threading.Thread(target=self.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/v1"

    @property
    def calls(self) -> int:
        with self.lock:
            return len(self.received)

    def reset(self) -> None:
        with self.lock:
            self.received.clear()

    def __enter__(self) -> DelayedServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.shutdown()
        self.server_close()
        self._thread.join(timeout=5)


def _inspect(body: dict) -> tuple[int, int, int, int | None]:
    images = b64 = chars = 0
    node = None
    for msg in body.get("messages") or []:
        content = msg.get("content") if isinstance(msg, dict) else None
        if isinstance(content, str):
            chars += len(content)
            continue
        for part in content or []:
            if not isinstance(part, dict):
                continue
            if part.get("type") == "image_url":
                images += 1
                b64 += len(str((part.get("image_url") or {}).get("url", "")))
            elif part.get("type") == "text":
                text = str(part.get("text", ""))
                chars += len(text)
                m = _NODE.search(text)
                if m and node is None:
                    node = int(m.group(1))
    return images, b64, chars, node


class _Handler(BaseHTTPRequestHandler):
    timeout = 30  # per socket operation: a stuck client cannot hold a handler thread for ever
    protocol_version = "HTTP/1.1"  # keep-alive, as a real server (httpx reuses connections)
    disable_nagle_algorithm = True  # TCP_NODELAY, as real servers: headers and body in separate writes
    # otherwise wait out the client's 40 ms delayed ACK on every response
    server: DelayedServer

    def log_message(self, *args: object) -> None:
        pass

    def _send(self, code: int, payload: dict) -> None:
        data = json.dumps(payload).encode()
        try:
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            pass

    def do_POST(self) -> None:
        srv = self.server
        length = int(self.headers.get("Content-Length", "0") or 0)
        if not 0 < length <= MAX_BODY or not self.path.rstrip("/").endswith("/chat/completions"):
            self._send(400, {"error": {"message": "bad request"}})
            return
        raw = self.rfile.read(length)
        arrived = time.monotonic()
        try:
            body = json.loads(raw)
            images, b64, chars, node = _inspect(body)
        except (ValueError, AttributeError, TypeError):
            self._send(400, {"error": {"message": "body is not JSON"}})
            return
        with srv.lock:
            srv.received.append(Received(arrived, length, images, b64, chars, node))
        srv.stop.wait(max(0.0, srv.delay - (time.monotonic() - arrived)))  # the model "thinking"
        reply = {"answer": f"nothing like that in node {node}", "found": False}
        self._send(
            200,
            {
                "id": "bench",
                "object": "chat.completion",
                "model": body.get("model", ""),
                "choices": [
                    {
                        "index": 0,
                        "message": {"role": "assistant", "content": json.dumps(reply)},
                        "finish_reason": "stop",
                    }
                ],
                "usage": {"prompt_tokens": 0, "completion_tokens": 12, "total_tokens": 12},
            },
        )
