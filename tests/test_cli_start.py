"""What a `datagraph` process does around any command: what it loads to start, how it ends."""

from __future__ import annotations

import json
import subprocess
import sys

CLI = [sys.executable, "-m", "datagraph_cli"]
COMMANDS = ["build", "topics", "info", "simulate", "query-near", "query-path", "query-all", "prepare", "cache"]
COMMANDS += ["render"]
QUESTION = "is there a person lying on the floor?"


def run(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=300)


def test_without_arguments_it_lists_the_commands():
    r = run()
    assert r.returncode == 2, r.stderr  # click's exit code for a missing command
    listed = [c for c in COMMANDS if f" {c} " in r.stdout]
    assert listed == COMMANDS and r.stderr == ""


def test_starting_loads_none_of_the_library():
    # `datagraph --help` and a typo are answered before the log readers, KISS-ICP, numpy or the HTTP
    # client are imported: each command imports what it uses.
    probe = (
        "import sys, datagraph_cli.cli.app; "
        "heavy = ('numpy', 'networkx', 'kiss_icp', 'open3d', 'httpx', 'PIL', 'pydantic', 'mcap', 'rosbags'); "
        "print(' '.join(m for m in heavy if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=True)
    assert r.stdout == "\n"


def test_an_expected_error_is_one_line_and_its_exit_code(tmp_path):
    r = run("info", tmp_path / "none.datagraph")
    assert (r.returncode, r.stdout) == (2, "")
    assert r.stderr == (
        f"error: no store at {tmp_path / 'none.datagraph'}; build one with: datagraph build LOG -o "
        f"{tmp_path / 'none.datagraph'}\n"
    )


def test_a_query_leaves_its_cache_closed(sample_store_copy):
    # The cache is closed on the way out: its write-ahead log is checkpointed into cache.sqlite (no
    # -wal file left beside the store) and the next query finds every answer there.
    first = run("query-near", sample_store_copy, QUESTION, "--node", "0", "--json")
    assert first.returncode == 0, first.stderr
    names = sorted(p.name for p in sample_store_copy.iterdir())
    assert "cache.sqlite" in names and "cache.sqlite-wal" not in names, names
    again = run("query-near", sample_store_copy, QUESTION, "--node", "0", "--json")
    asked, cached = (
        [json.loads(line) for line in first.stdout.splitlines()],
        [json.loads(line) for line in again.stdout.splitlines()],
    )
    assert [(r["node"], r["found"], r["answer"]) for r in cached] == [
        (r["node"], r["found"], r["answer"]) for r in asked
    ]
    assert [r["cached"] for r in asked] == [False] * len(asked) and [r["cached"] for r in cached] == [True] * len(asked)
    assert f", 0 LMM calls, {len(asked)} cache hits, " in again.stderr


def test_a_closed_stdout_ends_a_query_quietly(sample_store_copy):
    # `datagraph query-near ... | head -1`: once the reader is gone, the query stops with exit code 0
    # (as `cat` does), without a traceback or a complaint about flushing stdout, and still closes its cache.
    proc = subprocess.Popen(
        [*CLI, "query-near", str(sample_store_copy), QUESTION, "--node", "0", "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    proc.stdout.close()  # before the first answer is written
    stderr = proc.stderr.read()
    assert proc.wait(timeout=300) == 0
    assert stderr == ""
    assert "cache.sqlite-wal" not in [p.name for p in sample_store_copy.iterdir()]
