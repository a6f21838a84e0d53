"""Memory: peak RSS of ``datagraph build`` on a log 4x longer (same sensor, same building, 4 laps)
against the 1x log.

    .venv/bin/python bench/bench_memory.py [--runs 2]

Each build runs in a fresh process (peak RSS from ``getrusage(RUSAGE_CHILDREN)`` of a one-shot
wrapper); 1x and 4x runs alternate and the lowest peak of each is kept. Exits 1 when 4x/1x > 1.2.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import DATAGRAPH, cached_log, log_summary, machine, run_measured, table  # noqa: E402

TARGET = 1.2


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--rooms", type=int, default=8)
    args = ap.parse_args()
    logs = {
        "1x": cached_log("mem", rooms=args.rooms, seed=7, laps=1),
        "4x": cached_log("mem", rooms=args.rooms, seed=7, laps=4),
    }
    res: dict[str, list[dict]] = {k: [] for k in logs}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.runs):
            for name in ("1x", "4x") if r % 2 == 0 else ("4x", "1x"):
                out = str(Path(tmp) / f"{name}.datagraph")
                m = run_measured([DATAGRAPH, "build", str(logs[name]), "-o", out, "--force", "-q", "--json"])
                m["json"] = json.loads(m["stdout"].strip().splitlines()[-1])
                res[name].append(m)
                print(
                    f"round {r + 1}/{args.runs} {name}: {m['rss_mib']:.0f} MiB, {m['wall_s']:.1f} s",
                    file=sys.stderr,
                    flush=True,
                )
    peak = {k: min(m["rss_mib"] for m in v) for k, v in res.items()}
    info = {k: log_summary(p) for k, p in logs.items()}
    ratio = peak["4x"] / peak["1x"]
    print(f"\nbench_memory: {machine()}\n")
    rows = []
    for k in logs:
        j = res[k][0]["json"]
        rows.append(
            (
                f"{k} log: {info[k]['scans']} scans, {info[k]['path_length_m']:.0f} m, {j['nodes']} nodes",
                f"{peak[k]:.0f} MiB",
                "peak RSS",
                None,
            )
        )
    rows.append(("length 4x / 1x (scans)", f"{info['4x']['scans'] / info['1x']['scans']:.2f}", ">= 4 (info)", None))
    rows.append(("peak RSS 4x / 1x", f"{ratio:.3f}", f"<= {TARGET}", ratio <= TARGET))
    ok = table(rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
