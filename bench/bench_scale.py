"""Scale: the simulator's large building (>= 100 rooms, >= 1 km of driving) built on this machine.

    .venv/bin/python bench/bench_scale.py            # 200 rooms, one lap (~1.1 km, ~9k scans)
    .venv/bin/python bench/bench_scale.py --quick    # 24 rooms: a smoke run, size targets not checked

Generates (once, cached in bench/.cache/) and builds in a fresh process; reports scans/s, nodes,
store size and peak RSS. Exits 1 when the build fails or the log misses the size targets.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import DATAGRAPH, cached_log, log_summary, machine, run_measured, table  # noqa: E402


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 24-room building; size targets not checked")
    ap.add_argument("--rooms", type=int, default=None)
    args = ap.parse_args()
    rooms = args.rooms or (24 if args.quick else 200)
    log = cached_log("scale", rooms=rooms, seed=7)
    info = log_summary(log)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "scale.datagraph"
        m = run_measured([DATAGRAPH, "build", str(log), "-o", str(out), "-q", "--json"])
        summary = json.loads(m["stdout"].strip().splitlines()[-1])
        store_mb = _size(out) / 1e6
    t = summary["timings_s"]
    check = not args.quick
    print(f"\nbench_scale: {log.name}: {info['bytes'] / 1e6:.0f} MB log; {machine()}\n")
    ok = table(
        [
            ("rooms", f"{rooms}", ">= 100", rooms >= 100 if check else None),
            (
                "driven (ground truth)",
                f"{info['path_length_m']:.0f} m",
                ">= 1000 m",
                info["path_length_m"] >= 1000 if check else None,
            ),
            ("driven (odometry)", f"{summary['path_length_m']:.0f} m", "(info)", None),
            (
                "scans registered / read",
                f"{summary['scans_registered']}/{summary['scans_read']}",
                "all",
                summary["scans_registered"] == summary["scans_read"],
            ),
            ("build wall time", f"{m['wall_s']:.0f} s", "builds", True),
            ("scans/s", f"{summary['scans_read'] / m['wall_s']:.1f}", "(info)", None),
            (
                "split decode / register / segment / write",
                f"{t['decode']:.0f} / {t['register']:.0f} / {t['segment']:.0f} / {t['write']:.0f} s",
                "(info)",
                None,
            ),
            ("nodes / edges", f"{summary['nodes']} / {summary['edges']}", "(info)", None),
            ("store size", f"{store_mb:.0f} MB", "(info)", None),
            ("peak RSS", f"{m['rss_mib']:.0f} MiB", "(info; 24 GiB machine)", None),
        ]
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
