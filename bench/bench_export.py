"""Export: wall time and peak RSS of ``datagraph export`` (whole process) with and without the clouds.

    .venv/bin/python bench/bench_export.py [--runs 3] [--store STORE ...] [--no-synthetic] [--rerun]

Stores measured: each ``--store`` given (a real build, e.g. of a testbed log), and unless
``--no-synthetic`` a synthetic store shaped like the 200-room benchmark store: 260 nodes of 26,000
points (the sample's mean per node) and 9,300 scans (46 a room, the sample's rate), written with the
package's own PLY writer into bench/.cache/. Each run is a fresh process; with and without clouds
alternate, the best of N is kept; the CPU time (user + sys) of that run is printed beside its wall
time, the figure to read on a loaded machine. Targets (issue 30, for the ~260-node store): under 10 s with the
clouds, under 1 s with ``--no-clouds``. Exits 1 when the synthetic store misses one. ``--rerun``
measures ``export --rerun`` (the Rerun recording, .rrd) instead of the MCAP, against the same targets.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CACHE, DATAGRAPH, machine, run_measured, table  # noqa: E402

TARGETS = {"clouds": 10.0, "no-clouds": 1.0}


def synthetic_store(nodes: int = 260, points: int = 26_000, scans: int = 9_300) -> Path:
    """A store of ``nodes`` places 3 m apart along a corridor, each a cloud of ``points`` points, with a
    trajectory of ``scans`` poses at 5 Hz; made once under bench/.cache/."""
    from datagraph_cli.io.ply import write_ply
    from datagraph_cli.io.trajectory import write_tum

    root = CACHE / f"export_n{nodes}_p{points}_s{scans}.datagraph"
    if (root / "graph.json").exists():
        return root
    (root / "nodes").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(30)
    t0_ns, dt_ns = 1_700_000_000 * 10**9, 200_000_000
    stamps = t0_ns + dt_ns * np.arange(scans, dtype=np.int64)
    poses = np.broadcast_to(np.eye(4), (scans, 4, 4)).copy()
    poses[:, 0, 3] = np.linspace(0.0, 3.0 * (nodes - 1), scans)
    per_node = scans // nodes
    records, edges = [], []
    for i in range(nodes):
        centre = np.array([3.0 * i, 0.0, 0.0])
        write_ply(root / "nodes" / f"{i}.ply", centre + rng.uniform([-5, -5, -0.5], [5, 5, 2.5], (points, 3)))
        t = [float(stamps[i * per_node]) / 1e9, float(stamps[(i + 1) * per_node - 1]) / 1e9]
        records.append(
            {"id": i, "position": centre.tolist(), "orientation": [0, 0, 0, 1], "time_range": t, "visits": [t]}
            | {"scans": per_node, "points": points, "ply": f"nodes/{i}.ply", "degraded": False}
        )
        if i:
            edges.append({"source": i - 1, "target": i, "distance_m": 3.0, "kind": "traversed"})
        if i > 1 and i % 7 == 0:
            edges.append({"source": i - 2, "target": i, "distance_m": 6.0, "kind": "proximity"})
    span = [float(stamps[0]) / 1e9, float(stamps[-1]) / 1e9]
    write_tum(root / "trajectory.tum", stamps, poses)
    write_tum(root / "trajectory_odometry.tum", stamps, poses)
    graph = {"graph": {"format_version": 1, "time_span": span}, "nodes": records, "edges": edges}
    (root / "graph.json").write_text(json.dumps(graph))
    return root


def _children_cpu() -> float:
    """CPU seconds (user + sys) of every child waited for so far: a run's own, on a loaded machine too
    (its wall time there is mostly waiting for a core); the wrapper's start is included."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--store", type=Path, action="append", default=[], help="a real store to measure too")
    ap.add_argument("--no-synthetic", action="store_true", help="measure only the --store stores")
    ap.add_argument("--rerun", action="store_true", help="measure `export --rerun` (.rrd) instead of the MCAP")
    args = ap.parse_args()
    stores = [("synthetic", synthetic_store())] if not args.no_synthetic else []
    stores += [(s.name, s) for s in args.store]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, store in stores:
            best: dict[str, dict] = {}
            for r in range(args.runs):
                for variant in ("clouds", "no-clouds") if r % 2 == 0 else ("no-clouds", "clouds"):
                    flags = ["--no-clouds"] if variant == "no-clouds" else []
                    out = (
                        ["--rerun", str(Path(tmp) / f"{variant}.rrd")]
                        if args.rerun
                        else ["-o", f"{tmp}/{variant}.mcap"]
                    )
                    cpu = _children_cpu()
                    m = run_measured([DATAGRAPH, "export", str(store), *out, "--json", *flags])
                    m["cpu_s"] = _children_cpu() - cpu
                    m["json"] = json.loads(m["stdout"].strip().splitlines()[-1])
                    print(f"{name} round {r + 1} {variant}: {m['wall_s']:.2f} s", file=sys.stderr, flush=True)
                    if variant not in best or m["wall_s"] < best[variant]["wall_s"]:
                        best[variant] = m
            info = best["clouds"]["json"]
            scans = sum(1 for line in (store / "trajectory.tum").read_text().splitlines() if line.strip())
            what = f"{name} ({info['nodes']} nodes, {scans} scans){', .rrd' if args.rerun else ''}"
            for variant, m in best.items():
                checked = name == "synthetic"
                ok = m["wall_s"] < TARGETS[variant] if checked else None
                mb = (m["json"]["rerun"] if args.rerun else m["json"])["bytes"] / 1e6
                target = f"< {TARGETS[variant]:g} s"
                rows.append((f"{what}, {variant}: wall, best of {args.runs}", f"{m['wall_s']:.2f} s", target, ok))
                rows.append((f"{what}, {variant}: CPU (user+sys) of that run", f"{m['cpu_s']:.2f} s", "", None))
                rows.append((f"{what}, {variant}: peak RSS / file", f"{m['rss_mib']:.0f} MiB / {mb:.0f} MB", "", None))
    print(f"\nbench_export: {machine()}\n")
    return 0 if table(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
