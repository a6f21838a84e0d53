"""What a script reading the CLI's stdout can rely on: data lines only when stdout is not a terminal,
route summaries exactly when --routes is given, the store and the start in every JSON answer; and the
CLI's own surface (--version, --help without value placeholders on flags, swapped arguments)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from fake_lmm import FakeLMM

CLI = [sys.executable, "-m", "datagraph_cli"]
QUESTION = "is the way blocked?"


def run(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=300)


def _store_id(store) -> str:
    return json.loads((store / "graph.json").read_text())["graph"]["store_id"]


@pytest.mark.slow
def test_a_piped_path_query_prints_data_lines_only(sample_store_copy):
    # --routes 2 drew a box-drawn routes table on stdout between the TSV lines.
    r = run("query-path", sample_store_copy, QUESTION, "--from", "0", "--to", "7", "--routes", "2")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    answers = [ln.split("\t") for ln in lines if not ln.startswith("route_summary\t")]
    summaries = [ln.split("\t") for ln in lines if ln.startswith("route_summary\t")]
    assert all(len(f) == 7 and f[6] == "no" for f in answers) and len(answers) == 13
    assert [s[:2] for s in summaries] == [["route_summary", "0"], ["route_summary", "1"]]
    assert all(len(s) == 7 and s[-1] in ("found", "not found", "unknown") for s in summaries)
    assert lines[-2:] == ["\t".join(s) for s in summaries]  # after the answers
    assert not any(c in r.stdout for c in "─│┏┃╭")


@pytest.mark.slow
def test_route_summaries_come_exactly_with_routes(sample_store_copy):
    base = ["query-path", sample_store_copy, QUESTION, "--from", "0", "--to", "7"]
    for extra in ([], ["--json"]):
        r = run(*base, *extra)
        assert r.returncode == 0, r.stderr
        assert "route_summary" not in r.stdout, extra
    r = run(*base, "--routes", "1", "--json")
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    assert [row["route_summary"]["route"] for row in rows if "route_summary" in row] == [0]


@pytest.mark.slow
def test_route_summaries_after_stop_on_found(sample_store_copy):
    # With --stop-on-found the query ends at the first yes; every route still gets its summary.
    with FakeLMM(content=json.dumps({"answer": "yes, a pallet", "found": True})) as srv:
        r = run(
            "query-path", sample_store_copy, QUESTION, "--from", "0", "--to", "7", "--routes", "2",
            "--stop-on-found", "--json", "--lmm", "openai", "--lmm-url", srv.url, "--model", "m",
            "--concurrency", "1",
        )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    summaries = [row["route_summary"] for row in rows if "route_summary" in row]
    assert [(s["route"], s["verdict"], s["found_at"]) for s in summaries] == [(0, "found", [0]), (1, "unknown", [])]


def test_every_json_answer_names_its_store_and_start(sample_store_copy):
    r = run("query-near", sample_store_copy, QUESTION, "--node", "2", "--max-nodes", "3", "--json")
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(rows) == 3
    assert all(row["store_id"] == _store_id(sample_store_copy) and row["start"] == {"node": 2} for row in rows)
    assert r.stderr.startswith("query-near from node 2: 3/3 nodes asked, ")


def test_near_says_where_it_starts_and_warns_when_far(sample_store_copy):
    # --near at the sample's node 0 starts there; --near 1000,1000 starts 1.4 km away, which a user must
    # be told.
    graph = json.loads((sample_store_copy / "graph.json").read_text())
    x, y = (round(v, 2) for v in next(n for n in graph["nodes"] if n["id"] == 0)["position"][:2])
    r = run("query-near", sample_store_copy, QUESTION, "--near", f"{x},{y}", "--max-nodes", "1", "--json")
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout)
    assert row["start"]["node"] == 0 and row["start"]["distance_m"] < 0.01
    assert r.stderr.startswith(f"query-near from node 0 (0.0 m from --near {x},{y}): 1/1 nodes asked, ")
    far = run("query-near", sample_store_copy, QUESTION, "--near", "1000,1000", "--max-nodes", "1", "--json")
    assert far.returncode == 0, far.stderr
    start = json.loads(far.stdout)["start"]
    assert start["node"] == 7 and 1400 < start["distance_m"] < 1410
    warning, summary = far.stderr.splitlines()
    assert warning == (
        f"warning: the nearest node to --near 1000,1000 is node 7, {start['distance_m']:.1f} m away (nodes are "
        "about 3 m apart): the point is outside the mapped area; check its coordinates (odometry frame, m; "
        "`datagraph info` gives the node extent)"
    )
    assert summary.startswith(f"query-near from node 7 ({start['distance_m']:.1f} m from --near 1000,1000): ")


def test_render_refuses_answers_of_another_store(sample_store_copy, tmp_path):
    r = run("query-near", sample_store_copy, QUESTION, "--node", "0", "--max-nodes", "2", "--json")
    answers = tmp_path / "answers.jsonl"
    answers.write_text(r.stdout)
    other = json.loads(r.stdout.splitlines()[0])
    other["store_id"] = "f" * 32
    (tmp_path / "other.jsonl").write_text(json.dumps(other) + "\n")
    bad = run("render", sample_store_copy, "-o", tmp_path / "m.png", "--answers", tmp_path / "other.jsonl")
    assert (bad.returncode, bad.stdout) == (2, "")
    assert bad.stderr == (
        f"error: --answers: {tmp_path / 'other.jsonl'} line 1 is an answer about store {'f' * 32}, not this "
        f"store ({_store_id(sample_store_copy)}): draw it on the store it was asked of\n"
    )
    (tmp_path / "numbers.jsonl").write_text("1\n2\n3\n")
    bad = run("render", sample_store_copy, "-o", tmp_path / "m.png", "--answers", tmp_path / "numbers.jsonl")
    assert bad.returncode == 2 and "line 1 is not a query answer" in bad.stderr
    assert not (tmp_path / "m.png").exists()
    good = run("render", sample_store_copy, "-o", tmp_path / "m.png", "--answers", answers)
    assert good.returncode == 0, good.stderr


def test_swapped_arguments_are_said_to_be_swapped(sample_store_copy):
    r = run("query-near", "is there a person?", sample_store_copy, "--node", "0")
    assert (r.returncode, r.stdout) == (2, "")
    assert r.stderr == (
        f"error: no store at is there a person?, but the question {sample_store_copy} is a store: the arguments "
        f"are swapped; the store comes first: datagraph query-near {sample_store_copy} 'is there a person?' ...\n"
    )


def test_the_advice_to_build_quotes_the_path(tmp_path):
    missing = tmp_path / "my mission"
    r = run("info", missing)
    assert r.stderr == f"error: no store at {missing}; build one with: datagraph build LOG -o '{missing}'\n"
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("x")
    r = run("info", tmp_path / "busy")
    assert r.stderr == (
        f"error: {tmp_path / 'busy'} is not a datagraph store: graph.json is missing; build one with: datagraph "
        "build LOG -o NEW.datagraph (a new folder: this one holds files)\n"
    )


def test_version():
    from datagraph_cli import __version__

    r = run("--version")
    assert (r.returncode, r.stdout, r.stderr) == (0, f"datagraph {__version__}\n", "")


@pytest.mark.parametrize("command", [[], ["info"], ["query-near"], ["build"], ["cache", "clear"]])
def test_help_shows_no_value_placeholder_on_flags(command):
    r = run(*command, "--help")
    assert r.returncode == 0, r.stderr
    assert "<bool>" not in r.stdout
    flag_rows = [ln for ln in r.stdout.splitlines() if "--help" in ln or "--json " in ln]
    assert flag_rows


def test_a_folder_of_several_logs_lists_them(tmp_path):
    # A folder without metadata.yaml builds its one .mcap; with several logs, which one is meant is asked.
    for name in ("b.mcap", "a.mcap", "c.bag"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "notes.txt").write_text("x")
    r = run("topics", tmp_path)
    assert (r.returncode, r.stdout) == (2, "")
    assert r.stderr == (
        f"error: {tmp_path} is not a ROS 2 bag folder (no metadata.yaml) and holds 3 logs: a.mcap, b.mcap, "
        "c.bag; give one of them\n"
    )


def test_cache_clear_says_what_it_removed(sample_store_copy):
    # Answers and prepared payloads both go; the line counts each.
    asked = run("query-near", sample_store_copy, QUESTION, "--node", "0", "--max-nodes", "2")
    assert asked.returncode == 0, asked.stderr
    prepared = run("prepare", sample_store_copy, "--workers", "1", "-q", "--lmm-image-size", "64")
    assert prepared.returncode == 0, prepared.stderr
    r = run("cache", "clear", sample_store_copy)
    assert (r.returncode, r.stdout) == (0, "")
    assert r.stderr == "removed 2 cached answer(s) and 8 prepared payload(s)\n"
    again = run("cache", "clear", sample_store_copy)
    assert again.stderr == "removed 0 cached answer(s) and 0 prepared payload(s)\n"
