"""Detections pointed at in a photograph: how near the lidar points of that pixel put them to the object.

    .venv/bin/python bench/bench_pixel_placement.py STORE SCENE [--label gas_cylinder --label person_lying ...]

For a store built from a ``simulate --camera`` log (its CameraInfo and /tf_static read), every node is
asked through the openai backend of a local "vision" fake (``tests/fake_lmm.py``) that looks only at
the photographs: where one shows a label's colour (``sim.camera.LABEL_COLOURS``) it answers found and
points at the middle pixel of that colour in the photograph that shows most of it. The figures: how
many detections were placed by the lidar points (not left at the node's position), and how far each
lies from the nearest box of an object of that colour in the ground truth (0 inside it; a person lying
and one standing share their red), against how far its node is. A detection is carried into the ground
truth's frame by its node's own transform (``eval.truth``), as eval scores detections: odometry drift
is not counted as a placement error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from fake_lmm import FakeLMM  # noqa: E402

from datagraph_cli.ask.queries import Asking, query_all  # noqa: E402
from datagraph_cli.backends.openai import OpenAIBackend  # noqa: E402
from datagraph_cli.eval.truth import load_truth  # noqa: E402
from datagraph_cli.graph.store import load_store  # noqa: E402
from datagraph_cli.sim.camera import LABEL_COLOURS  # noqa: E402


def box_distance(objects: list, p) -> float:
    """From ``p`` (ground-truth frame) to the nearest of the objects' boxes (``TruthObject``), m."""
    out = []
    for o in objects:
        d = np.asarray(p, dtype=float) - np.asarray(o.center)
        c, s = np.cos(o.yaw), np.sin(o.yaw)  # into the box's own axes
        d = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
        out.append(float(np.linalg.norm(np.maximum(np.abs(d) - np.asarray(o.size) / 2, 0.0))))
    return min(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", type=Path)
    ap.add_argument("scene", type=Path)
    ap.add_argument("--label", action="append", default=None, help="scene labels (default: gas cylinders, people)")
    args = ap.parse_args()
    labels = args.label or ["gas_cylinder", "person_lying"]  # a person standing is as red: asked once
    store = load_store(args.store)
    truth = load_truth(store, args.scene)
    rows = []
    for key in labels:
        objects = [o for o in truth.objects if LABEL_COLOURS.get(o.label) == LABEL_COLOURS[key]]
        if not any(o.label == key for o in objects):
            continue
        with FakeLMM() as srv:
            srv.vision, srv.vision_tolerance, srv.vision_point = (key, LABEL_COLOURS[key]), 40, True
            backend = OpenAIBackend(srv.url, "vision-fake", max_retries=0)
            asking = Asking(backend=backend, cache=None, concurrency=2)
            try:
                res = query_all(store, f"is there a {key.replace('_', ' ')}?", asking)
            finally:
                asking.close()
                backend.close()
        for r in res.answers:
            for d in r.detections:
                at = truth.to_truth_frame(d.position, r.node)
                rows.append(
                    {
                        "label": key,
                        "node": r.node,
                        "placed_by": d.placed_by,
                        "miss_m": round(box_distance(objects, at), 3),
                        "node_miss_m": round(box_distance(objects, truth.node_xyz[r.node]), 3),
                        "placement": d.placement,
                    }
                )
    for row in rows:
        print(json.dumps(row))
    lidar = [r for r in rows if r["placed_by"] == "lidar"]
    misses = np.array([r["miss_m"] for r in lidar]) if lidar else np.zeros(0)
    node = np.array([r["node_miss_m"] for r in rows]) if rows else np.zeros(0)
    summary = {
        "detections": len(rows),
        "placed_by_lidar": len(lidar),
        "on_the_box": int((misses == 0).sum()),
        "median_miss_m": float(np.median(misses)) if len(misses) else None,
        "max_miss_m": float(misses.max()) if len(misses) else None,
        "median_node_miss_m": float(np.median(node)) if len(node) else None,
    }
    print(json.dumps({"summary": summary}))


if __name__ == "__main__":
    main()
