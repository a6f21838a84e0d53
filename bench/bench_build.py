"""Build overhead: ``datagraph build`` against a bare decode + ``KissICP.register_frame`` loop.

    .venv/bin/python bench/bench_build.py [--runs 5] [--rooms 8] [--columns 150] [--rate 5]
    .venv/bin/python bench/bench_build.py --runs 5 --rooms 6 --columns 900 --rate 10   # VLP-16-like density
    .venv/bin/python bench/bench_build.py --runs 3 --rooms 6 --columns 4000 --rate 10  # 32-beam density
    .venv/bin/python bench/bench_build.py --runs 3 --log my_testbed.mcap  # 1,000+ dense scans

Runs, interleaved round by round in fresh processes (order rotated each round): the bare loop
(bench/_child.py bare; it reads the log in line, no helper thread), the CLI ``datagraph build -q --json``
(default: no helper threads), and the library build with the reader + segment threads
(``BuildConfig(overlap=True)``). Wall times are whole processes (interpreter start, imports, work); the
table gives best-of-N and the median per-round ratio, and the CLI's own split. Exits 1 when the
best-of-N ratio misses its target: 1.15 for the build with loop closure (issue 17), 1.05 for the
single-pass build (``--no-loop-closure``). Beside the wall times it gives the CPU times (user + system of
each whole process), which a machine loaded by other work disturbs far less; ``--log`` measures a
testbed log of your own (the issue's targets are set for logs of 1,000+ dense scans).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import BENCH, DATAGRAPH, PY, cached_log, log_summary, machine, run_measured, table  # noqa: E402

TARGET = 1.15  # the build with loop closure and its second pass over the keyframes
TARGET_NO_LOOP_CLOSURE = 1.05  # the single-pass build


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="rounds (each runs every variant once)")
    ap.add_argument("--rooms", type=int, default=8, help="simulated building size")
    ap.add_argument(
        "--columns",
        type=int,
        default=150,
        help="lidar firings per revolution (150: the sample log; 900: VLP-16-like density)",
    )
    ap.add_argument("--rate", type=float, default=5.0, help="lidar revolutions per second")
    ap.add_argument(
        "--no-loop-closure",
        action="store_true",
        help="build without loop closure (the single-pass build the 1.05 target was set for; "
        "bench_loop_closure.py holds the build with loop closure to 1.15)",
    )
    ap.add_argument(
        "--log",
        type=Path,
        help="measure this log (a simulated one with its _scene.json beside it) instead of generating one",
    )
    args = ap.parse_args()
    target = TARGET_NO_LOOP_CLOSURE if args.no_loop_closure else TARGET
    if args.log:
        log = args.log.resolve()
    else:
        sim = {"rooms": args.rooms, "seed": 7}
        if args.columns != 150 or args.rate != 5.0:  # the default keeps the cached name of the sample-density log
            sim.update(columns=args.columns, rate_hz=args.rate)
        log = cached_log("build", **sim)
    info = log_summary(log)
    child = str(BENCH / "_child.py")
    runs: dict[str, list[dict]] = {"bare": [], "build": [], "threads": []}
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "b.datagraph")
        cmds = {
            "bare": [PY, child, "bare", str(log), out],
            "build": [DATAGRAPH, "build", str(log), "-o", out, "--force", "-q", "--json"]
            + (["--no-loop-closure"] if args.no_loop_closure else []),
            "threads": [PY, child, "build-threads-nolc" if args.no_loop_closure else "build-threads", str(log), out],
        }
        order = list(cmds)
        for r in range(args.runs):
            for name in order[r % 3 :] + order[: r % 3]:
                m = run_measured(cmds[name])
                m["json"] = json.loads(m["stdout"].strip().splitlines()[-1])
                runs[name].append(m)
                print(f"round {r + 1}/{args.runs} {name:<6} {m['wall_s']:6.2f} s", file=sys.stderr, flush=True)

    best = {k: min(m["wall_s"] for m in v) for k, v in runs.items()}
    best_cpu = {k: min(m["cpu_s"] for m in v) for k, v in runs.items()}
    cpu_ratio = best_cpu["build"] / best_cpu["bare"]
    med_ratio = statistics.median(b["wall_s"] / a["wall_s"] for a, b in zip(runs["bare"], runs["build"]))
    med_thr = statistics.median(b["wall_s"] / a["wall_s"] for a, b in zip(runs["bare"], runs["threads"]))
    ratio, ratio_thr = best["build"] / best["bare"], best["threads"] / best["bare"]
    fastest = min(runs["build"], key=lambda m: m["wall_s"])
    split = fastest["json"]["timings_s"]
    thr = min(runs["threads"], key=lambda m: m["wall_s"])["json"]["timings"]
    bare_fast = min(runs["bare"], key=lambda m: m["wall_s"])["json"]
    in_ratio = split["total"] / bare_fast["work_s"]

    print(
        f"\nbench_build: {log.name}: {info['scans']} scans, {info['path_length_m']:.0f} m, "
        f"{info['bytes'] / 1e6:.1f} MB; {args.runs} interleaved rounds; {machine()}\n"
    )
    ok = table(
        [
            ("bare loop (decode + register_frame), best", f"{best['bare']:.2f} s", "baseline", None),
            ("datagraph build (CLI), best", f"{best['build']:.2f} s", "", None),
            ("build / bare, best-of-N", f"{ratio:.3f}", f"<= {target}", ratio <= target),
            ("build / bare, median of rounds", f"{med_ratio:.3f}", f"<= {target} (info)", None),
            (
                "CPU (user + sys), bare / build, best",
                f"{best_cpu['bare']:.2f} / {best_cpu['build']:.2f} s",
                "",
                None,
            ),
            ("build / bare CPU, best-of-N", f"{cpu_ratio:.3f}", f"<= {target} (info)", None),
            ("build / bare, in-process work only", f"{in_ratio:.3f}", "(info)", None),
            ("split of fastest CLI build: decode", f"{split['decode']:.2f} s", "", None),
            ("  register (KISS-ICP)", f"{split['register']:.2f} s", "", None),
            ("  segment", f"{split['segment']:.2f} s", "", None),
            ("  write (graph.json, trajectories)", f"{split['write']:.2f} s", "", None),
            ("  total (in process)", f"{split['total']:.2f} s", "", None),
            ("build with reader+segment threads, best", f"{best['threads']:.2f} s", "(info)", None),
            (
                "threads / bare, best-of-N (median)",
                f"{ratio_thr:.3f} ({med_thr:.3f})",
                "(info: < 1 = below bare)",
                None,
            ),
            (
                "  its split: decode / register / segment / wait",
                f"{thr['decode']:.2f} / {thr['register']:.2f} / {thr['segment']:.2f} / {thr['wait']:.2f} s",
                "(thread wall times)",
                None,
            ),
            (
                "bare split: decode / register",
                f"{bare_fast['timings']['decode']:.2f} / {bare_fast['timings']['register']:.2f} s",
                "",
                None,
            ),
        ]
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
