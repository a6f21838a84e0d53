"""Ctrl-C during `datagraph build`: the partial temporary store is removed, nothing appears, exit 130."""

from __future__ import annotations

import signal
import subprocess
import time

import pytest
from logwriters import write_ros2_mcap
from robust_helpers import BUILD_OPTS, CLI, TOPIC, clean_env, drive


@pytest.fixture(scope="module")
def long_log(tmp_path_factory):
    return write_ros2_mcap(tmp_path_factory.mktemp("long") / "long.mcap", TOPIC, drive(200, step=0.3))


def _wait_for(pred, proc, limit_s=60.0):
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


def _mid_way(folder):
    """The temporary store exists and holds data: a node cloud, or (with loop closure, which cuts the
    places after the whole log is registered) the keyframe spool."""
    tmps = [p for p in folder.iterdir() if p.name.startswith(".long.datagraph.tmp-")]
    if not tmps:
        return False
    spool = tmps[0] / "keyframes.spool"
    return any((tmps[0] / "nodes").glob("*.ply")) or (spool.exists() and spool.stat().st_size > 0)


def _registering(folder) -> bool:
    """Mid-way and still registering: the spool has data, no node cloud is written yet (with loop
    closure they come after the whole log), so the build has printed nothing but its progress."""
    tmps = [p for p in folder.iterdir() if p.name.startswith(".long.datagraph.tmp-")]
    return _mid_way(folder) and not any((tmps[0] / "nodes").glob("*.ply"))


def _interrupt_while_registering(proc, folder, sig) -> None:
    """Send ``sig`` to the build while it registers, the state checked with the build stopped: under
    load the test may be descheduled between its check and its signal, and the build must not run on
    past registration (printing the warnings that come after it) in between."""
    assert _wait_for(lambda: _mid_way(folder), proc), "the build ended before it was mid-way; use a longer log"
    proc.send_signal(signal.SIGSTOP)
    try:
        assert _registering(folder), "the build was past registration when stopped; use a longer log"
        proc.send_signal(sig)  # pending until the build runs again
    finally:
        proc.send_signal(signal.SIGCONT)


def test_sigint_mid_build_removes_the_partial_store(tmp_path, long_log):
    out = tmp_path / "long.datagraph"
    opts = [o for o in BUILD_OPTS if o != "-q"]  # with the progress bar: it must stop cleanly, once
    proc = subprocess.Popen(
        [*CLI, "build", str(long_log), "-o", str(out), *opts],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=clean_env(),
    )
    try:
        _interrupt_while_registering(proc, tmp_path, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    *progress, last = stderr.splitlines()
    assert last == "interrupted: the partial store was removed, nothing written"
    assert len(progress) <= 1 and all(line.startswith("registering ") for line in progress), stderr  # the bar
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "the .tmp- folder must be removed"
    assert stdout == ""


@pytest.mark.slow  # a KISS-ICP build of the long log
def test_sigterm_mid_build_is_handled_as_ctrl_c(tmp_path, long_log):
    # `kill PID` (a job scheduler, a timeout, systemd): the partial store is removed as for Ctrl-C and
    # the exit code is the shell's for SIGTERM, 143.
    out = tmp_path / "long.datagraph"
    proc = subprocess.Popen(
        [*CLI, "build", str(long_log), "-o", str(out), *BUILD_OPTS],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=clean_env(),
    )
    try:
        _interrupt_while_registering(proc, tmp_path, signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, stderr
    assert stderr == "interrupted: the partial store was removed, nothing written\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "no store and no .tmp- folder may be left"
    assert stdout == ""
