"""Keyframes chosen to show the node (issue 28): what a calibrated camera sees of a node's lidar cloud
(``build.cover.in_view``: field of view and occlusion), the greedy cover over a place's images, an
object that keyframes spread in heading and time turn past and the cover keeps in view (a real MCAP of
the simulator's camera messages), and a simulated mission built with the real KISS-ICP both ways."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from datagraph_cli.build.camera import BLUR_RATIO, _Candidate, spread_next
from datagraph_cli.build.cover import CoverChoice, in_view
from datagraph_cli.geometry.camera import CameraGeometry

T0 = 1_700_000_000_000_000_000
MISSION_SCANS = 200  # 40 s of the drive
# The optical frame (z forward, x right, y down) on a lidar whose x is forward, z up.
OPTICAL_IN_LIDAR = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _camera() -> CameraGeometry:
    """A 320 x 240, 90 degree pinhole looking along the robot's x."""
    return CameraGeometry(320, 240, 160.0, 160.0, 159.5, 119.5, "", (), OPTICAL_IN_LIDAR)


def _pose(x: float = 0.0, y: float = 0.0, heading_deg: float = 0.0) -> np.ndarray:
    a = np.radians(heading_deg)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    pose[:2, 3] = x, y
    return pose


def _wall(x: float, y0: float, y1: float, step: float = 0.1) -> np.ndarray:
    """A wall across the view at ``x``, from ``y0`` to ``y1``, 0-1 m high."""
    ys, zs = np.meshgrid(np.arange(y0, y1 + 1e-9, step), np.arange(0.0, 1.0 + 1e-9, step))
    return np.column_stack([np.full(ys.size, x), ys.ravel(), zs.ravel() - 0.5])


def test_a_camera_sees_what_is_in_front_and_not_what_a_nearer_wall_hides():
    near = _wall(2.0, -0.5, 0.5)  # a panel 2 m ahead
    hidden = _wall(5.0, -0.3, 0.3)  # right behind it
    beside = _wall(5.0, 2.0, 3.0)  # to its left, in the picture (45 degrees: atan(3/5) = 31)
    behind = _wall(-3.0, -0.5, 0.5)  # behind the robot
    points = np.vstack([near, hidden, beside, behind])
    seen = in_view(points, _camera(), _pose())
    parts = np.cumsum([0, len(near), len(hidden), len(beside), len(behind)])
    share = [seen[a:b].mean() for a, b in zip(parts, parts[1:])]
    assert share[0] > 0.9 and share[2] > 0.9  # the panel and the wall beside it
    assert share[1] < 0.1  # behind the panel
    assert share[3] == 0.0  # behind the camera
    # turned round, the camera sees only what was behind it
    turned = in_view(points, _camera(), _pose(heading_deg=180.0))
    assert turned[parts[3] :].mean() > 0.9 and not turned[: parts[3]].any()


def _cand(k: int, heading: float = 0.0, sharp: float = 100.0) -> _Candidate:
    return _Candidate(T0 + k * 500_000_000, heading, sharp, None, "jpeg", "cam", 320, 240)  # type: ignore[arg-type]


def test_the_cover_keeps_the_one_image_that_shows_what_no_other_does():
    """Twenty images of a place: nineteen show the same wall, one (the 13th) also shows a room beside
    it. With room for only four candidates, the images that add nothing are not even looked at, and
    the one showing the room is a keyframe; where coverage cannot tell, the spread fills."""
    n = 1000
    wall = np.zeros(n, bool)
    wall[:800] = True
    room = np.zeros(n, bool)
    room[800:] = True
    choice = CoverChoice(2, 4, BLUR_RATIO, spread_next)
    wanted = []
    for k in range(20):
        seen = wall | room if k == 13 else wall.copy()
        if not choice.wants(seen):
            continue
        wanted.append(k)
        choice.offer(_cand(k), seen)
    assert wanted == [0, 1, 2, 3, 13]  # the pool fills, then only the image adding the room is decoded
    chosen = choice.chosen()
    assert len(chosen) == 2
    assert T0 + 13 * 500_000_000 in [c.stamp_ns for c in chosen]


def test_the_cover_refuses_a_blurred_image_even_when_it_shows_the_most():
    seen_all = np.ones(100, bool)
    half = np.zeros(100, bool)
    half[:50] = True
    choice = CoverChoice(1, 3, BLUR_RATIO, spread_next)
    choice.offer(_cand(0, sharp=100.0), half)
    assert choice.blurred(20.0)  # judged against the sharpest so far: never offered
    choice.offer(_cand(1, sharp=20.0), seen_all)  # offered before a sharper one came: refused at the end
    (chosen,) = choice.chosen()
    assert chosen.stamp_ns == T0


def _turning_camera_log(path, camera) -> None:
    """A real MCAP of the simulator's camera messages: 20 JPEGs at 2 Hz (all the same picture, so
    equally sharp), its CameraInfo, and /tf_static chaining the lidar frame to the optical frame."""
    from mcap_ros2.writer import Writer

    from datagraph_cli.sim import camera as sim_camera

    rng = np.random.default_rng(0)
    jpeg = sim_camera.jpeg_bytes(rng.integers(0, 255, (camera.height, camera.width, 3), dtype=np.uint8))
    with path.open("wb") as f:
        w = Writer(f)
        schemas = {
            t: w.register_msgdef(t, sim_camera.msgdef(t))
            for t in ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo", "tf2_msgs/msg/TFMessage")
        }
        tf = sim_camera.static_transforms(T0, "velodyne", camera)
        w.write_message("/tf_static", schemas["tf2_msgs/msg/TFMessage"], tf, log_time=T0)
        info = sim_camera.camera_info_message(T0, camera)
        w.write_message(sim_camera.INFO_TOPIC, schemas["sensor_msgs/msg/CameraInfo"], info, log_time=T0)
        for k in range(20):
            stamp = T0 + k * 500_000_000
            msg = sim_camera.compressed_image_message(stamp, sim_camera.FRAME_ID, jpeg)
            w.write_message(sim_camera.TOPIC, schemas["sensor_msgs/msg/CompressedImage"], msg, log_time=stamp)
        w.finish()


def _panel(bearing_deg: float, distance: float, width: float) -> np.ndarray:
    """A panel facing the robot at the origin, ``width`` m wide and 1 m high, its points 0.1 m apart."""
    a = np.radians(bearing_deg)
    along = np.arange(-width / 2, width / 2 + 1e-9, 0.1)
    up = np.arange(-0.5, 0.5 + 1e-9, 0.1)
    s, z = np.meshgrid(along, up)
    x = distance * np.cos(a) - s * np.sin(a)
    y = distance * np.sin(a) + s * np.cos(a)
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()])


@pytest.mark.parametrize("choice", ["spread", "cover"])
def test_a_calibrated_camera_keeps_in_view_what_the_spread_turns_past(tmp_path, choice):
    """The robot turns on the spot through 171 degrees in 10 s, its 40-degree camera taking 20 images.
    The node's lidar cloud holds a wall ahead (bearing 0) and a box at bearing 63 degrees. Spread in
    heading and time, the four keyframes look at 0, 36, 90 and 171 degrees: the box is whole in none
    of them. Chosen to show the node's cloud, one of them shows the box whole (the old choice fails this)."""
    from datagraph_cli.build.camera import CameraConfig, collect_keyframes
    from datagraph_cli.io.logs import open_log
    from datagraph_cli.io.ply import write_ply
    from datagraph_cli.sim.camera import TOPIC, PinholeCamera

    camera = PinholeCamera(hfov_deg=40.0)
    _turning_camera_log(tmp_path / "cam.mcap", camera)
    stamps = np.array([T0 + k * 50_000_000 for k in range(201)])  # the trajectory, at 20 Hz
    poses = np.array([_pose(heading_deg=18.0 * (t - T0) / 1e9) for t in stamps])
    box_bearing, box_width, box_distance = 63.0, 0.6, 3.0
    store = tmp_path / "store"
    (store / "nodes").mkdir(parents=True)
    write_ply(
        store / "nodes" / "0.ply", np.vstack([_panel(0.0, 3.0, 1.0), _panel(box_bearing, box_distance, box_width)])
    )
    place = SimpleNamespace(id=0, visits=[[T0, T0 + 10_000_000_000]], final_pose=None, pose=np.eye(4))
    config = CameraConfig(keyframes=4, choice=choice)
    with open_log(tmp_path / "cam.mcap") as reader:
        res = collect_keyframes(
            reader,
            [TOPIC],
            config,
            stamps,
            poses,
            [place],
            store,
            lidar_frame="velodyne",
            clouds=[store / "nodes/0.ply"],
        )
    assert res.topics[0].choice == choice
    headings = [np.degrees(np.arctan2(k.pose[1, 0], k.pose[0, 0])) for k in res.keyframes[0]]
    assert len(headings) == 4
    half = camera.hfov_deg / 2 - np.degrees(np.arctan2(box_width / 2, box_distance))  # the box whole in view
    shows_box = [abs(h - box_bearing) < half for h in headings]
    if choice == "spread":
        assert np.allclose(sorted(headings), [0.0, 36.0, 90.0, 171.0], atol=0.5) and not any(shows_box)
    else:
        assert any(shows_box), f"no keyframe shows the box (headings {headings})"
        assert any(abs(h) < half for h in headings)  # nor is the wall ahead lost for it


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    """The first 40 s of a simulated 8-room mixed building (seed 5) with its camera (2 Hz, its
    CameraInfo and /tf_static), built twice with the real KISS-ICP: keyframes by spread, and by cover;
    each store's image coverage judged by the simulator's own camera model (``eval.coverage``)."""
    from datagraph_cli.build.camera import CameraConfig
    from datagraph_cli.build.pipeline import BuildConfig, build_datagraph
    from datagraph_cli.eval.coverage import image_coverage
    from datagraph_cli.eval.truth import load_truth, read_scene
    from datagraph_cli.graph.store import load_store
    from datagraph_cli.sim.simulate import simulate_log

    d = tmp_path_factory.mktemp("cover")
    log = d / "mission.mcap"
    simulate_log(log, rooms=8, seed=5, layout="mixed", max_scans=MISSION_SCANS, camera=True)
    out = {}
    for choice in ("spread", "cover"):
        path = d / f"{choice}.datagraph"
        build_datagraph(log, path, config=BuildConfig(camera=CameraConfig(choice=choice)))
        store = load_store(path)
        truth = load_truth(store)
        out[choice] = SimpleNamespace(store=store, coverage=image_coverage(store, truth, read_scene(truth.scene_path)))
    return out


@pytest.mark.slow
def test_on_a_simulated_mission_the_cover_shows_as_much_as_the_spread(mission):
    """As many photographs either way, of the same nodes seeing the same objects; the cover's show
    at least as many of those objects (on this short drive both show 23 of the 27: the misses are
    behind the forward camera in every image of their nodes)."""
    spread, cover = mission["spread"].coverage, mission["cover"].coverage
    assert spread.keyframes == cover.keyframes
    assert spread.seen == cover.seen
    assert cover.covered >= spread.covered


@pytest.mark.slow
def test_the_store_says_how_its_keyframes_were_chosen(mission):
    (topic,) = mission["cover"].store.data.graph.camera.topics
    assert topic.choice == "cover"
    assert topic.judged is not None and 0 < topic.judged < topic.placed  # some images left out by their pose
    (spread,) = mission["spread"].store.data.graph.camera.topics
    assert (spread.choice, spread.judged) == ("spread", spread.placed)
