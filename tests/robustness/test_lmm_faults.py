"""LMM faults end to end: one clear line, answers before the fault printed and cached, exit 3, key kept secret.

The CLI runs against a scripted server on 127.0.0.1 (tests/fake_lmm.py) with --concurrency 1 so the
order of requests is the traversal order 0, 1, 2, 3 of the small hall store (4 nodes).
"""

from __future__ import annotations

import json
import socket

from fake_lmm import FAKE_KEY, FakeLMM, closed_port
from robust_helpers import assert_error, run_cli

from datagraph_cli.ask.cache import AnswerCache

Q = "is there a table?"
ENV = {"DATAGRAPH_API_KEY": FAKE_KEY}


def _ask(store, url, *extra, timeout="2", retries="1"):
    return run_cli(
        "query-near",
        store,
        Q,
        "--node",
        "0",
        "--json",
        "--lmm",
        "openai",
        "--lmm-url",
        url,
        "--model",
        "m",
        "--lmm-timeout",
        timeout,
        "--lmm-retries",
        retries,
        "--concurrency",
        "1",
        "--lmm-image-size",
        "64",
        *extra,
        env=ENV,
    )


def _rows(proc):
    return [json.loads(ln) for ln in proc.stdout.splitlines() if ln.strip()]


def _nodes(store):
    return len(json.loads((store / "graph.json").read_text())["nodes"])


def _assert_no_key_anywhere(store, *procs):
    for p in procs:
        assert FAKE_KEY not in p.stdout and FAKE_KEY not in p.stderr
    for f in store.rglob("*"):
        if f.is_file():
            assert FAKE_KEY.encode() not in f.read_bytes(), f"API key written to {f.name}"


def _cached_answers(store) -> int:
    with AnswerCache(store / "cache.sqlite") as cache:
        return len(cache)


def _fault_then_heal(store, script, *words, answered=2, timeout="2", retries="1", requests=None, heal=False):
    """Run with ``script`` (``answered`` 'ok's first) and check the failure; the answers before it must
    be cached: counted in the cache file, or (``heal``) by re-running against a healthy server and
    counting its requests."""
    with FakeLMM() as srv:
        srv.script = ["ok"] * answered + list(script)
        proc = _ask(store, srv.url, timeout=timeout, retries=retries)
        first = list(srv.requests)
    assert_error(proc, 3, *words)
    assert f"{answered} answer(s) printed" in proc.stderr
    rows = _rows(proc)
    assert [r["node"] for r in rows] == list(range(answered))
    assert all(r["found"] is False and r["backend"] == "openai" and not r["cached"] for r in rows)
    if requests is not None:
        assert len(first) == requests, first
    assert all(r.auth == f"Bearer {FAKE_KEY}" for r in first)  # sent only where configured
    if not heal:
        assert _cached_answers(store) == answered
        _assert_no_key_anywhere(store, proc)
        return proc
    with FakeLMM() as healthy:
        again = _ask(store, healthy.url)
        calls = list(healthy.requests)
    assert again.returncode == 0, again.stderr
    rows2 = _rows(again)
    assert len(rows2) == _nodes(store)
    assert [r["cached"] for r in rows2[:answered]] == [True] * answered
    assert len(calls) == _nodes(store) - answered, "answers from before the fault must come from the cache"
    assert {c.node for c in calls}.isdisjoint(range(answered))
    _assert_no_key_anywhere(store, proc, again)
    return proc


def test_server_down_connection_refused(small_copy):
    proc = _ask(small_copy, f"http://127.0.0.1:{closed_port()}/v1")
    assert_error(proc, 3, "connection refused", "is the server running")
    assert proc.stdout == ""
    _assert_no_key_anywhere(small_copy, proc)


def test_server_goes_down_mid_query(small_copy):
    _fault_then_heal(small_copy, ["die"], "connection refused", answered=2, requests=3, heal=True)


def test_dns_failure(small_copy):
    proc = _ask(small_copy, "http://datagraph-robustness.invalid:8080/v1")
    assert_error(proc, 3, "cannot resolve", "datagraph-robustness.invalid")
    assert proc.stdout == ""
    _assert_no_key_anywhere(small_copy, proc)


def test_timeout(small_copy):
    _fault_then_heal(
        small_copy, ["slow"], "did not answer within 0.5 s", "--lmm-timeout", timeout="0.5", requests=3, heal=True
    )


def test_http_401(small_copy):
    _fault_then_heal(small_copy, ["401"], "HTTP 401", "DATAGRAPH_API_KEY", requests=3)


def test_http_429_retried_then_given_up(small_copy):
    _fault_then_heal(
        small_copy, ["429"] * 3, "still failing after 3 attempts", "429", "rate", retries="2", requests=2 + 3, heal=True
    )


def test_http_503_retried_then_given_up(small_copy):
    _fault_then_heal(small_copy, ["503"] * 2, "still failing after 2 attempts", "503", retries="1", requests=2 + 2)


def test_http_500_once_is_retried_and_succeeds(small_copy):
    with FakeLMM() as srv:
        srv.script = ["ok", "500", "ok"]
        proc = _ask(small_copy, srv.url, retries="1")
        n = len(srv.requests)
    assert proc.returncode == 0, proc.stderr
    assert len(_rows(proc)) == _nodes(small_copy)
    assert n == _nodes(small_copy) + 1
    assert "error:" not in proc.stderr


def test_connection_reset_retried_then_given_up(small_copy):
    _fault_then_heal(
        small_copy, ["reset"] * 2, "still failing after 2 attempts", "connection broken", retries="1", requests=2 + 2
    )


def test_reply_not_json(small_copy):
    _fault_then_heal(small_copy, ["notjson"], "not JSON", "proxy login", requests=3)


def test_reply_without_choices(small_copy):
    _fault_then_heal(small_copy, ["nochoices"], "has no choices", requests=3)


def test_query_path_keeps_answers_before_the_fault(small_copy):
    with FakeLMM() as srv:
        srv.script = ["ok", "401"]
        proc = run_cli(
            "query-path",
            small_copy,
            Q,
            "--path",
            "0,1,2",
            "--json",
            "--lmm",
            "openai",
            "--lmm-url",
            srv.url,
            "--model",
            "m",
            "--lmm-retries",
            "0",
            "--concurrency",
            "1",
            "--lmm-image-size",
            "64",
            env=ENV,
        )
    assert_error(proc, 3, "HTTP 401")
    rows = _rows(proc)
    assert [r["node"] for r in rows if "node" in r] == [0]
    assert not [r for r in rows if "route_summary" in r]  # route summaries come with --routes only
    _assert_no_key_anywhere(small_copy, proc)


# ---------------------------------------------------------------------- nothing leaves the machine


def test_no_lmm_settings_means_no_request_even_with_openai_env(small_copy):
    """OPENAI_BASE_URL / OPENAI_API_KEY (the openai SDK's variables) must not turn a query remote."""
    with FakeLMM() as srv:
        proc = run_cli(
            "query-near",
            small_copy,
            Q,
            "--node",
            "0",
            "--json",
            env={"OPENAI_BASE_URL": srv.url, "OPENAI_API_KEY": FAKE_KEY, "DATAGRAPH_MODEL": "m"},
        )
        got = list(srv.requests)
    assert proc.returncode == 0, proc.stderr
    assert got == []
    rows = _rows(proc)
    assert len(rows) == _nodes(small_copy) and all(r["backend"] == "builtin" for r in rows)
    _assert_no_key_anywhere(small_copy, proc)


def test_builtin_backend_opens_no_network_socket(small_copy, monkeypatch):
    from typer.testing import CliRunner

    from datagraph_cli.cli.app import app

    attempts = []
    real_connect = socket.socket.connect

    def guarded(self, address):
        if self.family != socket.AF_UNIX:
            attempts.append(address)
            raise OSError("network access in an offline test")
        return real_connect(self, address)

    def no_dns(*a, **k):
        attempts.append(a)
        raise OSError("DNS in an offline test")

    monkeypatch.setattr(socket.socket, "connect", guarded)
    monkeypatch.setattr(socket.socket, "connect_ex", guarded)
    monkeypatch.setattr(socket, "getaddrinfo", no_dns)
    for var in ("DATAGRAPH_LMM", "DATAGRAPH_LMM_URL", "DATAGRAPH_MODEL", "DATAGRAPH_API_KEY", "OPENAI_API_KEY"):
        monkeypatch.delenv(var, raising=False)
    result = CliRunner().invoke(app, ["query-near", str(small_copy), Q, "--node", "0", "--json"])
    assert result.exit_code == 0, result.output
    assert attempts == []
    rows = [json.loads(ln) for ln in result.stdout.splitlines() if ln.startswith("{")]
    assert len(rows) == _nodes(small_copy)


def test_save_views_keeps_exactly_the_images_sent(small_copy, tmp_path):
    views = tmp_path / "views"
    with FakeLMM() as srv:
        r = _ask(small_copy, srv.url, "--save-views", str(views), "--no-cache")
    assert r.returncode == 0, r.stderr
    sent = {img for req in srv.requests for img in req.images}
    saved = {p.read_bytes() for p in views.glob("*.png")}
    assert len(saved) == 2 * _nodes(small_copy) and saved == sent
