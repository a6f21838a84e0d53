"""The builtin analyst on a REAL built store of a vibrating Ouster-like sensor: the simulator's ward
layout (``datagraph simulate --layout ward``), the realistic sensor of the eval testbeds (32 x 512, a
platform vibrating 2 degrees, azimuth jitter, dropout), KISS-ICP nodes, the scene's ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datagraph_cli import load_store
from datagraph_cli.backends.builtin import BuiltinBackend
from datagraph_cli.eval.truth import load_truth

pytestmark = pytest.mark.slow  # a simulated log and its build


@pytest.fixture(scope="module")
def ward_store(tmp_path_factory) -> Path:
    """Six rooms of a ward, driven until the robot has passed the person lying on the corridor floor
    by the south wall (240 sweeps at 5 Hz, 12 m range to keep it small)."""
    from datagraph_cli import build_datagraph, simulate_log

    folder = tmp_path_factory.mktemp("ward")
    res = simulate_log(
        folder / "ward.mcap",
        rooms=6,
        seed=1,
        layout="ward",
        sensor="os-32",
        columns=512,
        rate_hz=5.0,
        vibration_deg=2.0,
        azimuth_jitter_deg=0.05,
        dropout=0.01,
        max_scans=240,
        max_range=12.0,
    )
    build_datagraph(res.log_path, folder / "ward.datagraph")
    return folder / "ward.datagraph"


def test_a_body_by_the_wall_is_measured_through_the_floor_a_vibrating_sensor_lifts(ward_store):
    """Every sweep of a vibrating sensor is tilted a little, and its rings on the floor come out lifted
    by 10-20 cm a few metres away. Counted as objects, they joined the body to the wall and the floor
    around it (a 3.4 x 2.0 m "object" at node 2, nothing person-sized at node 5): only the node the body
    lies at found it. Now the nodes that see it well measure it person-sized where it lies, and say so."""
    store = load_store(ward_store)
    truth = load_truth(store)
    (body,) = [o for o in truth.matching(["person_lying"]) if o.room is None]  # the corridor's
    well = [n for n in store.nodes if truth.points_in.get(n, {}).get(body.index, 0) >= 200]
    assert len(well) >= 2
    backend = BuiltinBackend()
    found = []
    for nid in well:
        snap = store.snapshot(nid)
        ans = backend.answer(snap, "Is there a person lying on the floor?")
        if not ans.found:
            continue
        (det,) = ans.detections
        where = truth.to_truth_frame(np.array(det.position), nid)[:2]
        assert np.hypot(*(where - np.array(body.center[:2]))) < 0.4, (nid, det)
        assert 1.3 <= det.size[0] <= 2.2 and det.size[1] <= 0.7 and det.size[2] <= 0.65, (nid, det)
        found.append(nid)
    assert len(found) >= max(2, len(well) - 1), (well, found)
    # one of them counts it
    how_many = "How many people are lying here?"
    counted = [n for n in store.nodes if backend.answer(store.snapshot(n), how_many).detections]
    assert len(counted) == 1 and counted[0] in found
