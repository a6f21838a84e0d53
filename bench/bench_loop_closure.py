"""Loop closure over a whole mission: one lap against four laps of the same simulated building, or a
matrix of testbed logs.

    .venv/bin/python bench/bench_loop_closure.py [--runs 2] [--rooms 8] [--laps 4]
    .venv/bin/python bench/bench_loop_closure.py --log /work/testbeds/offices_r100_l2.mcap [--log ...]

With ``--log`` (repeated: the testbed matrix, sensors x laps x rooms, each log with the simulator's
``_gt.tum`` and ``_scene.json`` beside it) every log is built once with loop closure and once without,
beside the bare loop (``--runs`` rounds), and one row per log gives: ATE of both trajectories, the
largest correction and whether the solution held (``plausible``), nodes, the closest same-room pair,
rooms entered without a node, lying persons found by the builtin analyst / in the scene, build / bare
loop (both builds) and peak RSS. Targets per log: ATE with loop closure <= the odometry's; no
same-room pair closer than 0.4 x the spacing; every entered room has a node; every lying person
found; build / bare <= 1.15 and --no-loop-closure / bare <= 1.05 on logs of 1,000+ scans. Between a
log and the 1-lap log of the same building in the matrix: nodes <= 1.3x, ATE <= 1.5x, RSS <= 1.2x.

Per log (the building driven once, and ``--laps`` times), interleaved round by round in fresh
processes: the bare loop (bench/_child.py bare: decode + ``KissICP.register_frame``), ``datagraph
build`` (loop closure on, the default) and ``datagraph build --no-loop-closure``. For each build: the
ATE of ``trajectory.tum`` against the simulator's ground truth, nodes, the closest pair of nodes in the
same room or corridor and the visited rooms without a node (each node where the ground truth had its
scan: eval.truth), the loop closures, peak RSS. Wall times are whole processes, best of N. Exits 1 when
a target is missed:

- ATE with loop closure, N laps <= 1.5 x the 1-lap ATE with loop closure;
- nodes, N laps <= 1.3 x the 1-lap count;
- no two nodes of one room or corridor closer than 0.4 x ``--node-spacing``;
- every room the robot entered has a node;
- build with loop closure / bare loop <= 1.15 on the N-lap log;
- peak RSS with loop closure, N laps <= 1.2 x 1 lap.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import BENCH, DATAGRAPH, PY, cached_log, log_summary, machine, run_measured, table  # noqa: E402

ATE_FACTOR, NODE_FACTOR, PAIR_FRACTION, TIME_TARGET, RSS_TARGET = 1.5, 1.3, 0.4, 1.15, 1.2


def _evaluate(store: Path, log: Path) -> dict:
    """ATE, nodes, the closest same-space pair and rooms without a node, against ground truth. Each node
    stands where the ground truth had the scan it is the pose of (``eval.truth``): the odometry frame
    drifts (a degree of yaw over a 200 m corridor moves its far end by metres), and a node's position
    in it against the scene's rooms would put room nodes in the corridor."""
    from datagraph_cli import load_store
    from datagraph_cli.eval.truth import load_truth
    from datagraph_cli.io.trajectory import ate_rmse, interpolate_poses, read_tum

    gs, gp = read_tum(log.with_name(log.stem + "_gt.tum"))
    out = {}
    for name in ("trajectory.tum", "trajectory_odometry.tum"):
        s, p = read_tum(store / name)
        out[name] = ate_rmse(p, interpolate_poses(gs, gp, s))
    truth = load_truth(load_store(store), log.with_name(log.stem + "_scene.json"))
    graph = json.loads((store / "graph.json").read_text())
    lc = graph["graph"].get("loop_closure", {})
    closest = truth.closest_same_space()
    return {
        "ate": out["trajectory.tum"],
        "ate_odometry": out["trajectory_odometry.tum"],
        "nodes": len(truth.node_xyz),
        "closest_same_region": closest[0] if closest else float("inf"),
        "spacing": graph["graph"]["segmentation"]["node_spacing"],
        "rooms_without_node": truth.rooms_without_node(),
        "closures": lc.get("accepted"),
        "degraded_spans": len(graph["graph"].get("odometry_health", {}).get("spans", [])),
    }


def _lying_found(store: Path, log: Path) -> tuple[int, int]:
    """(lying persons the builtin analyst found, within 1.5 m of one; lying persons in the scene). A
    detection is carried into the ground truth by the node that saw it (``eval.truth``), as ``eval`` does."""
    from datagraph_cli import Asking, load_store, query_all
    from datagraph_cli.backends.builtin import BuiltinBackend
    from datagraph_cli.eval.truth import load_truth

    loaded = load_store(store)
    truth = load_truth(loaded, log.with_name(log.stem + "_scene.json"))
    lying = [np.array(o.center[:2]) for o in truth.objects if o.label == "person_lying"]
    asking = Asking(backend=BuiltinBackend(), cache=None, concurrency=2)
    try:
        result = query_all(loaded, "is there a person lying on the floor?", asking)
        found = [truth.to_truth_frame(o.position[:3], o.nodes[0])[:2] for o in result.aggregate.objects]
    finally:
        asking.close()
    hit = sum(any(np.linalg.norm(t - f) <= 1.5 for f in found) for t in lying)
    return hit, len(lying)


def _matrix(logs: list[Path], runs: int) -> int:
    child = str(BENCH / "_child.py")
    rows, meta = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for log in logs:
            params = json.loads(log.with_name(log.stem + "_scene.json").read_text())["parameters"]
            out = Path(tmp) / f"{log.stem}.datagraph"
            cmds = {
                "bare": [PY, child, "bare", str(log), str(out)],
                "lc": [DATAGRAPH, "build", str(log), "-o", str(out), "--force", "-q", "--json"],
                "nolc": [DATAGRAPH, "build", str(log), "-o", str(out), "--force", "-q", "--json", "--no-loop-closure"],
            }
            got: dict[str, list[dict]] = {}
            ev: dict[str, dict] = {}
            for r in range(runs):
                order = list(cmds)
                for name in order[r % 3 :] + order[: r % 3]:
                    m = run_measured(cmds[name])
                    got.setdefault(name, []).append(m)
                    if name != "bare" and name not in ev:
                        ev[name] = _evaluate(out, log)
                        graph = json.loads((out / "graph.json").read_text())["graph"]
                        lc = graph.get("loop_closure", {})
                        ev[name]["largest_m"] = lc.get("largest_correction_m", 0.0)
                        ev[name]["plausible"] = lc.get("plausible", True)
                        ev[name]["lying"] = _lying_found(out, log) if name == "lc" else None
                    line = f"{log.name} round {r + 1}/{runs} {name:<5} {m['wall_s']:7.1f} s"
                    print(line, file=sys.stderr, flush=True)
            best = {k: min(m["wall_s"] for m in v) for k, v in got.items()}
            rss = {k: min(m["rss_mib"] for m in v) for k, v in got.items()}
            meta[log] = (params, ev, best, rss)
    ok = True
    for log, (params, ev, best, rss) in meta.items():
        lc, nolc = ev["lc"], ev["nolc"]
        info = log_summary(log)
        same = ("rooms", "seed", "layout", "columns")
        ones = [m for m in meta.values() if m[0]["laps"] == 1 and all(m[0].get(k) == params.get(k) for k in same)]
        one = ones[0] if ones else None
        lying_hit, lying_all = lc["lying"]
        checks = {
            "ate<=odometry": lc["ate"] <= lc["ate_odometry"],
            "pair>=0.4s": lc["closest_same_region"] >= PAIR_FRACTION * lc["spacing"],
            "rooms": not lc["rooms_without_node"],
            "lying": lying_hit == lying_all,
        }
        if info["scans"] >= 1000:
            checks["build/bare<=1.15"] = best["lc"] / best["bare"] <= TIME_TARGET
            checks["nolc/bare<=1.05"] = best["nolc"] / best["bare"] <= 1.05
        if one is not None and params["laps"] > 1:
            checks["nodes<=1.3x"] = lc["nodes"] <= NODE_FACTOR * one[1]["lc"]["nodes"]
            checks["ate<=1.5x"] = lc["ate"] <= ATE_FACTOR * one[1]["lc"]["ate"]
            checks["rss<=1.2x"] = rss["lc"] / one[3]["lc"] <= RSS_TARGET
        ok &= all(checks.values())
        rows.append(
            (
                f"{log.name} ({info['scans']} scans, {info['path_length_m']:.0f} m, {params['laps']} lap(s))",
                f"ATE {lc['ate']:.3f} (odometry {lc['ate_odometry']:.3f}) m; largest correction "
                f"{lc['largest_m']:.2f} m{'' if lc['plausible'] else ' (closures dropped)'}; nodes {lc['nodes']} "
                f"(no LC {nolc['nodes']}); closest same-room pair {lc['closest_same_region']:.2f} m; rooms without a "
                f"node {len(lc['rooms_without_node'])}; lying found {lying_hit}/{lying_all}; "
                f"closures {lc['closures']}; "
                f"build/bare {best['lc'] / best['bare']:.3f}, no LC {best['nolc'] / best['bare']:.3f}; RSS "
                f"{rss['lc']:.0f} MiB",
                ", ".join(k for k, v in checks.items() if not v) or "all met",
                all(checks.values()),
            )
        )
    print(f"\nbench_loop_closure (matrix): {runs} round(s); {machine()}\n")
    table(rows)
    return 0 if ok else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2, help="rounds (each runs every variant on every log once)")
    ap.add_argument("--rooms", type=int, default=8, help="simulated building size")
    ap.add_argument("--laps", type=int, default=4, help="laps of the long log")
    ap.add_argument("--log", type=Path, action="append", help="a testbed log (repeat: the matrix); see above")
    args = ap.parse_args()
    if args.log:
        return _matrix(args.log, args.runs)
    logs = {
        1: cached_log("lc", rooms=args.rooms, seed=7, laps=1),
        args.laps: cached_log("lc", rooms=args.rooms, seed=7, laps=args.laps),
    }
    child = str(BENCH / "_child.py")
    runs: dict[tuple[int, str], list[dict]] = {}
    evals: dict[tuple[int, str], dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.runs):
            for laps, log in logs.items():
                out = Path(tmp) / f"l{laps}.datagraph"
                cmds = {
                    "bare": [PY, child, "bare", str(log), str(out)],
                    "lc": [DATAGRAPH, "build", str(log), "-o", str(out), "--force", "-q", "--json"],
                    "nolc": [
                        DATAGRAPH,
                        "build",
                        str(log),
                        "-o",
                        str(out),
                        "--force",
                        "-q",
                        "--json",
                        "--no-loop-closure",
                    ],
                }
                order = list(cmds)
                for name in order[r % 3 :] + order[: r % 3]:
                    m = run_measured(cmds[name])
                    runs.setdefault((laps, name), []).append(m)
                    if name != "bare":
                        evals.setdefault((laps, name), _evaluate(out, log))  # the first round's store
                    print(
                        f"round {r + 1}/{args.runs} {laps} lap(s) {name:<5} {m['wall_s']:6.2f} s",
                        file=sys.stderr,
                        flush=True,
                    )

    best = {k: min(m["wall_s"] for m in v) for k, v in runs.items()}
    rss = {k: min(m["rss_mib"] for m in v) for k, v in runs.items()}
    n = args.laps
    one, many = evals[(1, "lc")], evals[(n, "lc")]
    one0, many0 = evals[(1, "nolc")], evals[(n, "nolc")]
    pair_min = PAIR_FRACTION * many["spacing"]
    t_ratio = {k: best[(k, "lc")] / best[(k, "bare")] for k in logs}
    t_ratio0 = {k: best[(k, "nolc")] / best[(k, "bare")] for k in logs}
    rss_ratio = rss[(n, "lc")] / rss[(1, "lc")]
    print(f"\nbench_loop_closure: {args.rooms} rooms; {args.runs} interleaved rounds; {machine()}")
    for laps, log in logs.items():
        info = log_summary(log)
        print(f"  {laps} lap(s): {log.name}: {info['scans']} scans, {info['path_length_m']:.0f} m of ground truth")
    print()
    ok = table(
        [
            (
                f"ATE, loop closure: 1 lap | {n} laps",
                f"{one['ate']:.3f} | {many['ate']:.3f} m",
                f"{n} laps <= {ATE_FACTOR} x 1 lap = {ATE_FACTOR * one['ate']:.3f}",
                many["ate"] <= ATE_FACTOR * one["ate"],
            ),
            (f"ATE, --no-loop-closure: 1 lap | {n} laps", f"{one0['ate']:.3f} | {many0['ate']:.3f} m", "(info)", None),
            (
                f"nodes, loop closure: 1 lap | {n} laps",
                f"{one['nodes']} | {many['nodes']}",
                f"{n} laps <= {NODE_FACTOR} x 1 lap",
                many["nodes"] <= NODE_FACTOR * one["nodes"],
            ),
            (f"nodes, --no-loop-closure: 1 lap | {n} laps", f"{one0['nodes']} | {many0['nodes']}", "(info)", None),
            (
                f"closest pair in one room, loop closure: 1 | {n}",
                f"{one['closest_same_region']:.2f} | {many['closest_same_region']:.2f} m",
                f">= {PAIR_FRACTION} x spacing = {pair_min:.2f}",
                min(one["closest_same_region"], many["closest_same_region"]) >= pair_min,
            ),
            (
                f"closest pair in one room, no LC: 1 | {n}",
                f"{one0['closest_same_region']:.2f} | {many0['closest_same_region']:.2f} m",
                "(info)",
                None,
            ),
            (
                "rooms entered without a node (loop closure)",
                f"{len(one['rooms_without_node'])} | {len(many['rooms_without_node'])}",
                "0",
                not one["rooms_without_node"] and not many["rooms_without_node"],
            ),
            ("loop closures accepted: 1 lap | N laps", f"{one['closures']} | {many['closures']}", "(info)", None),
            (
                "degraded spans reported: 1 lap | N laps",
                f"{one['degraded_spans']} | {many['degraded_spans']}",
                "(info)",
                None,
            ),
            (
                "bare loop, best: 1 lap | N laps",
                f"{best[(1, 'bare')]:.2f} | {best[(n, 'bare')]:.2f} s",
                "baseline",
                None,
            ),
            (
                "build (loop closure), best: 1 lap | N laps",
                f"{best[(1, 'lc')]:.2f} | {best[(n, 'lc')]:.2f} s",
                "",
                None,
            ),
            (
                "build / bare, loop closure: 1 lap | N laps",
                f"{t_ratio[1]:.3f} | {t_ratio[n]:.3f}",
                f"{n} laps <= {TIME_TARGET}",
                t_ratio[n] <= TIME_TARGET,
            ),
            (
                "build / bare, --no-loop-closure: 1 lap | N laps",
                f"{t_ratio0[1]:.3f} | {t_ratio0[n]:.3f}",
                "(info)",
                None,
            ),
            (
                "peak RSS, loop closure: 1 lap | N laps",
                f"{rss[(1, 'lc')]:.0f} | {rss[(n, 'lc')]:.0f} MiB",
                f"N / 1 <= {RSS_TARGET}",
                rss_ratio <= RSS_TARGET,
            ),
            ("  N laps / 1 lap", f"{rss_ratio:.3f}", "", None),
            (
                "peak RSS, --no-loop-closure: 1 lap | N laps",
                f"{rss[(1, 'nolc')]:.0f} | {rss[(n, 'nolc')]:.0f} MiB",
                "(info)",
                None,
            ),
        ]
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
