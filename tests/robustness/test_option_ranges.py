"""Option values out of range, and outputs that cannot be written: one line naming the option, exit 2,
before any work is done and with nothing left behind."""

from __future__ import annotations

import re
import subprocess

import pytest
from robust_helpers import BUILD_OPTS, assert_error, leftovers, run_cli


@pytest.mark.parametrize(
    "flag, value",
    [("--max-range", "inf"), ("--max-range", "nan"), ("--voxel-size", "inf"), ("--node-spacing", "inf")],
)
def test_a_build_option_that_is_not_finite(tmp_path, hall_log, flag, value):
    # --max-range inf aborted KISS-ICP (exit 134) with the temporary folder left; --voxel-size inf built a
    # store of nonsense.
    proc = run_cli("build", hall_log, "-o", tmp_path / "s.datagraph", "-q", flag, value)
    assert assert_error(proc, 2) == f"error: bad build option: {flag}: Input should be a finite number"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "value, line",
    [
        ("nan", "error: --lmm-timeout must be a finite number of seconds, got nan"),
        ("inf", "error: --lmm-timeout must be a finite number of seconds, got inf"),
    ],
)
def test_an_lmm_timeout_that_is_not_finite(small_copy, value, line):
    proc = run_cli(
        "query-near", small_copy, "q?", "--node", "0", "--lmm", "openai", "--lmm-url", "http://127.0.0.1:9/v1",
        "--model", "m", "--lmm-timeout", value,
    )  # fmt: skip
    assert assert_error(proc, 2) == line


@pytest.mark.parametrize(
    "args, line",
    [
        (["--size", "0"], "error: --size must be 256..8192 px for the map, got 0"),
        (["--size", "100000"], "error: --size must be 256..8192 px for the map, got 100000"),
        (["--node", "0", "--size", "8"], "error: --size must be 16..4096 px for a node view, got 8"),
        (["--node", "0", "--size", "100000"], "error: --size must be 16..4096 px for a node view, got 100000"),
    ],
)
def test_a_render_size_out_of_range(tmp_path, small_store, args, line):
    proc = run_cli("render", small_store, "-o", tmp_path / "m.png", *args)
    assert assert_error(proc, 2) == line
    assert list(tmp_path.iterdir()) == []


def test_too_many_routes(small_copy):
    # Finding K routes on a dense graph grows fast with K: --routes 100000 ran for minutes.
    proc = run_cli("query-path", small_copy, "q?", "--from", "0", "--to", "1", "--routes", "21")
    assert assert_error(proc, 2) == "error: --routes is at most 20, got 21"


def test_build_onto_a_path_under_a_file(tmp_path, hall_log):
    (tmp_path / "notes.txt").write_text("mine")
    proc = run_cli("build", hall_log, "-o", tmp_path / "notes.txt" / "s.datagraph", *BUILD_OPTS)
    assert assert_error(proc, 2) == (
        f"error: cannot write {tmp_path / 'notes.txt' / 's.datagraph'}: {tmp_path / 'notes.txt'} is a file, "
        "not a folder; choose another -o"
    )
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_build_into_a_folder_that_cannot_be_written(tmp_path, hall_log):
    # /sys refuses new folders even to root (chmod does not stop root).
    proc = run_cli("build", hall_log, "-o", "/sys/s.datagraph", *BUILD_OPTS)
    line = assert_error(proc, 2)
    want = (
        r"error: cannot write /sys/s\.datagraph: /sys/\.s\.datagraph\.lock: Permission denied; "
        "choose another -o"
    )
    assert re.fullmatch(want, line), line


@pytest.fixture
def full_disk(tmp_path):
    """A 64 KB tmpfs: a real 'no space left on device' (needs the right to mount)."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_build_onto_a_full_disk(full_disk, hall_log):
    proc = run_cli("build", hall_log, "-o", full_disk / "s.datagraph", *BUILD_OPTS)
    assert assert_error(proc, 2) == (
        f"error: cannot write {full_disk / 's.datagraph'}: no space left on the device; free space or choose another -o"
    )
    assert list(full_disk.iterdir()) == [] and leftovers(full_disk) == []


def test_render_onto_a_full_disk(tmp_path, small_store):
    full = tmp_path / "map.png"
    full.symlink_to("/dev/full")  # every write: ENOSPC
    proc = run_cli("render", small_store, "-o", full)
    assert assert_error(proc, 2) == (
        f"error: cannot write {full}: no space left on the device; free space or choose another -o"
    )


def test_render_onto_a_path_under_a_file_or_onto_a_folder(tmp_path, small_store):
    (tmp_path / "notes.txt").write_text("mine")
    proc = run_cli("render", small_store, "-o", tmp_path / "notes.txt" / "m.png")
    assert assert_error(proc, 2) == (
        f"error: cannot write {tmp_path / 'notes.txt' / 'm.png'}: {tmp_path / 'notes.txt'} is a file, not a "
        "folder; choose another -o"
    )
    (tmp_path / "pics.png").mkdir()
    proc = run_cli("render", small_store, "-o", tmp_path / "pics.png")
    assert assert_error(proc, 2) == (
        f"error: -o {tmp_path / 'pics.png'} is a folder; give the PNG file to write, e.g. -o "
        f"{tmp_path / 'pics.png' / 'map.png'}"
    )


@pytest.mark.parametrize("under", [False, True])
def test_save_views_onto_a_file(tmp_path, small_copy, under):
    (tmp_path / "views").write_text("mine")
    views = tmp_path / "views" / "more" if under else tmp_path / "views"
    proc = run_cli("query-near", small_copy, "q?", "--node", "0", "--save-views", views)
    assert assert_error(proc, 2) == (
        f"error: --save-views {views}: {tmp_path / 'views'} is a file, not a folder; give a new or existing folder"
    )
    assert (tmp_path / "views").read_text() == "mine" and proc.stdout == ""
