"""Walls and what lies along them, on a REAL built store: the simulator's mixed building (30 rooms,
``datagraph simulate --layout mixed --rooms 30``, its VLP-16-like sensor) cut to its first 360 sweeps,
built by KISS-ICP, scored against the scene's ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datagraph_cli import load_store
from datagraph_cli.backends.builtin import BuiltinBackend
from datagraph_cli.eval.truth import load_truth

pytestmark = pytest.mark.slow  # a simulated log and its build


@pytest.fixture(scope="module")
def mixed30_start(tmp_path_factory) -> Path:
    """The first 72 s of the 30-room mixed testbed: the robot drives the corridor past the person
    lying along its south wall, where the partition between two south rooms meets that wall."""
    from datagraph_cli import build_datagraph, simulate_log

    folder = tmp_path_factory.mktemp("mixed30")
    res = simulate_log(folder / "mixed.mcap", rooms=30, seed=1, layout="mixed", max_scans=360)
    build_datagraph(res.log_path, folder / "mixed.datagraph")
    return folder / "mixed.datagraph"


def test_a_body_along_a_wall_is_not_cut_by_the_partition_behind_the_wall(mixed30_start):
    """The partition behind the corridor wall is found as a wall line, and its cells in line with it
    on the corridor's side (the body, low against the wall) were taken for more of it: a strip of
    "wall" 0.25 m wide through the body cut it into 0.7 m pieces, and the node standing by it (node 4
    here) saw no person. The partition now ends at the wall it meets; the body is measured whole
    wherever it is seen, and no two nodes count it."""
    store = load_store(mixed30_start)
    truth = load_truth(store)
    (body,) = [o for o in truth.matching(["person_lying"]) if o.room is None]  # the corridor's
    seen = [n for n in store.nodes if truth.points_in.get(n, {}).get(body.index, 0) >= 100]
    assert len(seen) >= 3
    backend = BuiltinBackend()
    for nid in seen:
        ans = backend.answer(store.snapshot(nid), "Is there a person lying on the floor?")
        assert ans.found, (nid, ans.answer)
        (det,) = ans.detections
        where = truth.to_truth_frame(np.array(det.position), nid)[:2]
        assert np.hypot(*(where - np.array(body.center[:2]))) < 0.4, (nid, det)
        assert 1.5 <= det.size[0] <= 2.0 and det.size[1] <= 0.7 and det.size[2] <= 0.45, (nid, det)
    how_many = "How many people are lying here?"
    counted = [n for n in store.nodes if backend.answer(store.snapshot(n), how_many).detections]
    assert len(counted) <= 1
