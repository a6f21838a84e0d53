"""OpenAIBackend against a real HTTP server on 127.0.0.1 that answers from what it was sent.

The server decodes every PNG data URL it receives, checks it is a PNG of the configured size,
counts non-background pixels, and replies with an answer naming the question and the images:
so a passing test proves the question, the geometry summary and real images arrived.
Scripted failures (500, 429, reset, slow, 401, junk) test retries and error messages.
"""

from __future__ import annotations

import base64
import io
import json
import socket
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from datagraph_cli.backends import openai as lmm
from datagraph_cli.backends.openai import (
    OpenAIBackend,
    image_tokens,
    make_backend,
    parse_reply,
    resolve_backend_settings,
)
from datagraph_cli.errors import InputError, LMMError
from datagraph_cli.types import NodeSnapshot

FAKE_KEY = "sk-test-DISTINCTIVE-9f3b2c7e1a"
SIZE = 96  # small images keep the suite fast; the server checks this exact size


# --------------------------------------------------------------------------------------------------
# Real point clouds


def box_room(seed: int = 0, n: int = 4000, size=(4.0, 3.0, 2.5), table: bool = True) -> np.ndarray:
    """Points sampled on the floor, ceiling and walls of a box room (sensor at 1 m above the floor)."""
    rng = np.random.default_rng(seed)
    lx, ly, lz = size
    floor_z = -1.0
    per = n // 6
    pts = []
    for z in (floor_z, floor_z + lz):  # floor, ceiling
        pts.append(np.c_[rng.uniform(-lx / 2, lx / 2, per), rng.uniform(-ly / 2, ly / 2, per), np.full(per, z)])
    for x in (-lx / 2, lx / 2):
        pts.append(np.c_[np.full(per, x), rng.uniform(-ly / 2, ly / 2, per), rng.uniform(floor_z, floor_z + lz, per)])
    for y in (-ly / 2, ly / 2):
        pts.append(np.c_[rng.uniform(-lx / 2, lx / 2, per), np.full(per, y), rng.uniform(floor_z, floor_z + lz, per)])
    if table:  # a 1 x 0.6 m table top at 0.75 m
        m = 300
        pts.append(np.c_[rng.uniform(0.5, 1.5, m), rng.uniform(-0.3, 0.3, m), np.full(m, floor_z + 0.75)])
    return np.concatenate(pts) + rng.normal(0, 0.005, (sum(len(p) for p in pts), 3))


def snapshot(node_id: int = 3, seed: int = 0) -> NodeSnapshot:
    pts = box_room(seed)
    return NodeSnapshot(
        node_id=node_id,
        position=np.array([0.2, -0.1, 0.0]),
        orientation=np.array([0.0, 0.0, 0.0, 1.0]),
        points=pts,
        content_hash=f"hash-{node_id}-{seed}",
    )


def _have(module: str, *names: str) -> bool:
    try:
        mod = __import__(f"datagraph_cli.{module}", fromlist=list(names))
    except ImportError:
        return False
    return all(hasattr(mod, n) for n in names)


def _fallback_describe(points: np.ndarray, position: np.ndarray) -> str:
    lo, hi = points.min(0), points.max(0)
    return f"extent {hi[0] - lo[0]:.1f} x {hi[1] - lo[1]:.1f} m, height span {hi[2] - lo[2]:.1f} m"


def _fallback_render(points, position, orientation, size=512):
    """Top and oblique scatter views (only used until render.py exists)."""
    out = []
    for name, proj in (("top", points[:, :2]), ("oblique", np.c_[points[:, 0] + 0.5 * points[:, 1], points[:, 2]])):
        img = Image.new("RGB", (size, size), (255, 255, 255))
        lo, hi = proj.min(0), proj.max(0)
        uv = ((proj - lo) / np.maximum(hi - lo, 1e-9) * (size - 1)).astype(int)
        arr = np.asarray(img).copy()
        arr[size - 1 - uv[:, 1], uv[:, 0]] = (30, 30, 200)
        out.append((name, Image.fromarray(arr)))
    return out


# The real describe/render (the backend's defaults) when the analyst's modules exist; stand-ins otherwise.
REAL_ANALYST = _have("geometry.measure", "measure", "summary_text")
REAL_RENDER = _have("render.views", "render_node_views")
VIEW_KW = ({} if REAL_ANALYST else {"describe": _fallback_describe}) | (
    {} if REAL_RENDER else {"render": _fallback_render}
)


# --------------------------------------------------------------------------------------------------
# The server


class LMMServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self):
        super().__init__(("127.0.0.1", 0), Handler)
        self.script: list[str] = []  # actions for the next requests, in order; then "ok"
        self.lock = threading.Lock()
        self.requests: list[dict] = []  # {"auth", "body", "action"}
        self.in_flight = 0
        self.max_in_flight = 0
        self.hold = 0.0  # seconds each "ok" reply is held (concurrency test)
        self.content: str | None = None  # override of the reply content for "ok"
        self.stop = threading.Event()

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/v1"

    def next_action(self) -> str:
        with self.lock:
            return self.script.pop(0) if self.script else "ok"


def inspect_images(body: dict) -> tuple[str, str, list[dict]]:
    """(question text, full user text, [{"w","h","ink","format"}]) from a chat-completions body."""
    system = [m for m in body["messages"] if m["role"] == "system"]
    user = [m for m in body["messages"] if m["role"] == "user"][-1]
    assert system and "JSON" in system[0]["content"]
    texts = [p["text"] for p in user["content"] if p["type"] == "text"]
    images = []
    for part in user["content"]:
        if part["type"] != "image_url":
            continue
        url = part["image_url"]["url"]
        head, b64 = url.split(",", 1)
        assert head == "data:image/png;base64"
        raw = base64.b64decode(b64, validate=True)
        img = Image.open(io.BytesIO(raw))
        fmt = img.format
        rgb = np.asarray(img.convert("RGB")).astype(int)
        corner = rgb[0, 0]
        ink = int((np.abs(rgb - corner).sum(-1) > 30).sum())  # pixels not of the background colour
        images.append({"w": img.size[0], "h": img.size[1], "ink": ink, "format": fmt})
    text = "\n".join(texts)
    question = text.split("Question:", 1)[1].split("\n", 1)[0].strip() if "Question:" in text else ""
    return question, text, images


class Handler(BaseHTTPRequestHandler):
    timeout = 5  # a stuck client cannot hold a server thread forever
    server: LMMServer

    def log_message(self, *args):  # keep test output quiet
        pass

    def _send(self, code: int, body: bytes, ctype="application/json", headers=()):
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

    def _reply(self, content: str, usage=True, finish="stop"):
        data = {
            "id": "x",
            "object": "chat.completion",
            "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": finish}],
        }
        if usage:
            data["usage"] = {"prompt_tokens": 700, "completion_tokens": 30, "total_tokens": 730}
        self._send(200, json.dumps(data).encode())

    def do_POST(self):
        srv = self.server
        n = int(self.headers.get("Content-Length", "0"))
        raw = self.rfile.read(n)
        action = srv.next_action()
        with srv.lock:
            srv.requests.append(
                {"auth": self.headers.get("Authorization"), "raw": raw, "action": action, "path": self.path}
            )
            srv.in_flight += 1
            srv.max_in_flight = max(srv.max_in_flight, srv.in_flight)
        try:
            self._act(action, raw)
        finally:
            with srv.lock:
                srv.in_flight -= 1

    def _act(self, action: str, raw: bytes):
        srv = self.server
        if self.path != "/v1/chat/completions":
            self._send(404, b'{"error": {"message": "no such route"}}')
            return
        if action == "500":
            self._send(500, b'{"error": {"message": "internal oops"}}')
        elif action == "500-echo":
            self._send(500, json.dumps({"error": {"message": f"upstream rejected {FAKE_KEY}"}}).encode())
        elif action == "429":
            self._send(429, b'{"error": {"message": "slow down"}}', headers=[("Retry-After", "0")])
        elif action == "429-long":
            self._send(429, b'{"error": {"message": "slow down"}}', headers=[("Retry-After", "100")])
        elif action == "reset":
            self.close_connection = True  # close without any reply
        elif action == "slow":
            srv.stop.wait(3.0)  # bounded; the client times out long before
            self._reply('{"answer": "late", "found": null}')
        elif action == "401":
            # Like OpenAI, echo the key in the error body: the client must not repeat it.
            self._send(401, json.dumps({"error": {"message": f"Incorrect API key provided: {FAKE_KEY}"}}).encode())
        elif action == "404":
            self._send(404, b'{"error": {"message": "model \\"nope\\" not found, try pulling it first"}}')
        elif action == "notjson":
            self._send(200, b"<html>proxy login</html>", ctype="text/html")
        elif action == "nochoices":
            self._send(200, b'{"object": "chat.completion", "choices": []}')
        elif action == "text":
            self._reply("I think there is a table near the right wall.", usage=False)
        elif action == "cutoff":  # a reasoning model that hit max_tokens while thinking
            self._reply("<think>First I look at the top view, the walls are", finish="length")
        elif action == "fenced":
            self._reply('Here you go:\n```json\n{"answer": "a table, about 1 m long", "found": true}\n```\n')
        elif action == "ok":
            body = json.loads(raw)
            question, text, images = inspect_images(body)
            if srv.hold:
                srv.stop.wait(srv.hold)
            ok = all(i["format"] == "PNG" and i["w"] == i["h"] == SIZE and i["ink"] > 0 for i in images)
            answer = (
                f"question={question!r}; images={len(images)}; size={images[0]['w']}x{images[0]['h']}; "
                f"ink={[i['ink'] for i in images]}; summary={'Measured geometry' in text}"
            )
            self._reply(srv.content or json.dumps({"answer": answer, "found": bool(images) and ok}))
        else:
            self._send(500, b"unknown action")


@pytest.fixture
def server():
    srv = LMMServer()
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        yield srv
    finally:
        srv.stop.set()
        srv.shutdown()
        srv.server_close()
        thread.join(timeout=5)


def backend(srv: LMMServer, **kw) -> OpenAIBackend:
    opts = dict(model="test-vlm", timeout=5.0, max_retries=3, image_size=SIZE, backoff_base=0.01, backoff_max=0.2)
    opts.update(VIEW_KW)
    opts.update(kw)
    return OpenAIBackend(srv.base, **opts)


def closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


# --------------------------------------------------------------------------------------------------
# Happy path


def test_question_summary_and_images_arrive(server):
    with backend(server) as b:
        ans = b.answer(snapshot(), "Is there a table in this room?")
    assert ans.backend == "openai" and ans.model == "test-vlm"
    assert "question='Is there a table in this room?'" in ans.answer
    assert f"size={SIZE}x{SIZE}" in ans.answer
    assert "summary=True" in ans.answer
    n_images = int(ans.answer.split("images=")[1].split(";")[0])
    assert n_images >= 2  # at least top and oblique
    assert ans.found is True  # every image was a valid PNG of the right size with points drawn
    ink = json.loads(ans.answer.split("ink=")[1].split(";")[0])
    assert all(i > 20 for i in ink)

    d = ans.details
    assert d["attempts"] == 1 and d["parsed"] == "json"
    assert d["payload_bytes"] == len(server.requests[0]["raw"])
    views = [i["view"] for i in d["images"]]
    assert "top" in views and "oblique" in views
    assert all(i["width"] == SIZE for i in d["images"])
    assert d["estimated_image_tokens"] == n_images * image_tokens(SIZE, SIZE)
    assert d["estimated_input_tokens"] > d["estimated_image_tokens"]
    assert d["usage"] == {"prompt_tokens": 700, "completion_tokens": 30, "total_tokens": 730}
    assert d["latency_s"] >= 0
    body = json.loads(server.requests[0]["raw"])
    assert body["model"] == "test-vlm" and body["temperature"] == 0 and body["stream"] is False
    assert server.requests[0]["auth"] is None  # no key configured -> no Authorization header


def test_url_already_ending_in_chat_completions(server):
    with OpenAIBackend(server.base + "/chat/completions/", "m", image_size=SIZE, **VIEW_KW) as b:
        b.answer(snapshot(), "q?")
    assert server.requests[0]["path"] == "/v1/chat/completions"


def test_the_analysts_summary_is_sent(server):
    if not REAL_ANALYST:
        pytest.skip("datagraph_cli.geometry.measure not written yet")
    from datagraph_cli.geometry import measure as analyst

    with backend(server) as b:
        b.answer(snapshot(), "Where is the table?")
    _, text, _ = inspect_images(json.loads(server.requests[0]["raw"]))
    snap = snapshot()
    summary = analyst.summary_text(analyst.measure(snap.points, snap.position)).strip()
    assert summary and summary in text


def test_real_renderer_is_the_default(server):
    if not REAL_RENDER:
        pytest.skip("datagraph_cli.render.views not written yet")
    with OpenAIBackend(server.base, "m", image_size=SIZE) as b:
        ans = b.answer(snapshot(), "Where is the table?")
    assert ans.found is True  # every default view arrived as a valid PNG of SIZE with points drawn
    assert {"top", "oblique"} <= {i["view"] for i in ans.details["images"]}


@pytest.mark.parametrize(
    ("action", "answer", "found", "how"),
    [
        ("text", "I think there is a table near the right wall.", None, "text"),
        ("fenced", "a table, about 1 m long", True, "fenced"),
        ("cutoff", "(the reply was cut off at max_tokens)", None, "empty"),
    ],
)
def test_reply_shapes(server, action, answer, found, how):
    server.script = [action]
    with backend(server) as b:
        ans = b.answer(snapshot(), "table?")
    assert (ans.answer, ans.found, ans.details["parsed"]) == (answer, found, how)


# --------------------------------------------------------------------------------------------------
# Retries


def test_on_sent_is_called_once_the_body_is_out_before_the_reply(server):
    """The query engine draws the rest of a plan on this signal: it must come while the reply is
    still being held, once the whole body is out, and again for each retried attempt (harmless)."""
    server.hold = 0.6
    sent: list[tuple[float, int]] = []
    with backend(server) as b:
        t0 = time.monotonic()
        ans = b.answer(snapshot(), "door?", on_sent=lambda: sent.append((time.monotonic() - t0, len(server.requests))))
        total = time.monotonic() - t0
    assert ans.answer and len(sent) == 1
    at, requests_seen = sent[0]
    assert at < total - 0.5  # well before the held reply came back
    assert requests_seen in (0, 1)  # the server may not have logged it yet; it has not replied
    server.hold = 0.0
    server.requests.clear()
    server.script = ["500"]
    sent.clear()
    with backend(server) as b:
        b.answer(snapshot(), "door?", on_sent=lambda: sent.append((0.0, 0)))
    assert len(server.requests) == 2 and len(sent) == 2  # each attempt's body went out


def test_500_then_success_is_retried(server):
    server.script = ["500", "500"]
    with backend(server) as b:
        ans = b.answer(snapshot(), "door?")
    assert ans.details["attempts"] == 3
    assert [r["action"] for r in server.requests] == ["500", "500", "ok"]


def test_429_then_success_honours_retry_after(server):
    server.script = ["429"]
    with backend(server, backoff_base=5.0, backoff_max=5.0) as b:  # exponential wait would be 2.5-5 s
        t0 = time.monotonic()
        ans = b.answer(snapshot(), "door?")
    assert time.monotonic() - t0 < 2.0  # Retry-After: 0 was used instead
    assert ans.details["attempts"] == 2


def test_retry_after_is_capped(server):
    server.script = ["429-long"]  # Retry-After: 100
    with backend(server, backoff_max=0.1) as b:
        t0 = time.monotonic()
        ans = b.answer(snapshot(), "door?")
    assert time.monotonic() - t0 < 2.0
    assert ans.details["attempts"] == 2


def test_connection_reset_is_retried(server):
    server.script = ["reset"]
    with backend(server) as b:
        ans = b.answer(snapshot(), "door?")
    assert ans.details["attempts"] == 2


def test_persistent_500_gives_up_after_max_retries(server):
    server.script = ["500"] * 10
    with backend(server, max_retries=2) as b, pytest.raises(LMMError) as err:
        b.answer(snapshot(), "door?")
    assert len(server.requests) == 3
    msg = str(err.value)
    assert "3 attempts" in msg and "HTTP 500" in msg and "internal oops" in msg
    assert f"127.0.0.1:{server.server_address[1]}" in msg and "\n" not in msg


def test_persistent_429_says_rate_limited(server):
    server.script = ["429"] * 10
    with backend(server, max_retries=1) as b, pytest.raises(LMMError, match="rate-limiting.*--concurrency"):
        b.answer(snapshot(), "door?")
    assert len(server.requests) == 2


def test_backoff_grows_exponentially_with_jitter():
    b = OpenAIBackend("http://127.0.0.1:9/v1", "m", backoff_base=1.0, backoff_max=6.0, **VIEW_KW)
    for attempt, step in ((1, 1.0), (2, 2.0), (3, 4.0), (4, 6.0), (9, 6.0)):
        delays = [b._delay(attempt, None) for _ in range(200)]
        assert step / 2 <= min(delays) and max(delays) <= step
        assert max(delays) - min(delays) > step / 10  # jitter, not a constant
    assert b._delay(1, 0.0) == 0.0 and b._delay(1, 100.0) == 6.0
    b.close()


# --------------------------------------------------------------------------------------------------
# Errors


def test_timeout_is_clear_and_not_retried(server):
    server.script = ["slow"] * 5
    with backend(server, timeout=0.3) as b, pytest.raises(LMMError) as err:
        t0 = time.monotonic()
        b.answer(snapshot(), "door?")
    assert time.monotonic() - t0 < 2.0
    msg = str(err.value)
    assert "0.3 s" in msg and "--lmm-timeout" in msg and "127.0.0.1" in msg
    assert len(server.requests) == 1


def test_401_names_the_variable_never_the_key(server):
    server.script = ["401"]
    with backend(server, api_key=FAKE_KEY) as b:
        with pytest.raises(LMMError) as err:
            b.answer(snapshot(), "door?")
        assert FAKE_KEY not in repr(b)
    assert server.requests[0]["auth"] == f"Bearer {FAKE_KEY}"  # the key was sent...
    msg = str(err.value)
    assert "DATAGRAPH_API_KEY" in msg and "401" in msg
    rendered = "".join(traceback.format_exception(err.value))
    for text in (msg, repr(err.value), rendered):  # ...but never shown
        assert FAKE_KEY not in text
        assert "9f3b2c7e1a" not in text


def test_key_never_in_answer_or_errors_from_server_text(server):
    with backend(server, api_key=FAKE_KEY) as b:
        ans = b.answer(snapshot(), "door?")
        server.script = ["500"] * 10
        server.content = None
        with pytest.raises(LMMError) as err:
            b.answer(snapshot(), "door?")
    assert FAKE_KEY not in json.dumps(ans.details) and FAKE_KEY not in repr(ans)
    assert FAKE_KEY not in str(err.value)


def test_server_echo_of_key_is_scrubbed(server):
    # A server (or proxy) that quotes the key in its 5xx error text: the message keeps the text, not the key.
    server.script = ["500-echo"] * 5
    with backend(server, api_key=FAKE_KEY, max_retries=1) as b, pytest.raises(LMMError) as err:
        b.answer(snapshot(), "door?")
    assert "upstream rejected ***" in str(err.value)
    assert FAKE_KEY not in str(err.value)


def test_401_without_key_says_set_it(server):
    server.script = ["401"]
    with backend(server) as b, pytest.raises(LMMError, match="no API key was sent: set DATAGRAPH_API_KEY"):
        b.answer(snapshot(), "door?")


def test_404_points_at_url_and_model(server):
    server.script = ["404"]
    with backend(server, model="nope") as b, pytest.raises(LMMError) as err:
        b.answer(snapshot(), "door?")
    msg = str(err.value)
    assert "404" in msg and "--lmm-url" in msg and "'nope'" in msg and "not found" in msg
    assert len(server.requests) == 1


def test_wrong_path_gives_404_message(server):
    with OpenAIBackend(server.base.replace("/v1", "/api"), "m", image_size=SIZE, **VIEW_KW) as b:
        with pytest.raises(LMMError, match=r"404 for /api/chat/completions.*--lmm-url"):
            b.answer(snapshot(), "door?")


def test_reply_not_json(server):
    server.script = ["notjson"]
    with backend(server) as b, pytest.raises(LMMError, match=r"not JSON \('<html>proxy login</html>'\)"):
        b.answer(snapshot(), "door?")


def test_reply_without_choices(server):
    server.script = ["nochoices"]
    with backend(server) as b, pytest.raises(LMMError, match="has no choices"):
        b.answer(snapshot(), "door?")


def test_connection_refused_on_closed_port():
    port = closed_port()
    with OpenAIBackend(f"http://127.0.0.1:{port}/v1", "m", image_size=SIZE, backoff_base=0.01, **VIEW_KW) as b:
        t0 = time.monotonic()
        with pytest.raises(LMMError) as err:
            b.answer(snapshot(), "door?")
    assert time.monotonic() - t0 < 2.0  # refused is not retried
    msg = str(err.value)
    assert f"127.0.0.1:{port}" in msg and "is the server running? check --lmm-url" in msg


def test_dns_failure(monkeypatch):
    # No real lookup leaves the machine: getaddrinfo fails like a resolver would for this name.
    real = socket.getaddrinfo

    def fake(host, *a, **k):
        if host == "lmm.nowhere.invalid":
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        return real(host, *a, **k)

    monkeypatch.setattr(socket, "getaddrinfo", fake)
    with OpenAIBackend("http://lmm.nowhere.invalid:8000/v1", "m", image_size=SIZE, **VIEW_KW) as b:
        with pytest.raises(
            LMMError, match=r"cannot resolve LMM host 'lmm.nowhere.invalid' \(lmm.nowhere.invalid:8000\)"
        ):
            b.answer(snapshot(), "door?")


# --------------------------------------------------------------------------------------------------
# Concurrency


def test_parallel_calls_share_one_backend(server):
    server.hold = 0.4
    questions = [f"question number {i}?" for i in range(6)]
    with backend(server) as b, ThreadPoolExecutor(6) as pool:
        t0 = time.monotonic()
        answers = list(pool.map(lambda q: b.answer(snapshot(seed=len(q)), q), questions))
        elapsed = time.monotonic() - t0
    assert server.max_in_flight >= 3  # requests overlapped on the server
    assert elapsed < 6 * 0.4  # faster than serial
    for q, a in zip(questions, answers):  # no cross-talk between threads
        assert f"question={q!r}" in a.answer and a.found is True


# --------------------------------------------------------------------------------------------------
# Parsing, tokens, registry, settings


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('{"answer": "yes, a door", "found": true}', ("yes, a door", True, "json")),
        ('```json\n{"answer": "no", "found": false}\n```', ("no", False, "fenced")),
        ('Sure. {"answer": "maybe", "found": null} Hope it helps', ("maybe", None, "embedded")),
        ('<think>hmm {"answer": "x"}</think>{"answer": "a stair", "found": "yes"}', ("a stair", True, "json")),
        ("There is a ladder.", ("There is a ladder.", None, "text")),
        ("<think>unfinished reasoning", ("", None, "text")),
        ('{"not_answer": 1}', ('{"not_answer": 1}', None, "text")),
    ],
)
def test_parse_reply(text, expected):
    assert parse_reply(text) == expected


@settings(max_examples=200, deadline=None)
@given(st.text())
def test_parse_reply_never_raises(text):
    answer, found, how = parse_reply(text)
    assert isinstance(answer, str) and found in (True, False, None)


def test_image_token_rule():
    assert image_tokens(512, 512) == 85 + 170 * 1
    assert image_tokens(1024, 1024) == 85 + 170 * 4  # scaled to 768 -> 2 x 2 tiles
    assert image_tokens(4096, 2048) == 85 + 170 * 6  # -> 2048x1024 -> 1536x768 -> 3 x 2


def test_make_backend_registry(server):
    b = make_backend("openai", url=server.base, model="m", api_key=FAKE_KEY, image_size=SIZE, **VIEW_KW)
    assert isinstance(b, OpenAIBackend) and isinstance(b, lmm.Backend)
    assert FAKE_KEY not in repr(b)
    b.close()
    with pytest.raises(InputError, match="unknown LMM backend 'gpt'.*builtin, openai"):
        make_backend("gpt")
    with pytest.raises(InputError, match="--lmm-url"):
        make_backend("openai", model="m")
    with pytest.raises(InputError, match="--model"):
        make_backend("openai", url=server.base)


def test_make_backend_builtin():
    try:
        from datagraph_cli.backends.builtin import BuiltinBackend
    except ImportError:
        pytest.skip("datagraph_cli.backends.builtin.BuiltinBackend not written yet")
    b = make_backend("builtin", url="http://example.invalid/v1", model="llava", api_key=FAKE_KEY, timeout=3)
    assert isinstance(b, BuiltinBackend) and b.name == "builtin"
    assert b.model != "llava"  # an LMM model name does not rename the analyst
    assert isinstance(b.prompt_version, str)
    ans = b.answer(snapshot(), "Is there a table?")
    assert ans.backend == "builtin" and isinstance(ans.answer, str)


def test_resolve_settings():
    r = resolve_backend_settings
    assert r(None, None, None, env={}).name == "builtin"  # nothing configured: nothing leaves the machine
    assert r(None, None, None, env={"DATAGRAPH_MODEL": "llava"}).model is None
    assert r(None, None, None, env={"DATAGRAPH_API_KEY": FAKE_KEY}).name == "builtin"
    s = r(None, None, None, env={"DATAGRAPH_LMM_URL": "http://127.0.0.1:11434/v1", "DATAGRAPH_MODEL": "qwen2.5vl"})
    assert (s.name, s.url, s.model, s.api_key) == ("openai", "http://127.0.0.1:11434/v1", "qwen2.5vl", None)
    s = r("openai", "http://h:1/v1", "m", env={"DATAGRAPH_LMM_URL": "http://other/v1", "DATAGRAPH_API_KEY": FAKE_KEY})
    assert s.url == "http://h:1/v1" and s.api_key == FAKE_KEY  # option beats env
    assert FAKE_KEY not in repr(s) and FAKE_KEY not in str(s)
    assert r("builtin", "http://h:1/v1", None, env={}).name == "builtin"  # explicit builtin wins over a URL
    assert r(None, None, None, env={"DATAGRAPH_LMM": "builtin", "DATAGRAPH_LMM_URL": "http://h/v1"}).name == "builtin"
    # OPENAI_API_KEY is the fallback key for the configured endpoint; DATAGRAPH_API_KEY wins
    assert r(None, "http://h:1/v1", "m", env={"OPENAI_API_KEY": FAKE_KEY}).api_key == FAKE_KEY
    assert (
        r(None, "http://h:1/v1", "m", env={"OPENAI_API_KEY": "other", "DATAGRAPH_API_KEY": FAKE_KEY}).api_key
        == FAKE_KEY
    )
    assert r(None, "https://api.openai.com/v1", "gpt-4o-mini", env={"OPENAI_API_KEY": FAKE_KEY}).api_key == FAKE_KEY
    with pytest.raises(InputError, match="--lmm-url or set DATAGRAPH_LMM_URL"):
        r("openai", None, "m", env={})
    with pytest.raises(InputError, match="--model or set DATAGRAPH_MODEL"):
        r(None, "http://h:1/v1", None, env={})
    with pytest.raises(InputError, match="unknown LMM backend 'claude'"):
        r("claude", None, None, env={})
    with pytest.raises(InputError, match="no scheme"):
        r(None, "localhost:11434", "m", env={})


def test_constructor_validation():
    with pytest.raises(InputError, match="--model"):
        OpenAIBackend("http://127.0.0.1:1/v1", "")
    with pytest.raises(InputError, match="--lmm-timeout"):
        OpenAIBackend("http://127.0.0.1:1/v1", "m", timeout=0)
    with pytest.raises(InputError, match="http:// or https://"):
        OpenAIBackend("ftp://127.0.0.1:1/v1", "m")
