"""A new user's first hour (issue 26): a closed pipe, a missing output folder, and the like.

Stores are written by hand (robust_helpers.star_store: a real graph.json and real PLY files), so these
run without a KISS-ICP build.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from fake_lmm import FAKE_KEY, FakeLMM
from robust_helpers import CLI, assert_error, clean_env, run_cli, star_store

from datagraph_cli.ask.cache import AnswerCache


@pytest.fixture
def store(tmp_path):
    return star_store(tmp_path / "s.datagraph", 6)


def _into_closed_pipe(*args) -> subprocess.CompletedProcess:
    """The CLI writing into a pipe whose reader has already gone (``| head -1`` that has read its line)."""
    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run(
            [*CLI, *map(str, args)], stdout=w, stderr=subprocess.PIPE, text=True, env=clean_env(), timeout=120
        )
    finally:
        os.close(w)


@pytest.mark.parametrize(
    "args",
    [
        ["info", "{store}"],
        ["info", "{store}", "--json"],
        ["query-near", "{store}", "is there a table?", "--node", "0"],
        ["query-all", "{store}", "how many tables?", "--json"],
    ],
)
def test_a_closed_stdout_ends_the_command_quietly_with_exit_0(store, args):
    proc = _into_closed_pipe(*(a.format(store=store) for a in args))
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "error" not in proc.stderr.lower(), proc.stderr


def test_render_into_a_missing_folder_names_it_and_creates_nothing(store, tmp_path):
    target = tmp_path / "nope" / "deeper" / "map.png"
    proc = run_cli("render", store, "-o", target)
    assert_error(proc, 2, f"the folder {target.parent} does not exist", "-o")
    assert not (tmp_path / "nope").exists()


def test_build_into_a_missing_folder_names_it_and_creates_nothing(tmp_path):
    target = tmp_path / "nope" / "st.datagraph"
    proc = run_cli("build", "sample_logs/building.mcap", "-o", target, cwd=Path(__file__).parents[2])
    assert_error(proc, 2, f"the folder {target.parent} does not exist", "-o")
    assert not (tmp_path / "nope").exists()


def test_save_views_into_a_missing_folder_names_it_and_creates_nothing(store, tmp_path):
    views = tmp_path / "nope" / "views"
    proc = run_cli("query-near", store, "is there a table?", "--node", "0", "--save-views", views)
    assert_error(proc, 2, f"the folder {views.parent} does not exist", "--save-views")
    assert not (tmp_path / "nope").exists()
    proc = run_cli(
        "query-near", store, "is there a table?", "--node", "0", "--max-nodes", "1", "--save-views", tmp_path / "views"
    )
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (tmp_path / "views").iterdir())  # the folder itself is made


def test_save_views_onto_a_full_disk_is_one_line(store, tmp_path):
    views = tmp_path / "views"
    views.mkdir()
    (views / "node00000_top.png").symlink_to("/dev/full")  # every write: ENOSPC
    proc = run_cli("query-near", store, "is there a table?", "--node", "0", "--save-views", views)
    assert_error(proc, 2, "cannot save the view", "no space left on the device", "--save-views")


def _ask_openai(store, url, *extra):
    return run_cli(
        "query-near", store, "is there a table?", "--node", "0", "--json", "--lmm", "openai", "--lmm-url", url,
        "--model", "m", "--lmm-image-size", "64", "--concurrency", "2", *extra,
        env={"DATAGRAPH_API_KEY": FAKE_KEY},
    )  # fmt: skip


def test_stop_on_found_caches_the_call_it_started_ahead(store):
    # Node 0 (the centre of the star) is found at once; node 1, asked beside it, answers 2 s later,
    # after the stop. That call is paid for: it is cached, and no later run asks a node again.
    with FakeLMM() as srv:
        srv.by_node = {0: '{"answer": "a table by the door", "found": true}'}
        srv.delay_by_node = {1: 2.0}
        first = _ask_openai(store, srv.url, "--stop-on-found")
        assert first.returncode == 0, first.stderr
        asked = [r.node for r in srv.requests]
        assert 1 in asked
        with AnswerCache(store / "cache.sqlite") as cache:
            assert len(cache) == len(asked), "a call started ahead of the stop was not cached"
        again = _ask_openai(store, srv.url, "--stop-on-found")
        assert again.returncode == 0, again.stderr
        repeated = [r.node for r in srv.requests[len(asked) :] if r.node in asked]
    assert repeated == [], f"asked again: {repeated} ({again.stderr.strip()})"


def test_ctrl_c_mid_query_says_interrupted_and_marks_the_aggregate(store):
    with FakeLMM() as srv:
        srv.gate = threading.Event()  # every reply held: the query is mid-way when Ctrl-C comes
        proc = subprocess.Popen(
            [*CLI, "query-all", str(store), "how many tables?", "--json", "--lmm", "openai", "--lmm-url", srv.url,
             "--model", "m", "--lmm-image-size", "64", "--concurrency", "1"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env({"DATAGRAPH_API_KEY": FAKE_KEY}),
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 60
            while not srv.requests and time.monotonic() < deadline and proc.poll() is None:
                time.sleep(0.02)
            assert srv.requests, proc.poll() is not None and proc.communicate()
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
        finally:
            srv.gate.set()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 130, err
    assert "stopped: interrupted" in err and "stopped: error" not in err, err
    assert "Traceback" not in err
    agg = [json.loads(ln)["aggregate"] for ln in out.splitlines() if '"aggregate"' in ln]
    assert len(agg) == 1 and agg[0]["stopped"] == "interrupted", out
    assert agg[0]["nodes_asked"] < agg[0]["nodes_total"]


def test_build_of_a_store_says_it_is_a_store(store, tmp_path):
    # was: "not a ROS 2 bag folder (no metadata.yaml)"
    proc = run_cli("build", store, "-o", tmp_path / "again.datagraph")
    assert_error(proc, 2, f"{store} is a datagraph store, not a log: give the log")
    assert not (tmp_path / "again.datagraph").exists()


def test_a_mistyped_command_is_suggested_once_and_h_is_help(store):
    proc = run_cli("querynear")
    assert proc.returncode == 2 and proc.stderr.count("Did you mean") == 1, proc.stderr
    assert "query-near" in proc.stderr
    for args in (["-h"], ["query-near", "-h"], ["cache", "clear", "-h"]):
        proc = run_cli(*args)
        assert proc.returncode == 0 and "Usage: " in proc.stdout and "Options" in proc.stdout, (args, proc.stderr)
    proc = run_cli("query-near", "--help")
    near = proc.stdout[proc.stdout.index("--near") : proc.stdout.index("--order")]
    assert "nearest" in near and "query-all" not in near, near  # it described query-all's --near too


def test_routes_name_their_route_even_when_one_exists_and_the_summary_counts_distinct_nodes(store, tmp_path):
    # A star: from leaf 1 to leaf 2 there is one route (1, 0, 2). Before: "route": null on its rows.
    proc = run_cli("query-path", store, "anything here?", "--from", "1", "--to", "2", "--routes", "3", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["route"] for r in rows if "node" in r] == [0, 0, 0], rows
    assert [r["route_summary"]["route"] for r in rows if "route_summary" in r] == [0]
    # Routes sharing nodes: 1-0-2 and 1-0-... share 1 and 0 (a node is asked once, repeated on the
    # other route). Before: "5/5 nodes asked" for 4 distinct nodes.
    big = star_store(tmp_path / "big.datagraph", 6)
    g = json.loads((big / "graph.json").read_text())
    g["edges"].append({"source": 1, "target": 2, "distance_m": 1.0, "kind": "traversed"})
    (big / "graph.json").write_text(json.dumps(g))
    proc = run_cli("query-path", big, "anything here?", "--from", "1", "--to", "2", "--routes", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    assert "query-path: 3 distinct nodes asked in 5/5 steps along the routes, " in proc.stderr, proc.stderr
