"""Answer quality over a matrix of missions: layouts x sensors x laps x building sizes, the builtin
analyst and the oracle (perfect perception from the scene) side by side.

    .venv/bin/python bench/eval_missions.py                       # the whole matrix (hours on 2 cores)
    .venv/bin/python bench/eval_missions.py --quick               # mixed 8 rooms, vlp16, 1 and 3 laps
    .venv/bin/python bench/eval_missions.py --layouts ward --sensors os32 --laps 3 --rooms 13
    .venv/bin/python bench/eval_missions.py --quick --testbeds /work/testbeds   # share the logs

The matrix: layouts ``offices``, ``mixed``, ``ward``; sensors ``vlp16`` (the sample's VLP-16-like,
smooth chassis) and ``os32`` (Ouster-like 32 x 512 at 10 Hz on a platform vibrating 2 degrees, 0.05
degree azimuth jitter, 1 % dropout); 1 and 3 laps; 8, 30 and 100 rooms. Each log is simulated once
(seed 1) into the testbed folder under a name that gives its parameters (written under a temporary
name, renamed when complete), built in a fresh process with the defaults (loop closure on), and
evaluated in fresh processes with the default question set and no answer cache, once with the
builtin analyst and once with ``--lmm oracle``.

What the rows say: the oracle's figures are what the datagraph itself allows (its places, snapshots,
merging: perfect perception cannot find what no node's snapshot shows, nor count right what the
merge splits); the builtin's, beside them, what the analyst adds or loses. The store's columns (nodes,
alignment residual, loop closures, the largest correction, degraded spans) show where places and loop
closure fail: a 3-lap mission should have about the nodes of its 1-lap twin, and a residual near it.
Prints one Markdown table (the rows for bench/RESULTS.md) and keeps every eval report as JSON beside
the logs.
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CACHE, DATAGRAPH, machine, run_measured  # noqa: E402

SENSORS = {
    "vlp16": {},
    "os32": {
        "sensor": "os-32",
        "columns": 512,
        "vibration_deg": 2.0,
        "azimuth_jitter_deg": 0.05,
        "dropout": 0.01,
    },
}
SENSOR_NAMES = {"vlp16": "vlp16", "os32": "os32x512_vib2_jit0.05_drop0.01"}
LAYOUTS = ("offices", "mixed", "ward")
LAPS = (1, 3)
ROOMS = (8, 30, 100)
QUICK = {"layouts": ["mixed"], "sensors": ["vlp16"], "laps": [1, 3], "rooms": [8]}


def testbed(folder: Path, layout: str, rooms: int, laps: int, sensor: str, seed: int) -> Path:
    """The simulated log of one cell, made once: ``<layout>_r<rooms>_l<laps>_s<seed>_<sensor>.mcap``."""
    from datagraph_cli.sim.simulate import simulate_log

    name = f"{layout}_r{rooms}_l{laps}_s{seed}_{SENSOR_NAMES[sensor]}"
    path = folder / f"{name}.mcap"
    if path.exists():
        return path
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".tmp_{name}.mcap"
    t = time.perf_counter()
    print(f"generating {path.name} ...", file=sys.stderr, flush=True)
    res = simulate_log(tmp, rooms=rooms, laps=laps, seed=seed, layout=layout, force=True, **SENSORS[sensor])
    scene = json.loads(res.scene_path.read_text())
    scene["gt"] = f"{name}_gt.tum"  # the names it will have
    scene["summary"]["log"] = path.name
    res.gt_path.replace(folder / f"{name}_gt.tum")
    (folder / f".tmp_{name}_scene.json.new").write_text(json.dumps(scene, indent=1) + "\n")
    (folder / f".tmp_{name}_scene.json.new").replace(folder / f"{name}_scene.json")
    res.scene_path.unlink()
    tmp.replace(path)  # last: the log's presence says the three files are complete
    print(f"  {res.scans} scans, {res.path_length_m:.0f} m in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    return path


def _f(v: float | None, nd: int = 2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _figures(report: dict) -> dict:
    o = report["overall"]
    person = next((t for t in report["topics"] if t["topic"] == "person lying"), None)
    return {
        "f1": o["node"]["f1"],
        "person_f1": person["node"]["f1"] if person else None,
        "hit": o["near"]["hit_rate"],
        "count_error": o["count"]["count_error"],
        "path": o["path"]["accuracy"],
    }


def _cell(layout: str, sensor: str, laps: int, rooms: int) -> str:
    return f"{layout} / {sensor} / {laps} lap{'s' if laps > 1 else ''} / {rooms} rooms"


def run_cell(folder: Path, layout: str, sensor: str, laps: int, rooms: int, seed: int) -> dict:
    log = testbed(folder, layout, rooms, laps, sensor, seed)
    info = json.loads(log.with_name(log.stem + "_scene.json").read_text())["summary"]
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "m.datagraph"
        built = run_measured([DATAGRAPH, "build", str(log), "-o", str(store), "-q", "--json"])
        summary = json.loads(built["stdout"].strip().splitlines()[-1])
        meta = json.loads((store / "graph.json").read_text())["graph"]
        reports = {}
        for backend in ("builtin", "oracle"):
            cmd = [DATAGRAPH, "eval", str(store), "--json", "--no-cache", "--lmm", backend]
            ev = subprocess.run(cmd, capture_output=True, text=True)
            if ev.returncode != 0:  # e.g. a trajectory loop closure wrecked: no truth to score against
                refusal = (ev.stderr.strip().splitlines() or ["?"])[-1]
                return {"cell": _cell(layout, sensor, laps, rooms), "refused": refusal, "nodes": summary["nodes"]}
            reports[backend] = json.loads(ev.stdout.strip().splitlines()[-1])
            out = folder / f"{log.stem}_eval_{backend}.json"
            out.write_text(json.dumps(reports[backend], indent=1) + "\n")
    lc = meta.get("loop_closure") or {}
    health = meta.get("odometry_health") or {}
    return {
        "cell": _cell(layout, sensor, laps, rooms),
        "scans": info["scans"],
        "path_m": info["path_length_m"],
        "nodes": summary["nodes"],
        "residual_m": reports["oracle"]["alignment"]["residual_m"],
        "closures": summary.get("loop_closures"),
        "largest_m": lc.get("largest_correction_m"),
        "degraded": len(health.get("spans") or []),
        "build_s": built["wall_s"],
        "builtin": _figures(reports["builtin"]),
        "oracle": _figures(reports["oracle"]),
    }


HEADER = (
    "| mission | scans; m | nodes | residual | closures (largest) | degraded spans | "
    "F1 builtin / oracle | person F1 b / o | near hit b / o | count err b / o | path b / o |"
)


def row(r: dict) -> str:
    if "refused" in r:
        return f"| {r['cell']} | | {r['nodes']} | eval refused: {r['refused']} | | | | | | | |"
    b, o = r["builtin"], r["oracle"]
    largest = "" if r["largest_m"] is None else f" ({r['largest_m']:.1f} m)"
    return (
        f"| {r['cell']} | {r['scans']}; {r['path_m']:.0f} | {r['nodes']} | {r['residual_m']:.2f} m | "
        f"{r['closures']}{largest} | {r['degraded']} | {_f(b['f1'])} / {_f(o['f1'])} | "
        f"{_f(b['person_f1'])} / {_f(o['person_f1'])} | {_f(b['hit'])} / {_f(o['hit'])} | "
        f"{_f(b['count_error'])} / {_f(o['count_error'])} | {_f(b['path'])} / {_f(o['path'])} |"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layouts", nargs="+", choices=LAYOUTS, default=list(LAYOUTS))
    ap.add_argument("--sensors", nargs="+", choices=sorted(SENSORS), default=list(SENSORS))
    ap.add_argument("--laps", type=int, nargs="+", default=list(LAPS))
    ap.add_argument("--rooms", type=int, nargs="+", default=list(ROOMS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="mixed, 8 rooms, vlp16, 1 and 3 laps")
    ap.add_argument("--testbeds", type=Path, default=CACHE, help="where the logs are made and kept")
    args = ap.parse_args()
    if args.quick:
        for k, v in QUICK.items():
            setattr(args, k, v)
    cells = list(itertools.product(args.layouts, args.sensors, args.laps, args.rooms))
    print(f"eval_missions: {len(cells)} missions; {machine()}", flush=True)
    rows = []
    for layout, sensor, laps, rooms in cells:
        t = time.perf_counter()
        r = run_cell(args.testbeds, layout, sensor, laps, rooms, args.seed)
        rows.append(r)
        print(f"{r['cell']}: {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
        print(row(r), flush=True)
    print()
    print(HEADER)
    print("|" + "---|" * (HEADER.count("|") - 1))
    for r in rows:
        print(row(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
