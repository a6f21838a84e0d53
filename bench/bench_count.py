"""Counting over a building: query-all's count error and duplicates against the simulator's truth.

    .venv/bin/python bench/bench_count.py                    # 20 and 100 rooms
    .venv/bin/python bench/bench_count.py --rooms 20         # one building
    .venv/bin/python bench/bench_count.py --layout mixed     # objects where places meet (a simulator
                                                             # with `--layout`; the offices one has none)
    .venv/bin/python bench/bench_count.py --log a.mcap       # a simulated log of your own (its
                                                             # _gt.tum and _scene.json beside it)

For each building (simulated and built once, cached in bench/.cache/) and each question ("how many gas
cylinders?", "how many people lying on the floor?"), query-all is run with two backends:

* ``builtin``: the geometric analyst, which reports only the objects its node owns;
* ``fake-lmm``: the tests' fake chat-completions server (tests/fake_lmm.py) pointing, from every node
  whose top view shows it, at each true object by its listed id or its pixel, as a model that sees
  its neighbours' objects too: the stress test of the merge.

Printed beside the truth: the detections before merging, the merged count, the count error, the
duplicates (merged objects beyond the first near one true object), the objects near no true object,
the true objects missed, and the median position error. Positions are compared in the ground truth's
frame: the store's trajectory near each point is aligned to the simulator's (rotation and translation,
least squares over the poses within 6 m; odometry drifts over a building) and a merged object is near
a true one within ``--match`` metres.

Targets (exit 1 when missed): count error 0 and no duplicates, for both backends.
"""

from __future__ import annotations

import argparse
import inspect
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from datagraph_cli.io.trajectory import align_umeyama, read_tum

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from common import DATAGRAPH, cached_log, log_summary, machine, table  # noqa: E402
from fake_lmm import FakeLMM  # noqa: E402

QUESTIONS = {"how many gas cylinders?": "gas_cylinder", "how many people lying on the floor?": "person_lying"}


def _store(log: Path) -> tuple[Path, float | None]:
    """The log's store under bench/.cache/, built once (and the build's seconds when built now)."""
    store = log.with_suffix(".datagraph")
    if (store / "graph.json").is_file():
        return store, None
    t = time.perf_counter()
    subprocess.run([DATAGRAPH, "build", str(log), "-o", str(store), "-q", "--force"], check=True)
    return store, time.perf_counter() - t


LOCAL_M = 6.0  # m: the trajectory within this of a point aligns it (odometry drifts over a building)


class Frames:
    """The store's odometry frame and the ground truth's, related by the trajectories: each estimated
    pose paired with the ground-truth pose nearest in time (the store stamps a pose at its scan's
    last point, the truth at the header stamp). A point is carried across by the alignment of the
    trajectory within ``LOCAL_M`` of it, so the odometry's drift over a long building does not count
    as a position error; ``rms`` is the residual of one alignment of the whole trajectory."""

    def __init__(self, store: Path, gt: Path) -> None:
        te, est = read_tum(store / "trajectory.tum")
        tg, g = read_tum(gt)
        self.est = est[:, :3, 3]
        k = np.clip(np.searchsorted(tg, te), 1, len(tg) - 1)
        k -= (te - tg[k - 1]) < (tg[k] - te)
        self.gt = g[k, :3, 3]
        r, t, _ = align_umeyama(self.est, self.gt)
        self.rms = float(np.sqrt(np.mean(np.sum((self.est @ r.T + t - self.gt) ** 2, axis=1))))

    def _local(self, near: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = np.hypot(*(near[:, :2] - p[:2]).T)
        idx = np.flatnonzero(d <= LOCAL_M)
        if len(idx) < 20:
            idx = np.argsort(d)[:20]
        r, t, _ = align_umeyama(self.est[idx], self.gt[idx])
        return r, t

    def to_truth(self, p) -> np.ndarray:
        p = np.asarray(p, float)
        r, t = self._local(self.est, p)
        return r @ p + t

    def to_odometry(self, q) -> np.ndarray:
        q = np.asarray(q, float)
        r, t = self._local(self.gt, q)
        return r.T @ (q - t)


def score(objects: list, truth: list[np.ndarray], frames: Frames, match: float) -> dict:
    """Duplicates, objects near no truth, truths missed and position errors (in the ground truth's
    frame, horizontal), by eval's counting rule (``eval.score.match_objects``: one to one, least
    total distance, within ``match``; an object left over near a true one is a duplicate, farther
    from all of them a stray)."""
    from datagraph_cli.eval.score import match_objects

    pos = np.array([frames.to_truth(o.position)[:2] for o in objects]).reshape(-1, 2)
    m = match_objects(pos, np.array([q[:2] for q in truth]).reshape(-1, 2), match)
    errors = [d for _, _, d in m.pairs]
    return {
        "duplicates": m.duplicates,
        "stray": m.unmatched,
        "missed": len(truth) - len(m.pairs),
        "median_error_m": statistics.median(errors) if errors else None,
    }


def payload_figures(store) -> str:
    """The openai requests of every node (with the object list): estimated input tokens and body size."""
    from datagraph_cli.backends.openai import OpenAIBackend

    tokens, sizes = [], []
    with OpenAIBackend("http://127.0.0.1:9/v1", "m") as backend:
        for n in sorted(store.nodes):
            messages, facts = backend.build_messages(store.snapshot(n), "how many gas cylinders?")
            tokens.append(facts["estimated_input_tokens"])
            sizes.append(len(json.dumps({"messages": messages}).encode()))
    return (
        f"requests: est. input tokens mean {statistics.mean(tokens):.0f}, max {max(tokens)} (target <= 1000); "
        f"body mean {statistics.mean(sizes) / 1e3:.0f} KB, max {max(sizes) / 1e3:.0f} KB (target <= 300 KB)"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, nargs="+", default=[20, 100])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--layout", default=None, help="the simulator's --layout, where it has one")
    ap.add_argument("--log", type=Path, nargs="+", help="simulated logs to use instead of --rooms (built once)")
    ap.add_argument("--match", type=float, default=0.5, help="metres within which an object is a true one")
    ap.add_argument("--backends", nargs="+", default=["builtin", "fake-lmm"], choices=["builtin", "fake-lmm"])
    args = ap.parse_args()

    from datagraph_cli import Asking, load_store, make_backend, query_all
    from datagraph_cli.sim.simulate import simulate_log

    sim: dict = {}
    if args.layout is not None:
        if "layout" not in inspect.signature(simulate_log).parameters:
            print("this simulator has no layouts: run without --layout", file=sys.stderr)
            return 2
        sim["layout"] = args.layout
    rows, ok = [], True
    print(f"\nbench_count: {machine()}\n")
    logs = args.log or [cached_log("count", rooms=rooms, seed=args.seed, **sim) for rooms in args.rooms]
    for log in logs:
        rooms = json.loads(log.with_name(log.stem + "_scene.json").read_text())["parameters"]["rooms"]
        store_path, built_s = _store(log)
        store = load_store(store_path)
        scene = json.loads(log.with_name(log.stem + "_scene.json").read_text())
        frames = Frames(store_path, log.with_name(log.stem + "_gt.tum"))
        info = log_summary(log)
        print(
            f"{rooms} rooms: {len(store.nodes)} nodes, {info['path_length_m']:.0f} m driven, "
            f"trajectory aligned to the ground truth with {frames.rms:.2f} m rms (positions: aligned locally)"
            + (f", built in {built_s:.0f} s" if built_s else " (store cached)"),
            flush=True,
        )
        print("  " + payload_figures(store), flush=True)
        for question, label in QUESTIONS.items():
            truth = [np.asarray(o["center"], float) for o in scene["objects"] if o["label"] == label]
            for name in args.backends:
                t0 = time.perf_counter()
                if name == "builtin":
                    res = query_all(store, question, Asking(make_backend("builtin"), concurrency=2))
                else:
                    with FakeLMM() as srv:
                        # The truth in the odometry frame: where a model would see it in the views.
                        inv = [frames.to_odometry(q) for q in truth]
                        srv.targets = [(label.replace("_", " "), float(q[0]), float(q[1])) for q in inv]
                        backend = make_backend("openai", url=srv.url, model="fake", max_retries=0)
                        try:
                            res = query_all(store, question, Asking(backend, concurrency=4))
                        finally:
                            backend.close()
                secs = time.perf_counter() - t0
                agg = res.aggregate
                raw = sum(len(a.detections) for a in res.answers if a.found is True)
                s = score(agg.objects, truth, frames, args.match)
                err = agg.count - len(truth)
                good = err == 0 and s["duplicates"] == 0
                ok &= good
                med = "-" if s["median_error_m"] is None else f"{s['median_error_m']:.2f}"
                rows.append(
                    (
                        f"{rooms} rooms, {label}, {name}",
                        f"truth {len(truth)}  raw {raw}  merged {agg.count_text}  error {err:+d}  "
                        f"dup {s['duplicates']}  stray {s['stray']}  missed {s['missed']}  pos {med} m  "
                        f"unknown {len(agg.unknown_nodes)}  {secs:.0f} s",
                        "error 0, dup 0",
                        good,
                    )
                )
                print("  " + rows[-1][0] + ": " + rows[-1][1], flush=True)
    print()
    table(rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
