"""A scripted OpenAI-compatible chat-completions server on 127.0.0.1 for the LMM fault tests.

Each request takes the next action from ``script`` ("ok" once the script is empty) and is recorded
(``requests``: Authorization header, path, action). Every wait is bounded; ``stop`` ends them.
"""

from __future__ import annotations

import base64
import json
import socket
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

FAKE_KEY = "sk-robustness-ZQ7xDISTINCTIVEk3y-0042"


class Server(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self) -> None:
        super().__init__(("127.0.0.1", 0), _Handler)
        self.script: list[str] = []
        self.lock = threading.Lock()
        self.requests: list[dict] = []
        self.stop = threading.Event()
        self._thread = threading.Thread(target=self.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/v1"

    def __enter__(self) -> Server:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.shutdown()
        self.server_close()
        self._thread.join(timeout=5)

    def take(self) -> str:
        with self.lock:
            return self.script.pop(0) if self.script else "ok"

    def go_down(self) -> None:
        """Stop listening now: the next connection is refused."""
        self.socket.close()
        threading.Thread(target=self.shutdown, daemon=True).start()


class _Handler(BaseHTTPRequestHandler):
    timeout = 5
    server: Server

    def log_message(self, *args) -> None:
        pass

    def _send(self, code: int, body: bytes, ctype: str = "application/json", headers=()) -> None:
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

    def _ok(self, node: str) -> None:
        reply = {"answer": f"no table here (node {node})", "found": False}
        data = {
            "id": "x",
            "object": "chat.completion",
            "choices": [
                {"index": 0, "message": {"role": "assistant", "content": json.dumps(reply)}, "finish_reason": "stop"}
            ],
        }
        self._send(200, json.dumps(data).encode())

    def do_POST(self) -> None:
        srv = self.server
        raw = self.rfile.read(int(self.headers.get("Content-Length", "0")))
        action = srv.take()
        node, images = "?", []
        try:
            for part in json.loads(raw)["messages"][-1]["content"]:
                if part.get("type") == "image_url":
                    images.append(base64.b64decode(part["image_url"]["url"].split(",", 1)[1]))
        except (ValueError, KeyError, IndexError, TypeError, AttributeError):
            pass
        try:
            text = json.dumps(json.loads(raw)["messages"][-1]["content"][0]["text"])
            node = text.split("Area: node ", 1)[1].split(",", 1)[0]
        except (ValueError, KeyError, IndexError, TypeError):
            pass
        with srv.lock:
            srv.requests.append(
                {
                    "auth": self.headers.get("Authorization"),
                    "path": self.path,
                    "action": action,
                    "node": node,
                    "images": images,
                }
            )
        if action == "ok":
            self._ok(node)
        elif action == "die":  # the server process dies mid-request: no reply, nothing listening
            srv.go_down()
            self.close_connection = True
        elif action in ("500", "502", "503"):
            self._send(int(action), b'{"error": {"message": "upstream overloaded"}}')
        elif action == "429":
            self._send(429, b'{"error": {"message": "rate limit"}}', headers=[("Retry-After", "0")])
        elif action == "401":  # like OpenAI: the rejected key is echoed back
            self._send(401, json.dumps({"error": {"message": f"Incorrect API key provided: {FAKE_KEY}"}}).encode())
        elif action == "slow":
            srv.stop.wait(4.0)
            self._ok(node)
        elif action == "notjson":
            self._send(200, b"<html><body>proxy login required</body></html>", ctype="text/html")
        elif action == "nochoices":
            self._send(200, b'{"object": "chat.completion", "model": "m"}')
        elif action == "reset":
            self.close_connection = True
        else:
            self._send(500, b"unknown action")


def closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port
