"""Logs that are not logs: one-line error naming the file and what was expected, exit 2, no store."""

from __future__ import annotations

from pathlib import Path

from robust_helpers import assert_error, leftovers, run_cli

EXPECTED = "expected a ROS 2/ROS 1 .mcap, a ROS 1 .bag or a ROS 2 bag folder"


def _build_refused(tmp_path: Path, log: Path, what: str) -> None:
    """``build`` refuses ``log`` with the one line ``error: <what>: <log> — <what is expected>``."""
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    proc = run_cli("build", log, "-o", out_dir / "s.datagraph", "-q")
    assert assert_error(proc, 2) == f"error: {what}: {log} — {EXPECTED}"
    assert list(out_dir.iterdir()) == [], "no store and no .tmp- folder may be created"
    assert proc.stdout == ""


def _topics_refused(log: Path, what: str) -> None:
    proc = run_cli("topics", log)
    assert assert_error(proc, 2) == f"error: {what}: {log} — {EXPECTED}"
    assert proc.stdout == ""


def test_build_missing_file(tmp_path):
    _build_refused(tmp_path, tmp_path / "nope.mcap", "no such file or folder")


def test_topics_missing_file(tmp_path):
    _topics_refused(tmp_path / "nope.mcap", "no such file or folder")


def test_build_directory_that_is_no_bag(tmp_path):
    d = tmp_path / "notabag"
    d.mkdir()
    (d / "readme.txt").write_text("hello")
    _build_refused(tmp_path, d, "not a ROS 2 bag folder (no metadata.yaml)")


def test_topics_directory_that_is_no_bag(tmp_path):
    d = tmp_path / "notabag"
    d.mkdir()
    _topics_refused(d, "not a ROS 2 bag folder (no metadata.yaml)")


def test_build_text_file_named_mcap(tmp_path):
    f = tmp_path / "notes.mcap"
    f.write_text("this is not a log\n" * 20)
    _build_refused(tmp_path, f, "not an MCAP file (bad magic)")


def test_topics_text_file_named_mcap(tmp_path):
    f = tmp_path / "notes.mcap"
    f.write_text("this is not a log\n" * 20)
    _topics_refused(f, "not an MCAP file (bad magic)")


def test_build_text_file_named_bag(tmp_path):
    f = tmp_path / "notes.bag"
    f.write_text("this is not a log either\n")
    _build_refused(tmp_path, f, "not a ROS 1 bag (bad magic)")


def test_build_empty_file(tmp_path):
    f = tmp_path / "empty.mcap"
    f.write_bytes(b"")
    _build_refused(tmp_path, f, "empty file")


def test_topics_empty_file(tmp_path):
    f = tmp_path / "empty.mcap"
    f.write_bytes(b"")
    _topics_refused(f, "empty file")


def test_build_mcap_magic_only(tmp_path):
    """Eight bytes of magic and nothing else: a recording that died at once."""
    f = tmp_path / "magic.mcap"
    f.write_bytes(b"\x89MCAP0\r\n")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    proc = run_cli("build", f, "-o", out_dir / "s.datagraph", "-q")
    assert assert_error(proc, 2) == "error: no sensor_msgs/PointCloud2 topic in magic.mcap; its topics: none"
    assert list(out_dir.iterdir()) == []


def test_build_into_existing_non_store_folder_is_refused_untouched(tmp_path, hall_log):
    out = tmp_path / "precious"
    out.mkdir()
    (out / "thesis.tex").write_text("do not lose me")
    proc = run_cli("build", hall_log, "-o", out, "--force", "-q")
    assert assert_error(proc, 2) == (
        f"error: {out} is not a datagraph store (it holds 1 other entries: thesis.tex); "
        "refusing to replace it, choose another -o"
    )
    assert (out / "thesis.tex").read_text() == "do not lose me"
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]
    assert leftovers(tmp_path) == []


def test_build_over_existing_store_without_force_keeps_it(tmp_path, hall_log, hall_store):
    import shutil

    out = tmp_path / "s.datagraph"
    shutil.copytree(hall_store, out)
    before = (out / "graph.json").read_bytes()
    proc = run_cli("build", hall_log, "-o", out, "-q")
    assert assert_error(proc, 2) == (
        f"error: {out} already holds a datagraph store; pass --force to replace it or choose another -o"
    )
    assert (out / "graph.json").read_bytes() == before
    assert leftovers(tmp_path) == []
