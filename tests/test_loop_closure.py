"""Loop closure in the build, on the simulator's building driven four times (real KISS-ICP, real
map-closures, real gtsam), and the rules of the loop closer on their own.

map-closures' RANSAC is seeded from std::random_device, so the closures of one log can differ a little
from run to run: the assertions have margins, never exact counts.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagraph_cli import BuildConfig, build_datagraph, simulate_log
from datagraph_cli.build.health import OdometryHealth
from datagraph_cli.build.loop_closure import LoopCloser, LoopClosureConfig
from datagraph_cli.io.trajectory import ate_rmse, interpolate_poses, read_tum

SAMPLE_LOG = Path(__file__).resolve().parent.parent / "sample_logs" / "building.mcap"


def _ate(store, name, gt_path) -> float:
    stamps, poses = read_tum(store / name)
    gs, gp = read_tum(gt_path)
    return ate_rmse(poses, interpolate_poses(gs, gp, stamps))


@pytest.fixture(scope="session")
def four_laps(tmp_path_factory):
    """(simulation, BuildResult, store) of the default building driven four times, loop closure on,
    over KISS-ICP's single pass (``redeskew_deg: 0``, whatever the default): its glitches in this log's
    turns are the drift and the degraded spans these tests need."""
    root = tmp_path_factory.mktemp("laps4")
    sim = simulate_log(root / "laps4.mcap", laps=4)
    out = root / "laps4.datagraph"
    warnings: list[str] = []
    config = BuildConfig()
    config.odometry.redeskew_deg = 0.0
    result = build_datagraph(sim.log_path, out, config, on_warning=warnings.append)
    assert result.warnings == warnings  # BuildResult.warnings: what on_warning was told, in order
    return sim, result, out


def test_four_laps_close_loops_and_the_optimised_trajectory_is_far_nearer_the_truth(four_laps):
    sim, result, store = four_laps
    odometry = _ate(store, "trajectory_odometry.tum", sim.gt_path)
    optimised = _ate(store, "trajectory.tum", sim.gt_path)
    assert odometry > 1.0  # the raw odometry drifts on this log (KISS-ICP glitches in the turns)
    assert optimised < 0.4 and optimised < odometry / 3
    assert result.loop_closures is not None and result.loop_closures >= 8
    meta = json.loads((store / "graph.json").read_text())["graph"]
    lc = meta["loop_closure"]
    assert lc["enabled"] is True and lc["accepted"] == result.loop_closures
    assert lc["settings"] == LoopClosureConfig().model_dump(exclude={"enabled"})
    assert set(lc["libraries"]) == {"map_closures", "gtsam"}
    t0, t1 = meta["time_span"]
    accepted = [c for c in lc["closures"] if c["accepted"]]
    assert len(accepted) == lc["accepted"]
    for c in lc["closures"]:
        older, newer = c["times"]
        assert t0 <= older < newer <= t1
        assert c["correction_m"] >= 0 and c["correction_deg"] >= 0
        assert c["reason"] in {"accepted", "drift gate", "overlap", "unconfirmed", "inconsistent"}
    for c in accepted:
        assert c["overlap"] > lc["settings"]["overlap_threshold"]
    # the correction of the last local map undoes most of the drift the odometry accumulated
    assert lc["final_correction_m"] > 1.0 and lc["largest_correction_m"] >= lc["final_correction_m"]


def test_both_trajectories_are_written_and_the_nodes_sit_on_the_optimised_one(four_laps):
    _, _, store = four_laps
    s_opt, p_opt = read_tum(store / "trajectory.tum")
    s_odo, p_odo = read_tum(store / "trajectory_odometry.tum")
    assert np.array_equal(s_opt, s_odo)
    kitti = np.loadtxt(store / "trajectory.kitti").reshape(-1, 3, 4)
    assert np.allclose(kitti, p_opt[:, :3, :4], atol=1e-6)
    assert np.abs(p_opt[:, :3, 3] - p_odo[:, :3, 3]).max() > 1.0  # the two really differ
    graph = json.loads((store / "graph.json").read_text())
    for node in graph["nodes"]:
        # every node's position is one of its member scans' optimised poses
        d = np.linalg.norm(p_opt[:, :3, 3] - np.array(node["position"]), axis=1).min()
        assert d < 1e-3


@pytest.mark.slow
def test_no_loop_closure_builds_from_the_raw_odometry(tmp_path):
    config = BuildConfig()
    config.loop_closure.enabled = False
    result = build_datagraph(SAMPLE_LOG, tmp_path / "s.datagraph", config)
    store = tmp_path / "s.datagraph"
    assert result.loop_closures is None
    assert (store / "trajectory.tum").read_text() == (store / "trajectory_odometry.tum").read_text()
    meta = json.loads((store / "graph.json").read_text())["graph"]
    assert meta["loop_closure"] == {"enabled": False}
    assert not any(p.name.endswith(".spool") for p in store.rglob("*"))


def test_the_odometry_glitches_are_reported_as_degraded_spans_and_reach_the_answers(four_laps):
    from datagraph_cli import Asking, load_store, query_near
    from datagraph_cli.backends.builtin import BuiltinBackend

    sim, result, store = four_laps
    meta = json.loads((store / "graph.json").read_text())
    health = meta["graph"]["odometry_health"]
    assert health["degraded"] is True and health["spans"]
    # the largest correction is the loop closer's, the drift it took out
    assert health["largest_correction_m"] == pytest.approx(
        meta["graph"]["loop_closure"]["largest_correction_m"], abs=1e-3
    )
    # KISS-ICP turns this log's heading by 6-9 degrees in single scans at these times (seconds from the
    # start, found against the ground truth); loop closure puts a degraded span over at least one
    glitches = [187.8, 263.2]
    spans = [s["from_start_s"] for s in health["spans"]]
    assert any(a - 1 <= g <= b + 1 for g in glitches for a, b in spans)
    # the warning names each span
    warned = [w for w in result.warnings if w.startswith("odometry degraded from")]
    assert len(warned) == len(spans)
    for (a, b), w in zip(spans, warned):
        assert f"from {a:.1f} s to {b:.1f} s" in w
    # a node is degraded exactly when one of its visits overlaps a span
    for node in meta["nodes"]:
        overlap = any(
            v0 <= s1 and s0 <= v1 for v0, v1 in node["visits"] for s0, s1 in (s["time"] for s in health["spans"])
        )
        assert node["degraded"] == overlap
    degraded = {n["id"] for n in meta["nodes"] if n["degraded"]}
    assert degraded and len(degraded) < len(meta["nodes"])
    # ... and every answer from such a node says so in its details, the others do not
    loaded = load_store(store)
    health_summary = loaded.info().odometry_health
    assert health_summary is not None and set(health_summary.degraded_nodes) == degraded
    asking = Asking(backend=BuiltinBackend(), cache=None, concurrency=2)
    run, _ = query_near(loaded, "is there a person lying on the floor?", asking, node=0)
    answered = {r.node: r.details.get("degraded", False) for r in run}
    asking.close()
    assert answered == {n["id"]: n["degraded"] for n in meta["nodes"]}
    # ... and piped, every answer line says it in its degraded column (the last)
    import subprocess
    import sys

    cli = [sys.executable, "-m", "datagraph_cli", "query-all", str(store), "is there a person lying on the floor?"]
    lines = subprocess.run(cli, capture_output=True, text=True, timeout=600).stdout.splitlines()
    column = {int(f[0]): f[-1] == "yes" for f in (ln.split("\t") for ln in lines) if f[0] != "aggregate"}
    assert column == {n["id"]: n["degraded"] for n in meta["nodes"]}


def _region(scene: dict, p) -> str:
    """The room (or corridor) of the simulated building a position lies in (first-scan frame)."""
    for r in scene["rooms"]:
        if r["min"][0] <= p[0] <= r["max"][0] and r["min"][1] <= p[1] <= r["max"][1]:
            return r["name"]
    c = scene["corridor"]
    return "corridor" if c["min"][0] <= p[0] <= c["max"][0] and c["min"][1] <= p[1] <= c["max"][1] else "outside"


def test_four_laps_give_the_places_of_one_lap(four_laps, sample_store):
    # the sample log is this building driven once, by the same simulator and seed
    sim, result, store = four_laps
    scene = json.loads(sim.scene_path.read_text())
    graph = json.loads((store / "graph.json").read_text())
    one_lap = json.loads((sample_store / "graph.json").read_text())
    spacing = graph["graph"]["segmentation"]["node_spacing"]
    assert len(graph["nodes"]) <= 1.3 * len(one_lap["nodes"])
    pos = {n["id"]: np.array(n["position"][:2]) for n in graph["nodes"]}
    where = {i: _region(scene, p) for i, p in pos.items()}
    # no two nodes closer than 0.4 x the spacing unless a wall stands between (another room)
    for a in pos:
        for b in pos:
            if a < b and where[a] == where[b]:
                assert np.linalg.norm(pos[a] - pos[b]) >= 0.4 * spacing, (a, b, where[a])
    # every room the robot entered has a node of its own
    entered = {r["name"] for r in scene["rooms"] if r["visited"]}
    assert entered and entered <= set(where.values())
    # ... and the lying person is still one person: nodes that see it say so, and exactly one node
    # (the place it lies in) counts it, as on one lap
    from datagraph_cli import Asking, load_store, query_near
    from datagraph_cli.backends.builtin import BuiltinBackend

    asking = Asking(backend=BuiltinBackend(), cache=None, concurrency=2)
    seen, _ = query_near(load_store(store), "is there a person lying on the floor?", asking, node=0)
    counted, _ = query_near(load_store(store), "how many people are lying on the floor?", asking, node=0)
    asking.close()
    assert len([r for r in counted if r.found]) == 1
    assert {r.node for r in counted if r.found} <= {r.node for r in seen if r.found}


def test_a_scan_sees_a_place_over_an_obstacle_lower_than_the_sensor(tmp_path):
    from datagraph_cli.build.places import FreeSpaceMap

    m = FreeSpaceMap(0.1, robot_height=1.2)
    m._height = 0.6  # the sensor 0.6 m above the floor (z = 0 at the sensor)
    rng = np.random.default_rng(0)
    low = np.c_[rng.uniform(1.0, 1.2, 400), rng.uniform(-0.2, 0.2, 400), rng.uniform(-0.5, -0.3, 400)]  # 0.1-0.3 m
    wall = np.c_[rng.uniform(3.0, 3.1, 400), rng.uniform(-0.2, 0.2, 400), rng.uniform(-0.5, 0.8, 400)]
    for _ in range(2):  # a cell counts once two map updates saw it
        m.add_scan(np.vstack([low, wall]), np.zeros(3))
    a, b, c = np.array([0.0, 0.0]), np.array([2.0, 0.0]), np.array([4.0, 0.0])
    assert m.segment_clear(a, b, radius=0.0)  # the low box blocks no sight line ...
    assert not m.segment_clear(a, b, radius=0.25)  # ... but it blocks the robot
    assert not m.segment_clear(b, c, radius=0.0)  # a wall blocks both


def test_a_near_place_is_joined_past_a_jamb_but_not_through_a_wall(tmp_path):
    from datagraph_cli.build.places import FreeSpaceMap, SegmentConfig, Segmenter

    seg = Segmenter(SegmentConfig(), tmp_path)  # node_spacing 3 m: "near" is within 1.2 m
    seg.add(0, np.eye(4), None)  # a place anchored at the origin
    here = np.array([0.8, 0.0, 0.0])

    def cell(x, y):
        return FreeSpaceMap._key(int(np.floor(x / 0.1)), int(np.floor(y / 0.1)))

    seg.map.blocking = {cell(0.4, 0.0)}  # one cell on the sight line: a door jamb's corner
    assert seg._choose_place(here) is seg.places[0]
    seg.map.blocking = {cell(0.4, y) for y in np.arange(-1.0, 1.0, 0.1)}  # a wall across
    assert seg._choose_place(here) is None
    far = np.array([2.0, 0.0, 0.0])  # beyond 0.4 x spacing the sight line alone decides
    seg.map.blocking = {cell(1.0, 0.0)}
    assert seg._choose_place(far) is None


def test_the_sample_log_has_no_degraded_span(sample_store):
    meta = json.loads((sample_store / "graph.json").read_text())["graph"]
    assert meta["odometry_health"]["degraded"] is False and meta["odometry_health"]["spans"] == []
    assert meta["loop_closure"]["enabled"] is True


def test_health_merges_jumps_and_corrections_into_spans():
    s = 1_000_000_000
    health = OdometryHealth()
    small, jump = np.eye(4), np.eye(4)
    small[0, 3] = 0.1
    jump[0, 3] = 0.8  # 0.8 m off the motion model in one scan
    for k in range(100):
        health.scan(k * s // 10, jump if k == 50 else small)
    assert [(sp.t0, sp.t1) for sp in health.spans()] == [(4 * s, 6 * s)]
    # a local map whose optimised extent turned 8 degrees more than the odometry measured
    turned = np.eye(4)
    turned[:2, :2] = [[np.cos(0.14), -np.sin(0.14)], [np.sin(0.14), np.cos(0.14)]]
    anchors = [np.eye(4), np.eye(4), np.eye(4)]
    for i, a in enumerate(anchors):
        a[0, 3] = 10.0 * i
    optimised = [anchors[0], anchors[1], anchors[1] @ turned @ np.linalg.inv(anchors[1]) @ anchors[2]]
    health.local_maps([0, 5 * s, 9 * s], anchors, optimised)
    spans = health.spans()
    assert [(sp.t0, sp.t1) for sp in spans] == [(4 * s, 9 * s)]  # the jump and the map's span, merged
    assert spans[0].correction_deg == pytest.approx(np.degrees(0.14), abs=1e-6)
    assert len(spans[0].reasons) == 2
    assert OdometryHealth.overlaps(spans, [[0, 4 * s]]) and not OdometryHealth.overlaps(spans, [[0, 3 * s]])


def test_a_span_lies_within_the_log_and_the_motion_models_first_prediction_is_no_jump():
    # KITTI's car is moving at the first frame: the model starts at rest, so the second scan departs
    # from its prediction by a whole period's motion (0.69 m there). That made every node of an
    # ordinary 1 s drive degraded, in a span from -0.9 s; a later jump's span is clipped to the scans.
    s = 100_000_000  # 10 Hz
    health = OdometryHealth()
    moving, jump = np.eye(4), np.eye(4)
    moving[0, 3], jump[0, 3] = 0.69, 0.8
    for k in range(11):
        health.scan(k * s, np.eye(4) if k == 0 else moving if k == 1 else jump if k == 9 else np.eye(4))
    assert [(sp.t0, sp.t1) for sp in health.spans()] == [(0, 10 * s)]  # the jump at 0.9 s, not from 0.1 s
    health = OdometryHealth()
    for k in range(11):
        health.scan(k * s, moving if k in (1, 2) else np.eye(4))  # the third scan's prediction knew the speed
    assert [(sp.t0, sp.t1) for sp in health.spans()] == [(0, 10 * s)]
    health = OdometryHealth()
    for k in range(11):
        health.scan(k * s, moving if k == 1 else np.eye(4))
    assert health.spans() == []


def test_a_jump_on_a_slightly_late_scan_is_flagged_and_one_after_a_gap_is_not():
    """Only a real gap (dropped scans, over 1.5 periods) excuses a large correction: a scan 30 % late
    was predicted over nearly its period, and its jump is the registration's."""
    ms = 1_000_000
    jump = np.eye(4)
    jump[0, 3] = 0.8
    for late_ms, flagged in ((130, True), (140, True), (200, False)):
        health = OdometryHealth()
        stamps = [k * 100 * ms for k in range(20)] + [19 * 100 * ms + late_ms * ms]
        for k, stamp in enumerate(stamps):
            health.scan(stamp, jump if k == len(stamps) - 1 else np.eye(4))
        assert bool(health.spans()) is flagged, late_ms


# -- the loop closer's rules, without a log -------------------------------------------------------
def _straight_maps(closer: LoopCloser, n: int, step: float) -> None:
    """Open ``n`` local maps along x, ``step`` metres of path apart (no points: only the graph)."""
    for i in range(n):
        pose = np.eye(4)
        pose[0, 3] = i * step
        closer.path = i * step
        closer._open(i * 1_000_000_000, pose)


def _yaw(deg: float) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def test_the_drift_gate_grows_with_the_path_between_the_maps_up_to_a_cap():
    closer = LoopCloser(LoopClosureConfig())  # gate: 1 m + 5% of the path, 5 deg + 0.2 deg/m, at most 5 m / 30 deg
    _straight_maps(closer, 101, 10.0)
    # what the graph predicts for map 0 seen from map 5 (50 m of path apart): 3.5 m and 15 deg of slack
    predicted = np.linalg.inv(closer.estimates[5]) @ closer.estimates[0]
    shifted = predicted.copy()
    shifted[1, 3] += 3.4
    assert closer._within_gate(0, 5, shifted)
    shifted[1, 3] += 0.2
    assert not closer._within_gate(0, 5, shifted)
    assert closer._within_gate(0, 5, predicted @ _yaw(14.5))
    assert not closer._within_gate(0, 5, predicted @ _yaw(15.5))
    # between maps 10 m apart (1.5 m of slack) a much smaller offset is outside
    near = np.linalg.inv(closer.estimates[4]) @ closer.estimates[3]
    near[1, 3] += 1.6
    assert not closer._within_gate(3, 4, near)
    # 1 km apart the gate stops growing: 5 m and 30 deg, not 51 m and 205 deg
    far = np.linalg.inv(closer.estimates[100]) @ closer.estimates[0]
    assert closer._within_gate(0, 100, far @ _shift(0.0, 4.9))
    assert not closer._within_gate(0, 100, far @ _shift(0.0, 5.1))
    assert closer._within_gate(0, 100, far @ _yaw(29.5)) and not closer._within_gate(0, 100, far @ _yaw(30.5))


def test_a_look_alike_room_a_kilometre_back_is_no_closure():
    # The 100-room mission: a closure 1 km of path back that moved the map 16 m and turned it
    # 37 deg passed a gate that grew with the path (1 m + 5% = 51 m, 5 + 0.2 deg/m = 205 deg).
    closer = LoopCloser(LoopClosureConfig())
    _straight_maps(closer, 101, 10.0)
    false = np.linalg.inv(closer.estimates[100]) @ closer.estimates[0] @ _yaw(37.0)
    false[1, 3] += 16.0
    assert not closer._within_gate(0, 100, false)
    false = np.linalg.inv(closer.estimates[100]) @ closer.estimates[0] @ _shift(22.0, 0.0)
    assert not closer._within_gate(0, 100, false)


def _out_and_back(closer: LoopCloser, drift_y: float) -> list[np.ndarray]:
    """Maps 0-5 east along a corridor (10 m apart), maps 6-10 back west to the start; the odometry of
    the way back drifted ``drift_y`` metres sideways. Returns the true anchor poses."""
    truth = []
    for i in range(11):
        x = 10.0 * i if i <= 5 else 10.0 * (10 - i)
        true = _yaw(0.0 if i <= 5 else 180.0)
        true[0, 3] = x
        truth.append(true)
        odo = true.copy()
        if i > 5:
            odo[1, 3] += drift_y
        closer.path = 10.0 * i
        closer._open(i * 1_000_000_000, odo)
        closer.maps[-1].t1 = i * 1_000_000_000 + 999_000_000
    return truth


def _closure(closer: LoopCloser, ref: int, query: int, pose: np.ndarray):
    from datagraph_cli.build.loop_closure import Closure

    dm, dd = closer._against_graph(ref, query, pose)
    return Closure(ref, query, 20, dm, dd, 0.6, False, "unconfirmed", pose)


def test_a_large_correction_needs_a_second_consistent_closure():
    closer = LoopCloser(LoopClosureConfig())
    truth = _out_and_back(closer, drift_y=1.2)  # 1.2 m of drift: more than confirm_m (0.5 m)
    true = [_closure(closer, r, q, np.linalg.inv(truth[q]) @ truth[r]) for r, q in ((4, 6), (3, 7))]
    closer._accept(6, [true[0]])
    assert not true[0].accepted and true[0].reason == "unconfirmed"  # one piece of evidence is not enough
    # a look-alike: map 7 matched to map 3 one room (4 m) along the corridor
    alias = _closure(closer, 3, 7, np.linalg.inv(truth[7]) @ truth[3] @ _shift(4.0, 0.0))
    closer._accept(7, [alias])
    assert not alias.accepted and not true[0].accepted  # it does not agree with the first
    closer._accept(7, [true[1]])
    assert true[0].accepted and true[1].accepted and not alias.accepted  # two that agree
    assert closer.fallbacks == []
    # the graph is now corrected: the next true closure is small and goes straight in
    true.append(_closure(closer, 2, 8, np.linalg.inv(truth[8]) @ truth[2]))
    assert true[2].correction_m < 0.5
    closer._accept(8, [true[2]])
    assert true[2].accepted
    assert np.abs(closer.estimates[8][:3, 3] - truth[8][:3, 3]).max() < 0.1


def test_closures_that_only_confirm_the_odometry_leave_it_as_it_is():
    # 3 cm of drift on the way back: under a closure's own precision (10 cm, 1 deg), so the closures show
    # no drift and the optimiser would only spread their noise over the odometry
    closer = LoopCloser(LoopClosureConfig())
    truth = _out_and_back(closer, drift_y=0.03)
    odometry = [m.anchor.copy() for m in closer.maps]
    noisy = _shift(0.0, 0.05) @ _yaw(0.5)  # each closure measured 5 cm / 0.5 deg off the truth
    closures = [_closure(closer, r, q, np.linalg.inv(truth[q]) @ truth[r] @ noisy) for r, q in ((4, 6), (3, 7))]
    closer._accept(7, closures)
    assert all(c.accepted for c in closures)
    assert not all(np.allclose(X, A) for X, A in zip(closer.estimates, odometry))  # the optimiser moved it
    closer.finish()
    assert all(np.allclose(X, A) for X, A in zip(closer.estimates, odometry))  # the odometry is kept
    record = closer.record()
    assert record.applied is False and record.largest_correction_m == 0.0
    # 20 cm of drift: the closures correct it
    closer = LoopCloser(LoopClosureConfig())
    truth = _out_and_back(closer, drift_y=0.2)
    closures = [_closure(closer, r, q, np.linalg.inv(truth[q]) @ truth[r]) for r, q in ((4, 6), (3, 7))]
    closer._accept(7, closures)
    closer.finish()
    assert closer.record().applied is True
    assert np.abs(closer.estimates[8][:3, 3] - truth[8][:3, 3]).max() < 0.1


def _shift(x: float, y: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3], T[1, 3] = x, y
    return T


def test_closures_that_would_wreck_the_map_are_dropped_warned_about_and_refused_by_strict():
    from datagraph_cli.errors import ImplausibleMapError

    closer = LoopCloser(LoopClosureConfig())
    truth = _out_and_back(closer, drift_y=0.2)
    good = [_closure(closer, r, q, np.linalg.inv(truth[q]) @ truth[r]) for r, q in ((4, 6), (3, 7))]
    closer._accept(7, good)
    assert all(c.accepted for c in good)
    before = [X.copy() for X in closer.estimates]
    # two look-alike closures (the next room, 4 m on) that agree with each other, a map from the accepted ones:
    # the optimiser can only meet all four by stretching the odometry between them
    bad = [_closure(closer, r, q, np.linalg.inv(truth[q]) @ truth[r] @ _shift(4.0, 0.0)) for r, q in ((2, 8), (1, 9))]
    closer._accept(9, bad)
    assert not any(c.accepted for c in bad) and {c.reason for c in bad} == {"inconsistent"}
    assert all(np.allclose(a, b) for a, b in zip(before, closer.estimates))  # the trajectory kept
    assert len(closer.fallbacks) == 1
    record = closer.record()
    assert record.plausible is False and record.accepted == 0  # candidates only count the detector's
    assert record.fallbacks[0].closures == [(2, 8), (1, 9)]
    assert record.fallbacks[0].worst is not None
    assert record.fallbacks[0].worst.what in {"closure residual", "odometry stretch"}
    warned: list[str] = []
    closer.report(warned.append)
    assert len(warned) == 1 and warned[0].startswith("loop closure: 2 closure(s) dropped in 1 place(s)")
    assert "\n" not in warned[0]
    with pytest.raises(ImplausibleMapError) as err:
        closer.report(warned.append, strict=True)
    assert err.value.exit_code == 2 and "--strict" in str(err.value)


def test_corrections_are_interpolated_in_time_between_the_anchors():
    closer = LoopCloser(LoopClosureConfig())
    _straight_maps(closer, 2, 10.0)
    # pretend the optimiser moved the second anchor 1 m sideways and turned it 10 degrees
    moved = closer.estimates[1] @ _yaw(10.0)
    moved[1, 3] += 1.0
    closer.estimates[1] = moved
    stamps = np.array([0, 250_000_000, 500_000_000, 1_000_000_000, 2_000_000_000], dtype=np.int64)
    poses = np.stack([np.eye(4)] * len(stamps))
    out = closer.corrected(stamps, poses)
    C1 = closer.corrections()[1]
    assert np.allclose(out[0], np.eye(4))  # the first anchor is fixed
    assert np.allclose(out[3], C1) and np.allclose(out[4], C1)  # at and after the last anchor
    assert np.allclose(out[2][:3, 3], 0.5 * C1[:3, 3])  # halfway in time: half the shift
    half = np.degrees(np.arctan2(out[2][1, 0], out[2][0, 0]))
    assert abs(half - 5.0) < 1e-6  # ... and half the turn


def test_a_bad_local_map_length_is_refused_naming_the_option(tmp_path):
    from test_cli_errors import error_line

    assert error_line("build", tmp_path / "none.mcap", "--local-map-length", "0") == (
        "error: bad build option: --local-map-length: Input should be greater than 0"
    )


def test_the_spool_keeps_scans_that_moved_and_replays_them_in_order(tmp_path):
    from datagraph_cli.build.spool import KeyframeSpool

    spool = KeyframeSpool(tmp_path / "k.spool", distance=0.1, angle_deg=4.0, reach=6.0, voxel=0.05, thin_at=4096)
    rng = np.random.default_rng(1)
    clouds = []
    for k in range(6):
        pose = np.eye(4)
        pose[0, 3] = 0.06 * k  # every other scan has moved 0.1 m since the last kept one
        cloud = rng.uniform(-8, 8, (500, 3))
        clouds.append(cloud)
        spool.add(k, pose, cloud)
    out = list(spool.replay(6))
    kept = [k for k, pts in enumerate(out) if pts is not None]
    assert kept == [0, 2, 4]
    for k in kept:
        near = clouds[k][clouds[k][:, 0] ** 2 + clouds[k][:, 1] ** 2 <= 36.0]
        assert np.allclose(out[k], near, atol=1e-5)  # float32 on disk, within reach only
    assert not (tmp_path / "k.spool").exists()  # deleted after the replay


def test_the_spool_is_deleted_when_the_build_fails_before_the_replay(tmp_path):
    from datagraph_cli.build.spool import KeyframeSpool

    with pytest.raises(RuntimeError, match="registration failed"):
        with KeyframeSpool(tmp_path / "k.spool", distance=0.1, angle_deg=4.0, reach=6.0, voxel=0.05, thin_at=4096) as s:
            s.add(0, np.eye(4), np.ones((500, 3)))
            assert (tmp_path / "k.spool").exists()
            raise RuntimeError("registration failed")
    assert not (tmp_path / "k.spool").exists()


def _array_bytes(obj: object, seen: set[int] | None = None) -> int:
    """Bytes of the numpy arrays reachable from ``obj`` through datagraph's own objects, lists, tuples
    and dicts (not into the libraries': map-closures' and gtsam's state is theirs)."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, (list, tuple)):
        return sum(_array_bytes(x, seen) for x in obj)
    if isinstance(obj, dict):
        return sum(_array_bytes(x, seen) for x in obj.values())
    if type(obj).__module__.startswith("datagraph_cli") and hasattr(obj, "__dict__"):
        return _array_bytes(vars(obj), seen)
    return 0


def test_closed_local_maps_wait_for_verification_on_disk_not_in_memory(tmp_path):
    # A closed local map's points are needed again only when a later map's closure candidate against
    # it is verified; held in memory, a mission of dense scans grew the build by a megabyte a map.
    from datagraph_cli.build.odometry import Odometry, OdometryConfig
    from datagraph_cli.io.logs import open_log

    closer = LoopCloser(LoopClosureConfig(local_map_length=4.0), tmp=tmp_path)
    odom = Odometry(OdometryConfig())
    with open_log(SAMPLE_LOG) as reader:
        for scan in reader.scans(reader.select_topic(None)):
            reg = odom.register(scan)
            if reg is not None:
                closer.add(reg.stamp_ns, reg.pose, reg.points)
            if len(closer.maps) == 5:  # four closed
                break
    closed = [m for m in closer.maps if m.closed]
    assert len(closed) == 4
    kept = [closer._points.read(m.id) for m in closed]
    assert all(p is not None and len(p) > 1000 for p in kept)  # every closed map's points, in the file
    assert (tmp_path / "local_maps.spool").exists()
    # what the closer holds in memory: anchors and estimates, less than one map's points
    assert _array_bytes(closer) < min(p.nbytes for p in kept if p is not None)
    closer.finish()  # the last map closed too; nothing is verified after it
    assert not (tmp_path / "local_maps.spool").exists()


def test_the_overlap_keys_of_a_dense_local_map_take_less_memory_than_its_points():
    # The verification keys the query map's whole cloud (up to 20 points a 0.1 m voxel: a million on
    # dense scans); all at once, the temporaries were twice the points' size, at the build's peak.
    import tracemalloc

    from datagraph_cli.build.loop_closure import _voxel_keys

    rng = np.random.default_rng(5)
    surface = rng.uniform(-20, 20, (40_000, 3))
    points = surface[rng.integers(0, len(surface), 900_000)] + rng.normal(0, 0.03, (900_000, 3))
    tracemalloc.start()
    try:
        keys = _voxel_keys(points, 0.2)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 0.8 * points.nbytes
    k = np.floor(points / 0.2).astype(np.int64) + (1 << 20)  # every point's voxel, at once
    assert np.array_equal(keys, np.unique((k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]))
    assert _voxel_keys(np.zeros((0, 3)), 0.2).size == 0


def test_point_records_give_back_the_points_written(tmp_path):
    from datagraph_cli.build.spool import PointRecords

    rng = np.random.default_rng(3)
    clouds = {k: rng.uniform(-30, 30, (n, 3)).astype(np.float32) for k, n in ((4, 700), (1, 0), (9, 12_000))}
    with PointRecords(tmp_path / "r.spool") as records:
        for k, cloud in clouds.items():
            records.write(k, cloud)
        for k, cloud in clouds.items():  # read back while still being written, any order
            out = records.read(k)
            assert out is not None and out.dtype == np.float64 and np.array_equal(out, cloud)
        assert records.read(2) is None
    assert not (tmp_path / "r.spool").exists()


def test_a_large_correction_after_dropped_scans_is_no_jump():
    s = 100_000_000  # 10 Hz
    health = OdometryHealth()
    step = np.eye(4)
    gap = np.eye(4)
    gap[0, 3] = 0.8  # three periods' motion where the model expected one
    stamps = [k * s for k in range(30)] + [32 * s]  # two scans dropped before the last
    for t in stamps[:-1]:
        health.scan(t, step)
    health.scan(stamps[-1], gap)
    assert health.spans() == []
    health.scan(33 * s, gap)  # the same correction one period later is a jump
    assert len(health.spans()) == 1
