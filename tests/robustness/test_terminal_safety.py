"""Text that did not come from datagraph (answers, server replies, paths, topics) is printed as text:
never read as rich markup, never a raw control sequence on a terminal, never a broken TSV column;
``--json`` keeps it exactly, JSON-escaped."""

from __future__ import annotations

import json
import os
import pty
import select
import subprocess

import pytest
from fake_lmm import FakeLMM
from robust_helpers import CLI, assert_error, clean_env, run_cli

HOSTILE = "[/] [link=http://x]click[/link] \x1b]0;title\x07 \x1b[2J tab\there cr\rthere\nnext \x9b31m [bold]x"
SHOWN = r"[/] [link=http://x]click[/link] \x1b]0;title\x07 \x1b[2J tab here cr there next \x9b31m [bold]x"


def _ask(store, url, *extra):
    return [
        "query-near",
        store,
        "what is here?",
        "--node",
        "0",
        "--max-nodes",
        "2",
        "--lmm",
        "openai",
        "--lmm-url",
        url,
        "--model",
        "m",
        "--concurrency",
        "1",
        *extra,
    ]


@pytest.fixture
def hostile_server():
    with FakeLMM(content=json.dumps({"answer": HOSTILE, "found": False})) as srv:
        yield srv


def _run_on_a_terminal(args, env) -> tuple[int, bytes, str]:
    """The CLI with stdout on a real pseudo-terminal: (exit code, what the terminal received, stderr)."""
    leader, follower = pty.openpty()
    proc = subprocess.Popen([*CLI, *map(str, args)], stdout=follower, stderr=subprocess.PIPE, env=env)
    os.close(follower)
    received = b""
    while True:
        ready, _, _ = select.select([leader], [], [], 120)
        if not ready:
            proc.kill()
            break
        try:
            chunk = os.read(leader, 65536)
        except OSError:  # EIO: the terminal's other end is closed
            break
        if not chunk:
            break
        received += chunk
    os.close(leader)
    stderr = proc.stderr.read().decode() if proc.stderr else ""
    return proc.wait(timeout=60), received, stderr


def test_a_hostile_answer_is_printed_as_text_on_a_terminal(small_copy, hostile_server):
    env = clean_env({"TERM": "xterm-256color", "COLUMNS": "400"})
    env.pop("NO_COLOR")
    code, screen, stderr = _run_on_a_terminal(_ask(small_copy, hostile_server.url), env)
    assert code == 0, stderr
    # rich styles the table with its own SGR codes (ESC [ ... m) and redraws it (cursor moves), but
    # nothing of the answer reaches the terminal as a control: no OSC (title, hyperlink), no clear
    # screen, no bell, no C1 CSI.
    assert b"\x1b]" not in screen and b"\x1b[2J" not in screen and b"\x07" not in screen
    assert "\x9b" not in screen.decode("utf-8", "replace")
    text = screen.decode()
    assert r"\x1b]0;title\x07" in text and r"\x1b[2J" in text and r"\x9b31m" in text
    assert "[link=http://x]click[/link]" in text and "[/]" in text and "[bold]x" in text
    # Cached now: the next run shows the same text (a cached "[/]" once crashed every later run).
    code, screen, stderr = _run_on_a_terminal(_ask(small_copy, hostile_server.url), env)
    assert code == 0, stderr
    assert "[link=http://x]click[/link]" in screen.decode() and b"\x1b]" not in screen


def test_a_hostile_answer_keeps_its_tsv_columns_and_its_exact_json(small_copy, hostile_server):
    tsv = run_cli(*_ask(small_copy, hostile_server.url, "--no-cache"))
    assert tsv.returncode == 0, tsv.stderr
    lines = tsv.stdout.splitlines()
    assert len(lines) == 2  # one line per node: no line break inside an answer
    for line in lines:
        hop, node, dist, found, answer, degraded = line.split("\t")  # no tab inside an answer
        assert (found, answer) == ("no", SHOWN)
    assert "\x1b" not in tsv.stdout and "\r" not in tsv.stdout

    js = run_cli(*_ask(small_copy, hostile_server.url, "--no-cache", "--json"))
    assert js.returncode == 0, js.stderr
    assert "\x1b" not in js.stdout and "\x07" not in js.stdout  # JSON-escaped
    assert [json.loads(line)["answer"] for line in js.stdout.splitlines()] == [HOSTILE, HOSTILE]


@pytest.mark.parametrize(
    "name, shown",
    [
        ("mission[/x]", "mission[/x]"),
        ("[link=http://x]m[/link]", "[link=http://x]m[/link]"),
        ("m\x1b]0;title\x07", r"m\x1b]0;title\x07"),
        ("m\x1b[2J", r"m\x1b[2J"),
    ],
)
def test_a_hostile_path_in_an_error_is_text(tmp_path, name, shown):
    proc = run_cli("info", tmp_path / name)
    assert proc.stderr.startswith(f"error: no store at {tmp_path / shown}; build one with: datagraph build LOG -o ")
    assert_error(proc, 2)
    assert "\x1b" not in proc.stderr and "\x07" not in proc.stderr


def test_a_hostile_topic_in_an_error_is_text(tmp_path, hall_log):
    proc = run_cli("build", hall_log, "--topic", "[/x]\x1b[2J", "-o", tmp_path / "s.datagraph", "-q")
    line = assert_error(proc, 2)
    assert line.startswith(r"error: no topic [/x]\x1b[2J in hall.mcap; PointCloud2 topics: /lidar/points")


def test_bracketed_values_stay_in_messages(small_copy):
    proc = run_cli("query-near", small_copy, "q?", "--near", "nan,nan")
    assert assert_error(proc, 2) == (
        "error: --near: a position needs 2 or 3 finite coordinates (x,y[,z]), got [nan, nan]"
    )
