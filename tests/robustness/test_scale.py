"""Costs linear in nodes + edges: `info`, a query and `render` of a 20k-node store (a star graph, the worst
case for a neighbour list), and render's memory bounded whatever the number of clouds.

Tests never assert wall-clock times. The bounds are CPU seconds (RLIMIT_CPU: the kernel stops the child
past them, however loaded the machine; quadratic code took > 120 s for `info` at 100k nodes and 168 s
for `render` at 20k, linear code takes a tenth of the bounds), peak memory (quadratic render: 9.5 GB
at 20k nodes), a wall-clock timeout only against hangs, and, in process, a count of the clouds held.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import time
import weakref

import pytest
from robust_helpers import CLI, clean_env, star_store

from datagraph_cli.graph.store import load_store
from datagraph_cli.render.map import render_store_map

N = 20_000
CPU_S = 90  # CPU seconds a command may use on a 20k/100k-node store
HANG_S = 900  # wall-clock seconds: only a hang comes near this, on a machine however loaded
PEAK_MB = 2048


def _limits() -> None:  # in the child: its CPU bound, and a machine-safe ceiling on what a runaway takes
    resource.setrlimit(resource.RLIMIT_CPU, (CPU_S, CPU_S))
    resource.setrlimit(resource.RLIMIT_AS, (8 << 30, 8 << 30))


def _run_measured(tmp_path, *args) -> tuple[int, str, str, int]:
    """The CLI as a child: (exit code, stdout, stderr, the child's peak RSS in MB)."""
    out_f, err_f = tmp_path / "stdout", tmp_path / "stderr"
    with open(out_f, "w") as out, open(err_f, "w") as err:
        proc = subprocess.Popen([*CLI, *map(str, args)], stdout=out, stderr=err, env=clean_env(), preexec_fn=_limits)
    deadline = time.monotonic() + HANG_S
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            pytest.fail(f"{args[0]} did not finish in {HANG_S} s")
        time.sleep(0.2)
    proc.returncode = code = os.waitstatus_to_exitcode(status)
    assert code not in (-signal.SIGXCPU, -signal.SIGKILL), f"{args[0]} used more than {CPU_S} CPU seconds"
    return code, out_f.read_text(), err_f.read_text(), usage.ru_maxrss // 1024


@pytest.mark.slow  # writes a 100k-node graph.json
def test_info_and_a_query_of_a_100k_nodestar_store(tmp_path):
    store = star_store(tmp_path / "star.datagraph", 100_000, clouds=50)
    code, out, err, _ = _run_measured(tmp_path, "info", store, "--json")
    assert code == 0, err
    info = json.loads(out)
    assert info["nodes"] == 100_000 and info["edges"] == 99_999 and info["components"] == 1

    # The plan orders all the nodes; 20 are asked (7, the centre 0, then by id), the analyst's time is
    # not the point here.
    args = ("query-near", store, "is there a table?", "--node", "7", "--max-nodes", "20", "--json", "--no-cache")
    code, out, err, _ = _run_measured(tmp_path, *args)
    assert code == 0, err
    assert [json.loads(ln)["node"] for ln in out.splitlines() if ln.strip()] == [7, 0, *range(1, 7), *range(8, 20)]


@pytest.mark.slow  # writes 20k clouds
def test_render_of_a_20k_nodestar_store(tmp_path):
    store = star_store(tmp_path / "star.datagraph", N)
    png = tmp_path / "map.png"
    code, _, err, peak_mb = _run_measured(tmp_path, "render", store, "-o", png)
    assert code == 0, err
    assert png.stat().st_size > 0
    assert peak_mb < PEAK_MB, f"render of {N} nodes peaked at {peak_mb} MB"


def test_render_holds_one_cloud_at_a_time(tmp_path, monkeypatch):
    store = load_store(star_store(tmp_path / "s.datagraph", 300))
    alive: set[int] = set()
    most = 0
    load = store.load_points

    def counted(node_id):
        nonlocal most
        pts, digest = load(node_id)
        alive.add(node_id)
        weakref.finalize(pts, alive.discard, node_id)
        most = max(most, len(alive))
        return pts, digest

    monkeypatch.setattr(store, "load_points", counted)
    render_store_map(store, size=400)
    assert most <= 2, f"{most} clouds were held at once"
