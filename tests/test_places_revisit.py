"""A revisit is one node: coming back to a place adds to its cloud, and what the first visit saw stays.

The sample drive goes east along the corridor and comes back west, so several places are left (their
clouds flushed to their PLY while the robot is elsewhere) and entered again. The reference for what a
node held after its first visit is a build of the same scans up to the first return: every point of
that node there must still be in the full build's node.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from logwriters import write_ros2_mcap
from scipy.spatial import cKDTree

from datagraph_cli import build_datagraph, load_store
from datagraph_cli.build.places import Segmenter
from datagraph_cli.io.logs import open_log

pytestmark = pytest.mark.slow

SAMPLE_LOG = Path(__file__).resolve().parent.parent / "sample_logs" / "building.mcap"


def _others_between(nodes: list[dict], node: dict, t0: float, t1: float) -> set[int]:
    """The other nodes the robot was in between ``t0`` and ``t1``."""
    return {n["id"] for n in nodes if n["id"] != node["id"] and any(a < t1 and b > t0 for a, b in n["visits"])}


def test_a_revisit_keeps_the_points_of_the_first_visit(sample_store, tmp_path):
    nodes = json.loads((sample_store / "graph.json").read_text())["nodes"]
    revisited = [n for n in nodes if len(n["visits"]) >= 2]
    # The first return to any place: before it, every node holds what its visits so far saw.
    cut = min(n["visits"][1][0] for n in revisited)
    checked = [n for n in revisited if n["visits"][0][1] < cut]
    # Places left for long enough that their clouds went to disk before the robot came back.
    flushed = [
        n
        for n in checked
        if len(_others_between(nodes, n, n["visits"][0][1], n["visits"][1][0])) >= Segmenter.KEEP_IN_MEMORY
    ]
    assert len(flushed) >= 2, [n["visits"] for n in nodes]

    # The same scans up to the return (header stamps a sweep before the pose stamps the visits use).
    with open_log(SAMPLE_LOG) as reader:
        scans = [s for s in reader.scans() if s.stamp_ns / 1e9 < cut - 0.3]
    prefix = write_ros2_mcap(tmp_path / "prefix.mcap", "/velodyne_points", scans, layout="velodyne")
    before = load_store(build_datagraph(prefix, tmp_path / "prefix.datagraph").store)
    after = load_store(sample_store)

    for n in checked:
        first, _ = before.load_points(n["id"])
        full, _ = after.load_points(n["id"])
        assert len(before.nodes[n["id"]].visits) == 1  # the reference saw the first visit only
        dist, _ = cKDTree(full).query(first, distance_upper_bound=1e-4)
        kept = float(np.mean(np.isfinite(dist)))
        assert kept >= 0.99, f"node {n['id']}: {kept:.1%} of its first visit's {len(first)} points kept"
        assert len(full) > len(first)  # and the return added points of its own
