"""Writers of one store: two builds at once, an interrupt between the renames of --force, --force beside
a user's files. None may lose a store or a file it did not write."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest
from robust_helpers import BUILD_OPTS, CLI, assert_error, clean_env, leftovers, run_cli

from datagraph_cli.errors import StoreError
from datagraph_cli.graph import writer as writer_mod
from datagraph_cli.graph.store import load_store
from datagraph_cli.graph.writer import StoreWriter
from datagraph_cli.io.ply import write_ply


def _tiny_graph() -> dict:
    return {
        "directed": False,
        "multigraph": False,
        "graph": {"format_version": 1},
        "nodes": [
            {
                "id": 0,
                "position": [0, 0, 0],
                "orientation": [0, 0, 0, 1],
                "time_range": [0, 1],
                "scans": 1,
                "points": 3,
                "ply": "nodes/0.ply",
            }
        ],
        "edges": [],
    }


def _wait_for(pred, proc, limit_s=60.0):
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.01)
    return False


def test_a_second_build_of_the_same_target_is_refused_while_the_first_runs(tmp_path, hall_log):
    out = tmp_path / "st.datagraph"
    first = subprocess.Popen(
        [*CLI, "build", str(hall_log), "-o", str(out), *BUILD_OPTS, "--no-loop-closure"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=clean_env(),
    )
    try:
        # Held still once its temporary store exists (it holds the lock by then), so the second build
        # runs while the first is surely mid-way.
        assert _wait_for(lambda: any(".tmp-" in p.name for p in tmp_path.iterdir()), first)
        first.send_signal(signal.SIGSTOP)
        second = run_cli("build", hall_log, "-o", out, *BUILD_OPTS)
        first.send_signal(signal.SIGCONT)
        _, stderr = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    line = assert_error(second, 2, "another datagraph build is writing", str(out), f"pid {first.pid}")
    assert "-o" in line
    assert first.returncode == 0, stderr
    assert load_store(out).nodes and leftovers(tmp_path) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["st.datagraph"], "the lock file is removed"


def test_a_store_written_by_another_program_during_the_build_is_not_replaced(tmp_path):
    target = tmp_path / "x.datagraph"
    with StoreWriter(target) as w:
        write_ply(w.nodes_dir / "0.ply", np.eye(3))
        # Another program (one that takes no lock) puts a store there meanwhile.
        (target / "nodes").mkdir(parents=True)
        write_ply(target / "nodes" / "0.ply", np.eye(3))
        (target / "graph.json").write_text(json.dumps(_tiny_graph()))
        with pytest.raises(StoreError, match="was changed by another program while this build ran"):
            w.commit(_tiny_graph())
    assert load_store(target).meta.get("store_id") is None  # the other program's store, untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.datagraph"]


def test_a_failure_between_the_two_renames_of_force_puts_the_old_store_back(tmp_path, hall_store, monkeypatch):
    target = tmp_path / "st.datagraph"
    shutil.copytree(hall_store, target)
    old_id = load_store(target).store_id
    real_replace = os.replace
    calls = []

    def interrupted_second(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:  # the new store into place
            raise KeyboardInterrupt
        real_replace(src, dst)

    with pytest.raises(KeyboardInterrupt):
        with StoreWriter(target, force=True) as w:
            write_ply(w.nodes_dir / "0.ply", np.eye(3))
            monkeypatch.setattr(writer_mod.os, "replace", interrupted_second)
            w.commit(_tiny_graph())
    monkeypatch.undo()
    assert load_store(target).store_id == old_id
    assert sorted(p.name for p in tmp_path.iterdir()) == ["st.datagraph"]


def test_the_sweep_puts_back_an_old_store_its_build_left_and_never_deletes_it(tmp_path, hall_store, hall_log):
    # A build killed between the renames of --force: the old store sits in .st.old-PID, no store in place.
    dead = 2**22 + 4321  # above the default pid_max: no such process
    old = tmp_path / f".st.datagraph.old-{dead}"
    shutil.copytree(hall_store, old)
    (tmp_path / f".st.datagraph.tmp-{dead}" / "nodes").mkdir(parents=True)
    old_id = load_store(old).store_id
    out = tmp_path / "st.datagraph"
    proc = run_cli("build", hall_log, "-o", out, *BUILD_OPTS)
    # The old store is back, so a build without --force is refused rather than replacing it.
    assert_error(proc, 2, "already holds a datagraph store", "--force")
    assert load_store(out).store_id == old_id
    assert leftovers(tmp_path) == []


def test_force_refuses_a_folder_of_user_files_beside_a_minimal_graph(tmp_path, hall_log):
    out = tmp_path / "st"
    (out / "photos").mkdir(parents=True)
    (out / "photos" / "dog.jpg").write_bytes(b"\xff\xd8 not really")
    (out / "graph.json").write_text('{"graph":{},"nodes":[],"edges":[]}')
    proc = run_cli("build", hall_log, "-o", out, *BUILD_OPTS, "--force")
    assert_error(proc, 2, "not part of a datagraph store", "photos", "--force")
    assert (out / "photos" / "dog.jpg").read_bytes() == b"\xff\xd8 not really"
    assert leftovers(tmp_path) == []


def test_force_keeps_a_file_the_user_saved_inside_a_store(tmp_path, hall_store, hall_log):
    out = tmp_path / "st.datagraph"
    shutil.copytree(hall_store, out)
    proc = run_cli("render", out, "-o", out / "map.png")
    assert proc.returncode == 0, proc.stderr
    (out / "nodes" / "notes.txt").write_text("checked by Ana")
    proc = run_cli("build", hall_log, "-o", out, *BUILD_OPTS, "--force")
    line = assert_error(proc, 2, "not part of a datagraph store", "map.png", "nodes/notes.txt")
    assert "2 file(s)" in line
    assert (out / "map.png").is_file() and (out / "nodes" / "notes.txt").is_file()
    # A store with only its own files (and its answer cache) is replaced as before.
    (out / "map.png").unlink()
    (out / "nodes" / "notes.txt").unlink()
    (out / "cache.sqlite").write_bytes(b"")
    proc = run_cli("build", hall_log, "-o", out, *BUILD_OPTS, "--force")
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["st.datagraph"]
