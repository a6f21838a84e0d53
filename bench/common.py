"""Shared helpers for the benchmarks: cached simulated logs, fresh-subprocess runs, the result table.

Every figure is measured in a fresh child process (same interpreter, same environment), so peak RSS
is that run's alone (``getrusage(RUSAGE_CHILDREN)`` in a one-shot wrapper) and no run warms another.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
CACHE = BENCH / ".cache"
PY = sys.executable
DATAGRAPH = str(Path(PY).with_name("datagraph"))

# Runs the given command as its child and prints that child's peak RSS (KiB) on the last line.
_RSS_WRAPPER = (
    "import resource, subprocess, sys, time\n"
    "t = time.perf_counter(); p = subprocess.run(sys.argv[1:], stdout=subprocess.PIPE, text=True)\n"
    "wall = time.perf_counter() - t; rc = p.returncode; sys.stdout.write(p.stdout)\n"
    "r = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
    "print('\\n__BENCH__ %d %.6f %d %.6f' % (rc, wall, r.ru_maxrss, r.ru_utime + r.ru_stime))\n"
)


def cached_log(name: str, **sim) -> Path:
    """A simulated log under bench/.cache/, generated once with ``simulate_log(**sim)``."""
    from datagraph_cli.sim.simulate import simulate_log

    key = "_".join(f"{k}{v}" for k, v in sorted(sim.items()))
    path = CACHE / f"{name}_{key}.mcap"
    if not path.exists():
        CACHE.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        print(f"generating {path.name} ({sim}) ...", file=sys.stderr, flush=True)
        tmp = path.with_name("tmp_" + path.name)
        res = simulate_log(tmp, **sim, force=True)  # a leftover of an interrupted run
        for suffix in ("_gt.tum", "_scene.json"):
            tmp.with_name(tmp.stem + suffix).replace(path.with_name(path.stem + suffix))
        tmp.replace(path)
        print(
            f"  {res.scans} scans, {res.path_length_m:.0f} m, {res.bytes / 1e6:.0f} MB in "
            f"{time.perf_counter() - t:.0f} s",
            file=sys.stderr,
            flush=True,
        )
    return path


def log_summary(path: Path) -> dict:
    return json.loads(path.with_name(path.stem + "_scene.json").read_text())["summary"]


def run_measured(cmd: list[str]) -> dict:
    """Run ``cmd`` in a fresh process: its wall time (s), CPU time (user + system, s: on a loaded
    machine the figure to compare), peak RSS (MiB), exit code and stdout."""
    out = subprocess.run([PY, "-c", _RSS_WRAPPER, *cmd], stdout=subprocess.PIPE, text=True, check=True).stdout
    body, _, tail = out.rpartition("\n__BENCH__ ")
    rc, wall, rss_kib, cpu = tail.split()
    if int(rc) != 0:
        raise SystemExit(f"benchmark child failed (exit {rc}): {' '.join(cmd)}")
    return {"wall_s": float(wall), "cpu_s": float(cpu), "rss_mib": int(rss_kib) / 1024, "stdout": body}


def machine() -> str:
    import numpy

    try:
        from importlib.metadata import version

        kiss = version("kiss-icp")
    except Exception:  # noqa: BLE001
        kiss = "?"
    blas = os.environ.get("OPENBLAS_CORETYPE")
    return f"{os.cpu_count()} cores, python {platform.python_version()}, kiss-icp {kiss}, numpy {numpy.__version__}" + (
        f", OPENBLAS_CORETYPE={blas}" if blas else ""
    )


def table(rows: list[tuple[str, str, str, bool | None]]) -> bool:
    """Print (figure, measured, target, ok) rows; True when every checked row passed."""
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    w2 = max(len(r[2]) for r in rows)
    print(f"{'figure':<{w0}}  {'measured':>{w1}}  {'target':<{w2}}  result")
    for name, value, target, ok in rows:
        verdict = "" if ok is None else ("ok" if ok else "MISSED")
        print(f"{name:<{w0}}  {value:>{w1}}  {target:<{w2}}  {verdict}")
    return all(ok is not False for _, _, _, ok in rows)
