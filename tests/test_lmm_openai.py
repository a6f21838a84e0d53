"""OpenAIBackend against a real HTTP server on 127.0.0.1 (fake_lmm.py) that records what it was sent.

The tests decode what arrived: the question and the geometry summary in the user text, and every
image a PNG of the configured size with points drawn, so a passing test proves the real payload
(the geometry layer's summary, the renderer's views) went over the wire. Scripted failures (500,
429, reset, slow, 401, junk) test retries and error messages.
"""

from __future__ import annotations

import io
import json
import logging
import socket
import traceback
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fake_lmm import FAKE_KEY, FakeLMM, closed_port
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from datagraph_cli.backends.base import Backend, PreparingBackend
from datagraph_cli.backends.openai import OpenAIBackend, backoff_delay, parse_reply
from datagraph_cli.backends.payload import Prepared, image_tokens, make_payload, payload_key
from datagraph_cli.backends.registry import make_backend, resolve_backend_settings
from datagraph_cli.errors import InputError, LMMError
from datagraph_cli.types import NodeSnapshot

SIZE = 96  # small images keep the suite fast; the tests check this exact size arrived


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


def ink(png: bytes) -> tuple[str | None, tuple[int, int], int]:
    """(format, size, pixels not of the background colour) of one image as received."""
    img = Image.open(io.BytesIO(png))
    rgb = np.asarray(img.convert("RGB")).astype(int)
    return img.format, img.size, int((np.abs(rgb - rgb[0, 0]).sum(-1) > 30).sum())


# --------------------------------------------------------------------------------------------------
# The server


@pytest.fixture
def server():
    with FakeLMM() as srv:
        yield srv


def backend(srv: FakeLMM, **kw) -> OpenAIBackend:
    opts = dict(model="test-vlm", timeout=5.0, max_retries=3, image_size=SIZE, backoff_base=0.01, backoff_max=0.2)
    opts.update(kw)
    return OpenAIBackend(srv.url, **opts)


def retry_waits(caplog) -> list[str]:
    """The waits the backend logged before each retry ("0.00" s ...)."""
    return [r.getMessage().rsplit(" in ", 1)[1] for r in caplog.records if "; retry " in r.getMessage()]


# --------------------------------------------------------------------------------------------------
# Happy path


def test_question_summary_and_images_arrive(server):
    with backend(server) as b:
        ans = b.answer(snapshot(), "Is there a table in this room?")
    req = server.requests[0]
    assert req.question == "Is there a table in this room?"
    assert "Area: node 3" in req.text and "Measured geometry of this area:" in req.text
    assert len(req.images) == 2  # top and oblique
    for fmt, size, drawn in map(ink, req.images):
        assert fmt == "PNG" and size == (SIZE, SIZE) and drawn > 20  # real views with points drawn
    assert (ans.answer, ans.found) == ("nothing like that in node 3", False)
    assert ans.backend == "openai" and ans.model == "test-vlm"

    d = ans.details
    assert d["attempts"] == 1 and d["parsed"] == "json"
    assert d["payload_bytes"] == len(req.body)
    assert [i["view"] for i in d["images"]] == ["top", "oblique"]
    assert [i["png_bytes"] for i in d["images"]] == [len(png) for png in req.images]
    assert all(i["width"] == i["height"] == SIZE for i in d["images"])
    assert d["estimated_image_tokens"] == 2 * image_tokens(SIZE, SIZE)
    assert d["estimated_input_tokens"] > d["estimated_image_tokens"]
    assert d["usage"] == {"prompt_tokens": 700, "completion_tokens": 30, "total_tokens": 730}
    assert d["latency_s"] >= 0
    assert req.data["model"] == "test-vlm" and req.data["temperature"] == 0 and req.data["stream"] is False
    assert req.auth is None  # no key configured -> no Authorization header


def test_url_already_ending_in_chat_completions(server):
    with OpenAIBackend(server.url + "/chat/completions/", "m", image_size=SIZE) as b:
        b.answer(snapshot(), "q?")
    assert server.requests[0].path == "/v1/chat/completions"


def test_the_geometry_summary_is_sent(server):
    from datagraph_cli.geometry.measure import measure, summary_text

    with backend(server) as b:
        b.answer(snapshot(), "Where is the table?")
    snap = snapshot()
    m = measure(snap.points, snap.position)
    # The objects are listed with their ids after it: the summary counts them without describing them.
    summary = summary_text(m, describe_objects=False).strip()
    assert summary and summary in server.requests[0].text
    assert "1 object(s) on the floor here (the nearest listed below)." in summary
    assert summary_text(m) not in server.requests[0].text


def test_a_prepared_payload_is_sent_as_it_is(server):
    snap = snapshot()
    with backend(server) as b:
        made = b.prepare(snap)
        marked = Prepared("a summary made elsewhere", [(n, w, h, png + b"marker") for n, w, h, png in made.views])
        b.answer(snap, "door?", marked)
    req = server.requests[0]
    assert req.images == [png for *_, png in marked.views]
    assert "a summary made elsewhere" in req.text
    assert made == make_payload(snap, SIZE)  # prepare is the default payload, nothing else


def test_payload_key_follows_content_and_size_and_refuses_custom_functions():
    url = "http://127.0.0.1:9/v1"
    with OpenAIBackend(url, "m", image_size=SIZE) as b, OpenAIBackend(url, "other", image_size=SIZE) as same:
        key = b.payload_key(snapshot())
        assert key and key == same.payload_key(snapshot())  # the model does not enter
        assert b.payload_key(snapshot(seed=1)) != key
        unhashed = snapshot()
        unhashed.content_hash = ""
        assert b.payload_key(unhashed) is None
    with OpenAIBackend(url, "m", image_size=2 * SIZE) as bigger:
        assert bigger.payload_key(snapshot()) != key
    with OpenAIBackend(url, "m", image_size=SIZE, describe=lambda points, position: "custom") as custom:
        assert custom.payload_key(snapshot()) is None
        assert custom.prepare(snapshot()).summary == "custom"


def test_the_payload_key_changes_with_the_prompt_version():
    """A new prompt may describe the node differently: its payloads are not the old prompt's."""
    url = "http://127.0.0.1:9/v1"
    with OpenAIBackend(url, "m", image_size=SIZE) as b:
        key = b.payload_key(snapshot())
        b.prompt_version = b.prompt_version + "-next"
        assert b.payload_key(snapshot()) != key
    assert payload_key("h", SIZE, "1") != payload_key("h", SIZE, "2")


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


def test_500_then_success_is_retried(server):
    server.script = ["500", "500"]
    with backend(server) as b:
        ans = b.answer(snapshot(), "door?")
    assert ans.details["attempts"] == 3
    assert [r.action for r in server.requests] == ["500", "500", "ok"]
    assert server.requests[0].body == server.requests[2].body  # the same request again


def test_429_then_success_honours_retry_after(server, caplog):
    caplog.set_level(logging.INFO, logger="datagraph_cli.backends.openai")
    server.script = ["429"]
    with backend(server, backoff_base=5.0, backoff_max=5.0) as b:  # exponential wait would be 2.5-5 s
        ans = b.answer(snapshot(), "door?")
    assert ans.details["attempts"] == 2
    assert retry_waits(caplog) == ["0.00 s"]  # Retry-After: 0 was used instead


def test_retry_after_is_capped(server, caplog):
    caplog.set_level(logging.INFO, logger="datagraph_cli.backends.openai")
    server.script = ["429-long"]  # Retry-After: 100
    with backend(server, backoff_max=0.1) as b:
        ans = b.answer(snapshot(), "door?")
    assert ans.details["attempts"] == 2
    assert retry_waits(caplog) == ["0.10 s"]


def test_connection_reset_is_retried(server):
    server.script = ["reset"]
    with backend(server) as b:
        ans = b.answer(snapshot(), "door?")
    assert ans.details["attempts"] == 2 and [r.action for r in server.requests] == ["reset", "ok"]


def test_persistent_500_gives_up_after_max_retries(server):
    server.script = ["500"] * 10
    with backend(server, max_retries=2) as b, pytest.raises(LMMError) as err:
        b.answer(snapshot(), "door?")
    assert len(server.requests) == 3
    port = server.server_address[1]
    assert str(err.value) == (
        f"LMM server 127.0.0.1:{port} still failing after 3 attempts (HTTP 500: upstream overloaded): "
        "the server is failing or overloaded: check its log, lower `concurrency`"
    )


def test_persistent_429_says_rate_limited(server):
    server.script = ["429"] * 10
    with (
        backend(server, max_retries=1) as b,
        pytest.raises(LMMError, match="rate-limiting: lower `concurrency` or wait"),
    ):
        b.answer(snapshot(), "door?")
    assert len(server.requests) == 2


def test_backoff_grows_exponentially_with_equal_jitter():
    for attempt, step in ((1, 1.0), (2, 2.0), (3, 4.0), (4, 6.0), (9, 6.0)):
        delays = [backoff_delay(attempt, None, base=1.0, cap=6.0) for _ in range(200)]
        assert step / 2 <= min(delays) and max(delays) <= step
        assert max(delays) - min(delays) > step / 10  # jitter, not a constant
    assert backoff_delay(1, 0.0, base=1.0, cap=6.0) == 0.0  # the server's Retry-After, capped
    assert backoff_delay(1, 100.0, base=1.0, cap=6.0) == 6.0


# --------------------------------------------------------------------------------------------------
# Errors


def test_timeout_is_clear_and_not_retried(server):
    server.script = ["slow"] * 5
    with backend(server, timeout=0.3) as b, pytest.raises(LMMError) as err:
        b.answer(snapshot(), "door?")
    port = server.server_address[1]
    assert str(err.value) == (
        f"LMM server 127.0.0.1:{port} did not answer within 0.3 s: raise `timeout`, "
        "lower `image_size` or `concurrency`, or use a smaller model"
    )
    assert len(server.requests) == 1


def test_401_names_the_variable_never_the_key(server):
    server.script = ["401"]
    with backend(server, api_key=FAKE_KEY) as b:
        with pytest.raises(LMMError) as err:
            b.answer(snapshot(), "door?")
        assert FAKE_KEY not in repr(b)
    assert server.requests[0].auth == f"Bearer {FAKE_KEY}"  # the key was sent...
    msg = str(err.value)
    assert msg.endswith("refused the request (HTTP 401): check DATAGRAPH_API_KEY (or OPENAI_API_KEY)")
    rendered = "".join(traceback.format_exception(err.value))
    for text in (msg, repr(err.value), rendered):  # ...but never shown
        assert FAKE_KEY not in text
        assert "9f3b2c7e1a" not in text


def test_key_never_in_answer_or_errors(server):
    with backend(server, api_key=FAKE_KEY) as b:
        ans = b.answer(snapshot(), "door?")
        server.script = ["500"] * 10
        with pytest.raises(LMMError) as err:
            b.answer(snapshot(), "door?")
    assert FAKE_KEY not in json.dumps(ans.details) and FAKE_KEY not in repr(ans)
    assert FAKE_KEY not in str(err.value)


def test_server_echo_of_key_is_scrubbed(server):
    # A server (or proxy) that quotes the key in its 5xx error text: the message keeps the text, not the key.
    server.script = ["500-echo"] * 5
    with backend(server, api_key=FAKE_KEY, max_retries=1) as b, pytest.raises(LMMError) as err:
        b.answer(snapshot(), "door?")
    assert "(HTTP 500: upstream rejected ***)" in str(err.value)
    assert FAKE_KEY not in str(err.value)


def test_401_without_key_says_set_it(server):
    server.script = ["401"]
    with backend(server) as b, pytest.raises(LMMError, match="no API key was sent: set DATAGRAPH_API_KEY"):
        b.answer(snapshot(), "door?")


def test_404_points_at_url_and_model(server):
    server.script = ["404"]
    with backend(server, model="nope") as b, pytest.raises(LMMError) as err:
        b.answer(snapshot(), "door?")
    port = server.server_address[1]
    assert str(err.value) == (
        f"LMM server 127.0.0.1:{port} answered HTTP 404 for /v1/chat/completions with model 'nope' - "
        'model "nope" not found, try pulling it first: check the endpoint (`url`, usually ending in /v1) '
        "and the `model` name (e.g. in `ollama list`)"
    )
    assert len(server.requests) == 1


def test_wrong_path_gives_404_message(server):
    with OpenAIBackend(server.url.replace("/v1", "/api"), "m", image_size=SIZE) as b:
        with pytest.raises(LMMError, match=r"404 for /api/chat/completions.*check the endpoint \(`url`"):
            b.answer(snapshot(), "door?")


def test_reply_not_json(server):
    server.script = ["notjson"]
    with backend(server) as b, pytest.raises(LMMError, match=r"not JSON \('<html><body>proxy login required"):
        b.answer(snapshot(), "door?")


def test_reply_without_choices(server):
    server.script = ["nochoices"]
    with (
        backend(server) as b,
        pytest.raises(LMMError, match=r"has no choices: is the endpoint \(`url`\) an OpenAI-compatible"),
    ):
        b.answer(snapshot(), "door?")


def test_connection_refused_on_closed_port(caplog):
    caplog.set_level(logging.INFO, logger="datagraph_cli.backends.openai")
    port = closed_port()
    with OpenAIBackend(f"http://127.0.0.1:{port}/v1", "m", image_size=SIZE, backoff_base=0.01) as b:
        with pytest.raises(LMMError) as err:
            b.answer(snapshot(), "door?")
    assert str(err.value) == (
        f"connection refused by LMM server 127.0.0.1:{port}: is the server running? check the endpoint (`url`)"
    )
    assert retry_waits(caplog) == []  # refused is not retried


def test_dns_failure(monkeypatch):
    # No real lookup leaves the machine: getaddrinfo fails like a resolver would for this name.
    real = socket.getaddrinfo

    def fake(host, *a, **k):
        if host == "lmm.nowhere.invalid":
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        return real(host, *a, **k)

    monkeypatch.setattr(socket, "getaddrinfo", fake)
    with OpenAIBackend("http://lmm.nowhere.invalid:8000/v1", "m", image_size=SIZE) as b:
        with pytest.raises(
            LMMError, match=r"cannot resolve LMM host 'lmm.nowhere.invalid' \(lmm.nowhere.invalid:8000\)"
        ):
            b.answer(snapshot(), "door?")


# --------------------------------------------------------------------------------------------------
# Concurrency


def test_parallel_calls_share_one_backend(server):
    server.delay = 0.5  # each reply is held: calls made at once are on the server at once
    snaps = [snapshot(node_id=i, seed=i) for i in range(6)]
    with backend(server) as b, ThreadPoolExecutor(6) as pool:
        payloads = [b.prepare(s) for s in snaps]
        answers = list(pool.map(lambda i: b.answer(snaps[i], f"question number {i}?", payloads[i]), range(6)))
    assert server.max_in_flight >= 3  # requests overlapped on the server
    for i, a in enumerate(answers):  # no cross-talk between threads
        assert a.answer == f"nothing like that in node {i}"
    assert {r.node: r.question for r in server.requests} == {i: f"question number {i}?" for i in range(6)}


# --------------------------------------------------------------------------------------------------
# Parsing, tokens, the contract, registry, settings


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


def test_both_backends_keep_the_contract():
    from datagraph_cli.backends.builtin import BuiltinBackend

    with OpenAIBackend("http://127.0.0.1:9/v1", "m") as lmm:
        assert isinstance(lmm, Backend) and isinstance(lmm, PreparingBackend)
    analyst = BuiltinBackend()
    assert isinstance(analyst, Backend) and not isinstance(analyst, PreparingBackend)


def test_make_backend_registry(server):
    b = make_backend("openai", url=server.url, model="m", api_key=FAKE_KEY, image_size=SIZE)
    assert isinstance(b, OpenAIBackend) and b.image_size == SIZE
    assert FAKE_KEY not in repr(b)
    b.close()
    with pytest.raises(InputError, match="unknown LMM backend 'gpt': choose one of builtin, openai") as err:
        make_backend("gpt")
    assert err.value.param == "backend"
    with pytest.raises(InputError, match="needs an endpoint: give `url` or set DATAGRAPH_LMM_URL") as err:
        make_backend("openai", model="m")
    assert err.value.param == "url"
    with pytest.raises(InputError, match="needs a `model` name") as err:
        make_backend("openai", url=server.url)
    assert err.value.param == "model"


def test_make_backend_builtin_ignores_the_lmm_settings():
    from datagraph_cli.backends.builtin import BuiltinBackend

    b = make_backend("builtin", url="http://example.invalid/v1", model="llava", api_key=FAKE_KEY, timeout=3)
    assert isinstance(b, BuiltinBackend) and b.name == "builtin"
    assert b.model == "geometric-analyst-1"  # an LMM model name does not rename the analyst
    assert make_backend("builtin", robot_width=0.9).robot_width == 0.9  # its own options do reach it
    ans = b.answer(snapshot(), "Is there a table?")
    assert ans.backend == "builtin" and ans.answer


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
    with pytest.raises(InputError, match="give `url` or set DATAGRAPH_LMM_URL") as err:
        r("openai", None, "m", env={})
    assert err.value.param == "url"
    with pytest.raises(InputError, match="give `model` or set DATAGRAPH_MODEL") as err:
        r(None, "http://h:1/v1", None, env={})
    assert err.value.param == "model"
    with pytest.raises(InputError, match=r"unknown LMM backend 'claude' \(given or DATAGRAPH_LMM\)") as err:
        r("claude", None, None, env={})
    assert err.value.param == "backend"
    with pytest.raises(InputError, match="LMM URL 'localhost:11434' has no scheme: use e.g. http://localhost:11434/v1"):
        r(None, "localhost:11434", "m", env={})


@pytest.mark.parametrize(
    ("args", "kw", "message", "param"),
    [
        (("http://127.0.0.1:1/v1", ""), {}, "the openai backend needs a `model` name", "model"),
        (("http://127.0.0.1:1/v1", "m"), {"timeout": 0}, "`timeout` must be > 0 seconds, got 0", "timeout"),
        (("http://127.0.0.1:1/v1", "m"), {"max_retries": -1}, "`max_retries` must be >= 0, got -1", "max_retries"),
        (("http://127.0.0.1:1/v1", "m"), {"image_size": 8}, "`image_size` must be 16..4096 px, got 8", "image_size"),
        (("http://127.0.0.1:1/v1", "m"), {"image_size": 4097}, "`image_size` must be 16..4096 px", "image_size"),
        (("ftp://127.0.0.1:1/v1", "m"), {}, "the LMM URL must be http:// or https:// with a host", "url"),
    ],
)
def test_constructor_validation_in_library_words(args, kw, message, param):
    with pytest.raises(InputError) as err:
        OpenAIBackend(*args, **kw)
    assert str(err.value).startswith(message) and err.value.param == param
    assert "--" not in str(err.value)  # the CLI puts its option names in


# --------------------------------------------------------------------------------------------------
# Detections: by listed object id, by top-view pixel; checked against the node


def _pixel(prepared: Prepared, x: float, y: float) -> list[float]:
    t = prepared.top
    assert t is not None
    return [
        (x - t["centre"][0]) * t["px_per_m"] + t["width"] / 2,
        t["height"] / 2 - (y - t["centre"][1]) * t["px_per_m"],
    ]


def test_detections_are_placed_by_object_id_and_by_pixel_and_the_rest_dropped(server):
    b = backend(server)
    snap = snapshot()
    prepared = b.prepare(snap)
    (table,) = prepared.objects  # the table top, the node's one object
    detections = [
        {"label": "table", "object": table["id"], "confidence": 0.8, "evidence": "a flat top at 0.75 m"},
        {"label": "chair", "pixel": _pixel(prepared, -1.0, 0.5), "size": [0.5, 0.5, 0.9], "confidence": 7},
        {"label": "ghost", "object": 99},  # not listed
        {"label": "ghost", "pixel": [-5, 3]},  # outside the image
        {"label": "ghost", "pixel": _pixel(prepared, 2.45, 1.95)},  # in the image, 0.64 m from any point
        {"object": table["id"]},  # no label
        {"label": "ghost"},  # neither
    ]
    server.content = json.dumps({"answer": "a table and a chair", "found": True, "detections": detections})
    with b:
        a = b.answer(snap, "what furniture is here?", prepared)
    assert [d.label for d in a.detections] == ["table", "chair"]
    t, c = a.detections
    assert (t.position, t.size, t.confidence, t.evidence) == (
        table["centre"],
        table["size"],
        0.8,
        "a flat top at 0.75 m",
    )
    assert c.position == pytest.approx([-1.0, 0.5, -1.0 + 0.45], abs=0.06) and c.size == [0.5, 0.5, 0.9]
    assert c.confidence is None  # 7 is no confidence
    dropped = a.details["detections_dropped"]
    assert len(dropped) == 5 and "object 99 is not in the node's object list" in dropped[0]
    assert "outside the top view" in dropped[1] and "outside the node" in dropped[2]
    # The model was shown the list it points into and the pixel transform.
    text = server.requests[0].text
    assert f"{table['id']}: (1.01, 0.00) 1.02x0.63x0.76 box-like" in text and "Top view pixel (u, v)" in text


def test_a_plain_reply_has_no_detections(server):
    with backend(server) as b:
        a = b.answer(snapshot(), "any table?")
    assert a.found is False and a.detections == [] and "detections_dropped" not in a.details
