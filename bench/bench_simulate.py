"""How long `datagraph simulate` takes to make the docs' big testbed: 100 rooms, 2 laps (~1 km).

    .venv/bin/python bench/bench_simulate.py                  # the whole log (6869 scans)
    .venv/bin/python bench/bench_simulate.py --max-scans 1000 # the first 1000 scans
    .venv/bin/python bench/bench_simulate.py --sensor os-32 --columns 512 --layout ward --rooms 13 --laps 3

Runs the command in a fresh process and prints its wall time and CPU time (user + system: on a
loaded machine the CPU time is the figure to compare; the wall time is what a user waits on a quiet
one). Target: the 100-room, 2-lap log in under 120 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import DATAGRAPH, machine, table  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=100)
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--layout", default="offices")
    ap.add_argument("--sensor", default="vlp16")
    ap.add_argument("--columns", type=int)
    ap.add_argument("--max-scans", type=int)
    args = ap.parse_args()
    extra = ["--layout", args.layout, "--sensor", args.sensor]
    extra += ["--columns", str(args.columns)] if args.columns else []
    extra += ["--max-scans", str(args.max_scans)] if args.max_scans else []
    print(f"bench_simulate: {args.rooms} rooms, {args.laps} laps, {' '.join(extra)}; {machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [DATAGRAPH, "simulate", f"{tmp}/b.mcap", "--rooms", str(args.rooms), "--laps", str(args.laps), "-q"]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        out = subprocess.run([*cmd, *extra], capture_output=True, text=True, check=True).stdout
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    res = json.loads(out)
    print(f"{res['scans']} scans, {res['points']} points, {res['path_length_m']:.0f} m, {res['bytes'] / 1e6:.0f} MB\n")
    whole = args.max_scans is None and (args.rooms, args.laps, args.layout, args.sensor) == (100, 2, "offices", "vlp16")
    ok = table(
        [
            ("wall time", f"{wall:.1f} s", "< 120 s" if whole else "(info)", (wall < 120) if whole else None),
            ("CPU time (user + system)", f"{cpu:.1f} s", "(info)", None),
            ("CPU per scan", f"{1000 * cpu / res['scans']:.1f} ms", "(info)", None),
        ]
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
