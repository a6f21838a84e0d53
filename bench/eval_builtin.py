"""Quality baseline: `datagraph eval` with the builtin analyst on three mixed buildings (8, 30, 100 rooms).

    .venv/bin/python bench/eval_builtin.py                 # 8, 30 and 100 rooms
    .venv/bin/python bench/eval_builtin.py --rooms 8 30    # the smaller two
    .venv/bin/python bench/eval_builtin.py --quick         # 8 rooms

Each building is simulated once with ``--layout mixed`` (cached in bench/.cache/), built in a fresh
process, and evaluated in a fresh process with the default question set (an empty answer cache:
every answer is the analyst's). Prints, per building, the figures of the issue's targets beside them
and every topic's scores, then the questions that fell short and why; the whole eval report is kept
as bench/.cache/eval_<rooms>.json. Exits 1 when a target is missed. The same table, filled in with
``--lmm-url URL --model M`` (passed to the eval line), is the comparison a user makes with their own
model.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CACHE, DATAGRAPH, cached_log, log_summary, machine, run_measured, table  # noqa: E402


def _topic(report: dict, name: str) -> dict | None:
    return next((t for t in report["topics"] if t["topic"] == name), None)


def _f(v: float | None, nd: int = 2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def bench_one(rooms: int, seed: int, backend: list[str]) -> tuple[bool, dict]:
    t0 = time.perf_counter()
    log = cached_log("eval", rooms=rooms, seed=seed, layout="mixed")
    sim_s = time.perf_counter() - t0
    info = log_summary(log)
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "eval.datagraph"
        built = run_measured([DATAGRAPH, "build", str(log), "-o", str(store), "-q", "--json"])
        summary = json.loads(built["stdout"].strip().splitlines()[-1])
        ev = run_measured([DATAGRAPH, "eval", str(store), "--json", *backend])
    report = json.loads(ev["stdout"].strip().splitlines()[-1])
    (CACHE / f"eval_{rooms}.json").write_text(json.dumps(report, indent=1) + "\n")

    person = _topic(report, "person lying")
    cylinders = _topic(report, "gas cylinders")
    count_rows = [q["count"] for q in report["questions"] if q["topic"] == "gas cylinders" and q["count"]]
    f1 = person["node"]["f1"] if person else None
    hit = person["near"]["hit_rate"] if person else None
    count_err = max((c["relative_error"] or 0.0 for c in count_rows), default=None) if count_rows else None
    dups = sum(c["duplicates"] for c in count_rows) if count_rows else None
    print(
        f"\n{rooms} rooms (seed {seed}): {info['scans']} scans, {info['path_length_m']:.0f} m driven; "
        f"{summary['nodes']} nodes; alignment residual {report['alignment']['residual_m']:.2f} m"
    )
    print(
        f"simulate {sim_s:.0f} s (0 when cached), build {built['wall_s']:.0f} s, eval {ev['wall_s']:.0f} s "
        f"({report['cost']['calls']} analyst calls, {report['cost']['cache_hits']} cache hits)\n"
    )
    ok = table(
        [
            ("person lying: F1", _f(f1), ">= 0.9", None if f1 is None else f1 >= 0.9),
            ("person lying: stop-on-found hit rate", _f(hit), ">= 0.9", None if hit is None else hit >= 0.9),
            (
                "gas cylinders: count error",
                "no query-all" if count_err is None else f"{count_err:.0%}",
                "<= 10%",
                None if count_err is None else count_err <= 0.1,
            ),
            (
                "gas cylinders: duplicates",
                "no query-all" if dups is None else str(dups),
                "0",
                None if dups is None else dups == 0,
            ),
            ("gas cylinders: found F1 (info)", _f(cylinders["node"]["f1"]) if cylinders else "-", "(info)", None),
            ("all questions: found F1 (info)", _f(report["overall"]["node"]["f1"]), "(info)", None),
            ("all questions: unknown rate (info)", _f(report["overall"]["node"]["unknown_rate"]), "(info)", None),
        ]
    )
    print(f"\n{'topic':<18} {'P':>5} {'R':>5} {'F1':>5} {'unk':>5} {'hit':>5} {'asked':>6} {'path':>5} {'count':>6}")
    for t in report["topics"]:
        n, near, path, cnt = t["node"], t["near"], t["path"], t["count"]
        print(
            f"{t['topic']:<18} {_f(n['precision']):>5} {_f(n['recall']):>5} {_f(n['f1']):>5} "
            f"{_f(n['unknown_rate']):>5} {_f(near['hit_rate']):>5} {_f(near['asked_fraction']):>6} "
            f"{_f(path['accuracy']):>5} {_f(cnt['relative_error']):>6}"
        )
    if report["shortfalls"]:
        print("\nshort of 0.9 or wrong:")
        for s in report["shortfalls"]:
            print(f"  {s['id']}: " + "; ".join(w[:220] for w in s["why"]))
    return ok, report


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, nargs="+", default=[8, 30, 100])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="the 8-room building only")
    ap.add_argument("--lmm-url", help="evaluate a model at this OpenAI-compatible endpoint instead of the analyst")
    ap.add_argument("--model", help="the model's name at --lmm-url")
    args = ap.parse_args()
    backend = ["--lmm-url", args.lmm_url, "--model", args.model or ""] if args.lmm_url else []
    sizes = [8] if args.quick else args.rooms
    print(f"eval_builtin: mixed buildings of {', '.join(map(str, sizes))} rooms; {machine()}")
    results = [bench_one(rooms, args.seed, backend)[0] for rooms in sizes]
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
