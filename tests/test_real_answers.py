"""Honest answers on real recordings (KITTI HDL-64E frames, a 2-scan Ouster OS1 log) and on the
synthetic scenes that stand for them: a clearance is measured only where the floor around the robot
was seen, and an object between two places of an open area is counted by one of them."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from logwriters import write_ros2_mcap
from scenes import FLOOR, ROOM_H, box, cylinder, lidar_cloud

from datagraph_cli import BuildConfig, OdometryConfig, build_datagraph, load_store
from datagraph_cli.backends.builtin import DEGRADED, BuiltinBackend, answer_question
from datagraph_cli.geometry.clearance import MIN_OBSERVED
from datagraph_cli.geometry.measure import measure, summary_text
from datagraph_cli.types import NodeSnapshot

CLI = [sys.executable, "-m", "datagraph_cli"]
UNKNOWN = "Clearance unknown: the floor around the robot is not seen well enough to measure a gap ("
ROOF = 1.73  # m: KITTI's lidar above the road


def _poles(m):
    return [o for o in m.objects if o.in_node_area and o.shape == "vertical cylinder-like"]


# --------------------------------------------------------------------------------------------------
# Real recordings


@pytest.fixture(scope="module")
def kitti_store(shared_real, tmp_path_factory):
    d = shared_real / "kitti00"
    times = [float(x) for x in (d / "times.txt").read_text().split()]
    scans = []
    for i, f in enumerate(sorted((d / "velodyne").glob("*.bin"))):
        pts = np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        scans.append((1_700_000_000_000_000_000 + int(round(times[i] * 1e9)), pts, None))
    tmp = tmp_path_factory.mktemp("kitti")
    log = write_ros2_mcap(tmp / "k.mcap", "/velodyne_points", scans, layout="plain")
    # The README's outdoor settings: --voxel-size 1.0 --max-range 100 --min-range 2.
    cfg = BuildConfig(odometry=OdometryConfig(voxel_size=1.0, max_range=100.0, min_range=2.0))
    return build_datagraph(log, tmp / "k.datagraph", cfg).store


def _ask(*args: str) -> list[dict]:
    """The JSON lines of a query; answers of degraded nodes (KITTI's first frames) without the note
    that says so (checked where it is asserted)."""
    r = subprocess.run([*CLI, *args, "--json"], capture_output=True, text=True, check=True)
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    for row in rows:
        if "answer" in row and row["answer"].startswith(DEGRADED):
            assert row["details"]["degraded"] is True
            row["answer"] = row["answer"].removeprefix(DEGRADED + " ")
    return rows


@pytest.mark.slow
def test_kitti_road_clearance_is_unknown_where_the_car_drove(kitti_store):
    rows = _ask("query-path", str(kitti_store), "is the road blocked?", "--from", "0", "--to", "2")
    assert [r["node"] for r in rows] == [0, 1, 2]
    for r in rows:
        # The road under a roof lidar is a ~3.7 m blind circle and far rings: no gap can be measured.
        m = r["details"]["measurements"]
        assert r["found"] is None and r["answer"].startswith("Clearance unknown: "), r["answer"]
        assert m["clearance_m"] is None and m["passable"] is None and m["observed_near"] < MIN_OBSERVED
    for r in rows[1:]:  # (node 0's plane is no better: 6 % of its points lie below it, and it says so)
        assert (
            r["answer"]
            == f"{UNKNOWN}{100 * r['details']['measurements']['observed_near']:.0f}% of the area within 3 m observed)."
        )


@pytest.mark.slow
@pytest.mark.parametrize(
    "config, why",
    [
        # Outdoor settings: the returns within 2 m dropped, the yard's floor around the sensor unseen.
        (BuildConfig(odometry=OdometryConfig(voxel_size=1.0, max_range=100.0, min_range=2.0)), UNKNOWN),
        # Defaults: the lowest wide surface is a raised one, 14 % of the points lie well below it.
        (BuildConfig(), "Clearance unknown: the floor estimate is unreliable (14% of the points lie more than 10 cm"),
    ],
)
def test_ouster_two_scans_clearance_is_unknown(shared_real, tmp_path, config, why):
    store = build_datagraph(shared_real / "ouster_os1_ros1mcap" / "test.mcap", tmp_path / "o.datagraph", config).store
    rows = _ask("query-near", str(store), "is the road blocked?", "--node", "0")
    assert rows and all(r["found"] is None and r["answer"].startswith(why) for r in rows), rows[0]["answer"]


@pytest.mark.slow
def test_kitti_poles_are_listed_by_one_node_each(kitti_store):
    store = load_store(kitti_store)
    poles = {}
    for nid, rec in store.nodes.items():
        pts, _ = store.load_points(nid)
        poles[nid] = _poles(measure(pts, rec.position, other_nodes=store.nearby_nodes(nid)))
    assert sum(len(v) for v in poles.values()) >= 3  # the row of posts beside the road
    for nid, mine in poles.items():
        for o in mine:
            # The pole is this node's: nearer its position than any other node's ...
            d = {k: float(np.hypot(*(np.array(o.centre[:2]) - store.nodes[k].position[:2]))) for k in store.nodes}
            assert min(d, key=d.__getitem__) == nid
            # ... and no other node lists a pole there.
            for other, theirs in poles.items():
                if other != nid:
                    gaps = [np.hypot(*(np.array(o.centre[:2]) - t.centre[:2])) for t in theirs]
                    assert not gaps or min(gaps) > 0.5, (nid, other, o.centre)


# --------------------------------------------------------------------------------------------------
# Synthetic: an open area seen from a car's roof, an enclosed corridor


def open_area(*extra):
    """A 40 x 40 m flat road, nothing around it, and ``extra`` primitives on it (floor at -ROOF)."""
    return [box(-20, -20, -ROOF - 0.1, 20, 20, -ROOF), *extra]


def roof_lidar(prims, path, seed=3):
    # HDL-64E-like vertical field (-24.8 deg lowest) on a car: the nearest ground ring is ~3.7 m out.
    return lidar_cloud(prims, path, beams=48, fov=24.8, seed=seed, max_range=10.0)


def test_open_area_seen_from_a_roof_has_unknown_clearance():
    m = measure(roof_lidar(open_area(), [(0.2 * i, 0.0) for i in range(6)]), position=(0.5, 0.0, 0.0))
    assert m.floor_z == pytest.approx(-ROOF, abs=0.05)
    assert m.observed_near is not None and m.observed_near < MIN_OBSERVED
    assert m.clearance_m is None and m.passable is None
    assert m.clearance_unknown == (
        "the floor around the robot is not seen well enough to measure a gap "
        f"({100 * m.observed_near:.0f}% of the area within 3 m observed)"
    )
    assert f"Clearance unknown: {m.clearance_unknown}." in summary_text(m)
    for q in ("Is the road blocked?", "Can the robot get through?", "How narrow is the gap?"):
        text, found, details = answer_question(q, m)
        assert found is None and text == f"Clearance unknown: {m.clearance_unknown}."
        assert details["clearance_m"] is None


def test_enclosed_corridor_with_a_real_gap_answers_its_width():
    w = 1.8
    prims = [
        box(-5, -w / 2, FLOOR - 0.1, 5, w / 2, FLOOR),
        box(-5, -w / 2, FLOOR + ROOM_H, 5, w / 2, FLOOR + ROOM_H + 0.1),
        box(-5, -w / 2 - 0.1, FLOOR, 5, -w / 2, FLOOR + ROOM_H),
        box(-5, w / 2, FLOOR, 5, w / 2 + 0.1, FLOOR + ROOM_H),
        box(0.8, -w / 2, FLOOR, 1.3, -w / 2 + 1.4, FLOOR + 0.8),  # a crate leaving 0.4 m
    ]
    m = measure(lidar_cloud(prims, [(-2.0 + 0.5 * i, 0.0) for i in range(6)], beams=32, fov=22.5, seed=7), (0, 0, 0))
    assert m.observed_near is not None and m.observed_near >= MIN_OBSERVED  # behind the walls is hidden, not unseen
    assert m.clearance_unknown is None
    assert m.clearance_m == pytest.approx(0.4, abs=0.15) and m.passable is False
    text, found, _ = answer_question("Is the corridor blocked?", m)
    assert found is True and f"is {m.clearance_m:.2f} m" in text and "cannot pass" in text


def test_a_pole_between_two_places_of_an_open_area_is_counted_once():
    pole = cylinder(2.6, -2.5, 0.1, -ROOF, -ROOF + 1.5)  # nearer (4, 0) than (0, 0)
    p = roof_lidar(open_area(pole), [(0.5 * i, 0.0) for i in range(9)], seed=5)
    a = measure(p, (0.0, 0.0, 0.0), other_nodes={1: [4.0, 0.0, 0.0]})
    b = measure(p, (4.0, 0.0, 0.0), other_nodes={0: [0.0, 0.0, 0.0]})
    seen = [o for m in (a, b) for o in m.objects if np.hypot(o.centre[0] - 2.6, o.centre[1] + 2.5) < 0.4]
    assert len(seen) == 2  # both snapshots hold the pole ...
    assert _poles(a) == [] and len(_poles(b)) == 1  # ... and only the nearer place counts it
    (handed,) = [o for o in a.objects if np.hypot(o.centre[0] - 2.6, o.centre[1] + 2.5) < 0.4]
    assert handed.in_node_area is False and handed.nearer_node == 1
    assert answer_question("Are there poles?", a)[1] is False
    assert answer_question("Are there poles?", b)[1] is True


def _places(clouds: dict[int, np.ndarray], positions: dict[int, tuple]) -> dict[int, NodeSnapshot]:
    """Places of one store: each its own cloud, the others nearby (their snapshots read on demand)."""
    snaps: dict[int, NodeSnapshot] = {}
    for nid, pts in clouds.items():
        snaps[nid] = NodeSnapshot(
            node_id=nid,
            position=np.array(positions[nid], dtype=float),
            orientation=np.array([0, 0, 0, 1.0]),
            points=pts,
            content_hash=f"cloud {nid}",
            extra={
                "nearby_nodes": {k: list(v) for k, v in positions.items() if k != nid},
                "nearby_snapshot": lambda n: snaps[n],
                "nearby_digest": lambda n: f"cloud {n}",
            },
        )
    return snaps


def test_a_pole_on_the_boundary_of_two_places_is_counted_by_exactly_one():
    """Each place sees the pole's near side, so each measures its centre a few cm nearer itself: judged
    alone, both count it. Judged from the mean of the two centres, which both compute, one does."""
    pole = cylinder(2.0, -2.5, 0.1, -ROOF, -ROOF + 1.5)  # on the bisector of (0, 0) and (4, 0)
    clouds = {
        0: roof_lidar(open_area(pole), [(0.5 * i - 1.0, 0.0) for i in range(5)], seed=5),
        1: roof_lidar(open_area(pole), [(3.0 + 0.5 * i, 0.0) for i in range(5)], seed=6),
    }
    positions = {0: (0.0, 0.0, 0.0), 1: (4.0, 0.0, 0.0)}
    alone = [measure(clouds[n], positions[n], other_nodes={1 - n: positions[1 - n]}) for n in (0, 1)]
    assert [len(_poles(m)) for m in alone] == [1, 1]  # each centre on its own side of the bisector
    backend = BuiltinBackend()
    snaps = _places(clouds, positions)
    owned = {n: backend.measure(snaps[n]) for n in (0, 1)}
    assert sorted(len(_poles(m)) for m in owned.values()) == [0, 1]
    (counter,) = [n for n, m in owned.items() if _poles(m)]
    (handed,) = [o for o in owned[1 - counter].objects if o.shape == "vertical cylinder-like"]
    assert handed.nearer_node == counter
    answers = [backend.answer(snaps[n], "How many poles are there?") for n in (0, 1)]
    assert sorted(len(a.detections) for a in answers) == [0, 1]


# --------------------------------------------------------------------------------------------------
# Real recordings: no confident count of a class the analyst does not measure


@pytest.mark.slow
@pytest.mark.parametrize("question", ["how many cars?", "how many chairs?", "how many rooms?", "how many doors?"])
def test_kitti_counts_of_classes_it_does_not_measure_are_unknown(kitti_store, question):
    *rows, last = _ask("query-all", str(kitti_store), question)
    assert rows and all(r["found"] is None and r["answer"].startswith("Unknown: it counts only") for r in rows)
    assert last["count_text"] == "unknown" and last["aggregate"]["count_unknown"] is True
    assert last["aggregate"]["objects"] == []


@pytest.mark.slow
def test_ouster_answers_nothing_confidently_from_an_unreliable_floor(shared_real, tmp_path):
    # Default settings: the lowest wide surface is a raised one (14 % of the points lie well below it).
    store = build_datagraph(shared_real / "ouster_os1_ros1mcap" / "test.mcap", tmp_path / "o.datagraph").store
    for q in ("is there a person lying on the floor?", "how big is the room?", "how many gas cylinders?"):
        *rows, last = _ask("query-all", str(store), q)
        assert all(r["found"] is None for r in rows), [r["answer"] for r in rows]
        assert last["count_text"] == "unknown"
    *rows, last = _ask("query-all", str(store), "how many cars?")
    assert all(r["found"] is None for r in rows) and last["count_text"] == "unknown"
