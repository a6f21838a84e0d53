"""The repair of degraded odometry (build.repair), span by span, against the simulator's ground truth.

    .venv/bin/python bench/bench_repair.py --log LOG --before STORE --after STORE

``--before``: a store of LOG built without the repair (main before it); ``--after``: one built with it.
Per degraded span of ``--after`` (``odometry_health.repairs``): whether it was repaired and why, its
kept scans and those that fit, the error of its scans' positions before and after (RMS and max, m),
and the nodes degraded in each store; then the ATE of both whole trajectories. A span's error is taken
after a rigid alignment of the trajectory onto the ground truth over the trusted scans within
``WINDOW_S`` either side of it: the repair places a span against its surroundings, so that is the
frame its error is judged in (a global alignment would mix in the drift of the whole mission).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

WINDOW_S = 5.0


def span_errors(store: Path, log: Path, span_s: tuple[float, float]) -> dict:
    """RMS and max position error (m) of the scans in ``span_s`` (s from the first scan) of ``store``'s
    trajectory.tum, aligned on the scans within WINDOW_S around the span."""
    from datagraph_cli.io.trajectory import align_umeyama, interpolate_poses, read_tum

    gs, gp = read_tum(log.with_name(log.stem + "_gt.tum"))
    stamps, poses = read_tum(store / "trajectory.tum")
    truth = interpolate_poses(gs, gp, stamps)
    t = (stamps - stamps[0]) / 1e9
    a, b = span_s
    inside = (t >= a) & (t <= b)
    around = ((t >= a - WINDOW_S) & (t < a)) | ((t > b) & (t <= b + WINDOW_S))
    R, tr, _ = align_umeyama(poses[around, :3, 3], truth[around, :3, 3])
    err = np.linalg.norm(poses[:, :3, 3] @ R.T + tr - truth[:, :3, 3], axis=1)
    return {"rms": float(np.sqrt(np.mean(err[inside] ** 2))), "max": float(err[inside].max())}


def ate(store: Path, log: Path) -> float:
    from datagraph_cli.io.trajectory import ate_rmse, interpolate_poses, read_tum

    gs, gp = read_tum(log.with_name(log.stem + "_gt.tum"))
    s, p = read_tum(store / "trajectory.tum")
    return ate_rmse(p, interpolate_poses(gs, gp, s))


def degraded_nodes(store: Path) -> list[int]:
    return [n["id"] for n in json.loads((store / "graph.json").read_text())["nodes"] if n["degraded"]]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", type=Path, required=True)
    ap.add_argument("--before", type=Path, required=True)
    ap.add_argument("--after", type=Path, required=True)
    args = ap.parse_args()
    health = json.loads((args.after / "graph.json").read_text())["graph"]["odometry_health"]
    print("| span (s) | repaired | why | scans fit | span error before: RMS / max | after: RMS / max |")
    print("|---|---|---|---|---|---|")
    for r in health["repairs"]:
        span = tuple(r["from_start_s"])
        b, a = span_errors(args.before, args.log, span), span_errors(args.after, args.log, span)
        print(
            f"| {span[0]:.1f}-{span[1]:.1f} | {'yes' if r['repaired'] else 'no'} | {r['why']} | "
            f"{r['fitted']} / {r['scans']} | {b['rms']:.3f} / {b['max']:.3f} m | {a['rms']:.3f} / {a['max']:.3f} m |"
        )
    for name, store in (("before", args.before), ("after", args.after)):
        nodes = degraded_nodes(store)
        print(f"{name}: ATE {ate(store, args.log):.3f} m; degraded nodes {len(nodes)} {nodes}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
