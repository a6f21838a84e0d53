"""build.repair: a degraded span's scans are re-registered onto the trusted map around it, and the span
is repaired only when every one of them fits; otherwise its poses stay as they were and it stays degraded.

On the sample log's scans, registered with real KISS-ICP and kept in a real keyframe spool, and through
a whole build."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagraph_cli.build.health import Span
from datagraph_cli.build.odometry import Odometry, OdometryConfig
from datagraph_cli.build.places import Segmenter
from datagraph_cli.build.repair import MAX_SHIFT_M, repair_spans
from datagraph_cli.build.spool import KeyframeSpool
from datagraph_cli.io.logs import open_log

SAMPLE_LOG = Path(__file__).parent.parent / "sample_logs" / "building.mcap"
SCANS = 160  # 32 s of the sample drive: a corridor and a room


@pytest.fixture(scope="module")
def registered(tmp_path_factory):
    """(stamps, poses, spool) of the sample log's first scans, kept as a build keeps them."""
    spool = KeyframeSpool(
        tmp_path_factory.mktemp("spool") / "k.spool",
        distance=0.1,
        angle_deg=4.0,
        reach=6.0,
        voxel=0.05,
        thin_at=Segmenter.THIN_AT,
    )
    odom = Odometry(OdometryConfig())
    stamps, poses = [], []
    with open_log(SAMPLE_LOG) as reader:
        for scan in reader.scans(reader.select_topic(None)):
            reg = odom.register(scan)
            if reg is None:
                continue
            spool.add(len(poses), reg.pose, reg.points)
            stamps.append(reg.stamp_ns)
            poses.append(reg.pose)
            if len(poses) == SCANS:
                break
    yield np.array(stamps, dtype=np.int64), np.stack(poses), spool
    spool.close()


def _slip(yaw_deg: float, x: float, y: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    M = np.eye(4)
    M[:2, :2] = [[c, -s], [s, c]]
    M[:2, 3] = [x, y]
    return M


def _slipped(stamps, poses, span: Span, slip: np.ndarray) -> np.ndarray:
    """The poses with the span's scans moved by ``slip`` about their own position: where a registration
    slip leaves them."""
    out = poses.copy()
    for i in np.nonzero((stamps >= span.t0) & (stamps <= span.t1))[0]:
        about = np.eye(4)
        about[:3, 3] = poses[i, :3, 3]
        out[i] = about @ slip @ np.linalg.inv(about) @ poses[i]
    return out


def _span(stamps, first: int, last: int) -> Span:
    return Span(int(stamps[first]), int(stamps[last]), ["registration jumped (test)"])


def test_a_span_that_slipped_by_decimetres_is_laid_back_onto_the_map_around_it(registered):
    stamps, poses, spool = registered
    span = _span(stamps, 70, 82)  # 2.4 s in the middle, trusted scans either side
    slipped = _slipped(stamps, poses, span, _slip(3.0, 0.3, -0.2))
    repaired, [outcome] = repair_spans([span], stamps, slipped, spool)
    assert outcome.repaired and outcome.why == "repaired"
    assert outcome.scans >= 5 and outcome.fitted == outcome.scans and outcome.map_scans >= 10
    assert outcome.worst_fitness is not None and outcome.worst_fitness >= 0.6
    inside = slice(70, 83)
    before = np.linalg.norm(slipped[inside, :3, 3] - poses[inside, :3, 3], axis=1)
    after = np.linalg.norm(repaired[inside, :3, 3] - poses[inside, :3, 3], axis=1)
    assert before.min() > 0.3
    assert after.max() < 0.08  # every scan of the span, kept or not, back within centimetres
    # the scans outside the span are not touched
    assert np.array_equal(repaired[:70], slipped[:70]) and np.array_equal(repaired[83:], slipped[83:])


def test_a_span_that_does_not_fit_or_has_no_trusted_map_stays_as_it_was(registered):
    stamps, poses, spool = registered
    span = _span(stamps, 70, 82)
    # off by more than a slip: the correction needed is beyond the bound, or the ICP cannot find it
    far = _slipped(stamps, poses, span, _slip(0.0, MAX_SHIFT_M + 1.5, 0.8))
    kept, [outcome] = repair_spans([span], stamps, far, spool)
    assert not outcome.repaired and "does not fit the trusted map" in outcome.why
    assert outcome.fitted < outcome.scans
    assert np.array_equal(kept, far)
    # the whole stretch degraded: nothing trusted around it to vouch for it
    everything = _span(stamps, 0, SCANS - 1)
    kept, [outcome] = repair_spans([everything], stamps, poses, spool)
    assert not outcome.repaired and "too few for a map" in outcome.why and outcome.map_scans == 0
    assert np.array_equal(kept, poses)


def test_a_degraded_span_is_not_part_of_another_spans_map(registered):
    """Two spans side by side: neither vouches for the other (only trusted scans make a map)."""
    stamps, poses, spool = registered
    a, b = _span(stamps, 60, 70), _span(stamps, 71, 84)
    slipped = _slipped(stamps, _slipped(stamps, poses, a, _slip(2.0, 0.25, 0.1)), b, _slip(-2.0, -0.2, 0.25))
    _, outcomes = repair_spans([a, b], stamps, slipped, spool)
    assert [o.repaired for o in outcomes] == [True, True]
    # each map holds the trusted scans on its far side only, up to 3 s of them
    assert all(0 < o.map_scans <= 20 for o in outcomes)


@pytest.mark.slow
def test_a_build_repairs_a_span_whose_scans_fit_and_its_nodes_are_not_degraded(tmp_path, monkeypatch):
    """With the jump threshold lowered, the sample drive's sound registration is flagged in places; the
    repair re-registers those spans onto the trusted scans around them, finds that they fit, and trusts
    them again: recorded in graph.json, said in one line, shown by info, and no node degraded for them."""
    from datagraph_cli import build_datagraph, load_store
    from datagraph_cli.build import health

    monkeypatch.setattr(health, "JUMP_M", 0.12)
    result = build_datagraph(SAMPLE_LOG, tmp_path / "s.datagraph")
    meta = json.loads((tmp_path / "s.datagraph" / "graph.json").read_text())
    odometry = meta["graph"]["odometry_health"]
    repairs = odometry["repairs"]
    assert repairs and any(r["repaired"] for r in repairs)
    repaired = [r for r in repairs if r["repaired"]]
    for r in repaired:
        assert r["why"] == "repaired" and r["fitted"] == r["scans"] and r["worst_fitness"] >= 0.6
        assert r["largest_correction_m"] <= MAX_SHIFT_M
    # the spans left degraded are exactly those not repaired, and only they make nodes degraded
    assert [s["time"] for s in odometry["spans"]] == [r["time"] for r in repairs if not r["repaired"]]
    assert odometry["degraded"] == bool(odometry["spans"])
    for node in meta["nodes"]:
        overlap = any(
            v0 <= s1 and s0 <= v1 for v0, v1 in node["visits"] for s0, s1 in (s["time"] for s in odometry["spans"])
        )
        assert node["degraded"] == overlap
    said = [w for w in result.warnings if w.startswith("odometry repaired from")]
    assert len(said) == len(repaired)
    summary = load_store(tmp_path / "s.datagraph").info().odometry_health
    assert summary is not None and summary.repaired == [tuple(r["from_start_s"]) for r in repaired]
    assert set(summary.degraded_nodes) == {n["id"] for n in meta["nodes"] if n["degraded"]}
    # a node visited in a repaired span, and in no span left degraded, is not degraded
    spared = [
        n
        for n in meta["nodes"]
        if any(v0 <= s1 and s0 <= v1 for v0, v1 in n["visits"] for s0, s1 in (r["time"] for r in repaired))
    ]
    assert spared and any(not n["degraded"] for n in spared)
