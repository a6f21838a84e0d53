"""A camera's calibration and extrinsic (issue 28): CameraInfo and /tf_static read from every log form
with the real writers, the lidar->camera chain, --camera-extrinsic, the projection, and detections a
"vision" fake points at in a photograph placed at the lidar points that pixel shows."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from datagraph_cli.build.extrinsic import camera_model, chain, check_extrinsic, parse_extrinsic
from datagraph_cli.geometry.camera import CameraGeometry, place_at_pixel, transform_matrix
from datagraph_cli.graph.store import load_store
from datagraph_cli.io.camera_info import StaticTransform, image_namespace, info_topic_for
from datagraph_cli.io.logs import open_log

T0 = 1_700_000_000_000_000_000
OPTICAL = (-0.5, 0.5, -0.5, 0.5)  # x forward, y left, z up -> z forward, x right, y down
K = [500.0, 0.0, 319.5, 0.0, 490.0, 239.5, 0.0, 0.0, 1.0]
D = [-0.1, 0.01, 0.001, -0.002, 0.0]
# base_link -> lidar (up 0.4 m); base_link -> cam_link (0.2 ahead, 0.1 left, 0.3 up) -> cam_optical
TFS = [
    ("base_link", "lidar", (0.0, 0.0, 0.4), (0.0, 0.0, 0.0, 1.0)),
    ("base_link", "cam_link", (0.2, 0.1, 0.3), (0.0, 0.0, math.sin(0.1), math.cos(0.1))),  # yawed 0.2 rad left
    ("cam_link", "cam_optical", (0.0, 0.0, 0.0), OPTICAL),
]


def _expected_lidar_camera() -> np.ndarray:
    T = {c: transform_matrix(t, q) for _, c, t, q in TFS}
    return np.linalg.inv(T["lidar"]) @ T["cam_link"] @ T["cam_optical"]


# -- every log form, with the real writers ----------------------------------------------------------


def _ros_messages(ts, ros1: bool):
    """(topic, msgtype, stamp, message) for: a CameraInfo on /cam/front/camera_info (the ROS pairing),
    one on /side_calibration (paired by frame_id only), and one /tf_static."""
    T = ts.types

    def header(frame: str, k: int = 0):
        st = T["builtin_interfaces/msg/Time"](sec=T0 // 10**9, nanosec=k)
        return T["std_msgs/msg/Header"](
            **({"seq": k} if ros1 else {}), stamp=st, frame_id=("/" if ros1 else "") + frame
        )

    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    names = ("D", "K", "R", "P") if ros1 else ("d", "k", "r", "p")

    def info(frame: str, k: list[float], d: list[float]):
        mats = dict(zip(names, [np.array(d), np.array(k), np.eye(3).ravel(), np.zeros(12)]))
        return T["sensor_msgs/msg/CameraInfo"](
            header=header(frame),
            height=480,
            width=640,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **mats,
        )

    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    tfs = [
        T["geometry_msgs/msg/TransformStamped"](
            header=header(p),
            child_frame_id=("/" if ros1 else "") + c,
            transform=T["geometry_msgs/msg/Transform"](
                translation=V(x=t[0], y=t[1], z=t[2]), rotation=Q(x=q[0], y=q[1], z=q[2], w=q[3])
            ),
        )
        for p, c, t, q in TFS
    ]
    yield "/tf_static", "tf2_msgs/msg/TFMessage", T0, T["tf2_msgs/msg/TFMessage"](transforms=tfs)
    for k in range(3):
        yield "/cam/front/camera_info", "sensor_msgs/msg/CameraInfo", T0 + k, info("cam_optical", K, D)
        yield (
            "/side_calibration",
            "sensor_msgs/msg/CameraInfo",
            T0 + k,
            info("side_optical", [300.0, 0, 320, 0, 300.0, 240, 0, 0, 1], []),
        )


def _typestore(ros1: bool):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


def _write_ros2_mcap(path: Path) -> None:
    from mcap_ros2.writer import Writer

    ts = _typestore(False)
    with path.open("wb") as f:
        w = Writer(f)
        schemas = {}
        for topic, msgtype, stamp, msg in _ros_messages(ts, False):
            if msgtype not in schemas:
                schemas[msgtype] = w.register_msgdef(msgtype, ts.generate_msgdef(msgtype, ros_version=2)[0])
            w.write_message(topic, schemas[msgtype], _as_dict(msg), log_time=stamp)
        w.finish()


def _as_dict(msg):
    """A rosbags message as the mcap_ros2 writer's nested dict."""
    from dataclasses import fields, is_dataclass

    if is_dataclass(msg):
        return {f.name: _as_dict(getattr(msg, f.name)) for f in fields(msg) if f.name != "__msgtype__"}
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, list):
        return [_as_dict(m) for m in msg]
    return msg


def _write_ros1_bag(path: Path) -> None:
    from logwriters import write_ros1_messages

    ts = _typestore(True)
    write_ros1_messages(path, ts, _ros_messages(ts, True))


def _write_ros2_bag(path: Path) -> None:
    from logwriters import write_ros2_messages

    ts = _typestore(False)
    write_ros2_messages(path, ts, _ros_messages(ts, False))


WRITERS = {
    "ros2_mcap": (_write_ros2_mcap, "log.mcap"),
    "ros1_bag": (_write_ros1_bag, "log.bag"),
    "ros2_bag": (_write_ros2_bag, "bag"),
}


@pytest.mark.parametrize("form", sorted(WRITERS))
def test_camera_info_and_tf_static_from_every_log_form(tmp_path, form):
    """The CameraInfo paired by ROS's convention (and, failing that, by frame_id), and the lidar ->
    optical-frame chain of /tf_static (up to base_link, down through the camera's link)."""
    write, name = WRITERS[form]
    write(tmp_path / name)
    with open_log(tmp_path / name) as reader:
        info, why = reader.camera_info("/cam/front/image_raw/compressed", "cam_optical")
        assert why == "" and info is not None
        assert info.topic == "/cam/front/camera_info" and info.frame_id == "cam_optical"
        assert (info.width, info.height, info.distortion_model) == (640, 480, "plumb_bob")
        assert np.allclose(info.k, K) and np.allclose(info.d, D)
        side, _ = reader.camera_info("/side/image", "/side_optical")  # no /side/camera_info: by frame
        assert side is not None and side.topic == "/side_calibration" and side.k[0] == 300.0
        none, why = reader.camera_info("/rear/image", "rear_optical")
        assert none is None and "/rear/camera_info" in why
        transforms = reader.static_transforms()
    assert [(t.parent, t.child) for t in transforms] == [(p, c) for p, c, *_ in TFS]
    T, frames = chain(transforms, "lidar", "/cam_optical")
    assert frames == ["lidar", "base_link", "cam_link", "cam_optical"]
    assert np.allclose(T, _expected_lidar_camera(), atol=1e-9)


def test_ros_pairing_of_image_and_info_topics():
    assert image_namespace("/cam/front/image_raw/compressed") == "/cam/front"
    assert info_topic_for("/camera/front/image/compressed") == "/camera/front/camera_info"
    assert info_topic_for("/cam/image_rect_color") == "/cam/camera_info"
    assert info_topic_for("/image_raw") == "/camera_info"


# -- the extrinsic: chained, given, or missing and said ----------------------------------------------


def test_a_chain_uses_each_transform_either_way_and_a_missing_one_is_said():
    tfs = [StaticTransform(p, c, t, q) for p, c, t, q in TFS]
    T, _ = chain(tfs, "cam_optical", "lidar")  # the other way round: the inverse
    assert np.allclose(T, np.linalg.inv(_expected_lidar_camera()))
    assert chain(tfs, "lidar", "nowhere") is None
    model = camera_model("/cam/image", "thermal", "lidar", None, tfs, {})
    assert model.extrinsic is None
    assert any("no chain from lidar to thermal" in n for n in model.notes)
    assert any("no CameraInfo" in n for n in model.notes)
    given = camera_model("/cam/image", "cam_optical", "lidar", None, tfs, {"/cam/image": (1, 2, 3, 0, 0, 0, 1)})
    assert given.extrinsic is not None and given.extrinsic.source == "option"
    assert np.allclose(given.extrinsic.T[:3, 3], [1, 2, 3])  # the option wins over /tf_static
    assert camera_model("/cam/image", "cam_optical", "lidar", None, [], {}).notes[-1].endswith("--camera-extrinsic")


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("/cam=1,2,3", "seven numbers"),
        ("1,2,3,0,0,0,1", "is not TOPIC="),
        ("/cam=a,b,c,0,0,0,1", "seven numbers"),
        ("/cam=0,0,0,0,0,0,2", "not a unit quaternion"),
        ("/cam=0,0,nan,0,0,0,1", "finite"),
        ("/cam=500,0,0,0,0,0,1", "from the lidar"),
    ],
)
def test_a_bad_camera_extrinsic_is_named(text, problem):
    with pytest.raises(ValueError, match=problem):
        parse_extrinsic(text)


def test_a_camera_extrinsic_is_read_and_normalised():
    topic, v = parse_extrinsic("/a/b=c/image=0.1,0,-0.08,-0.5,0.5,-0.5,0.5004")
    assert topic == "/a/b=c/image"  # the last '=' splits: a topic may hold one
    assert math.isclose(math.sqrt(sum(x * x for x in v[3:])), 1.0)
    assert check_extrinsic([0, 0, 0, 0, 0, 0, 1]) == (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


# -- projecting ---------------------------------------------------------------------------------


class _Info:
    def __init__(self, k=K, d=D, model="plumb_bob", p=(), size=(640, 480)):
        self.k, self.d, self.distortion_model, self.p = list(k), list(d), model, list(p)
        self.width, self.height = size


class _Extrinsic:
    def __init__(self, t=(0.0, 0.0, 0.0), q=OPTICAL):
        self.translation, self.rotation = t, q


def test_projection_follows_the_pinhole_and_plumb_bob():
    """A point ahead of a forward camera at the lidar lands where the pinhole and the radial-tangential
    model put it; at half the size, at half the pixel (centre to centre)."""
    cam = CameraGeometry.of(_Info(), _Extrinsic())
    assert isinstance(cam, CameraGeometry)
    pose = transform_matrix((2.0, 1.0, 0.5), (0, 0, math.sin(0.25), math.cos(0.25)))  # robot yawed 0.5 rad
    local = np.array([4.0, 0.6, -0.3])  # in the lidar frame: ahead, left, below
    world = pose[:3, :3] @ local + pose[:3, 3]
    uv, depth, ok = cam.project(world[None], pose)
    x, y = -local[1] / local[0], -local[2] / local[0]
    k1, k2, p1, p2, k3 = D
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd, yd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    assert ok[0] and math.isclose(depth[0], 4.0)
    assert np.allclose(uv[0], [500 * xd + 319.5, 490 * yd + 239.5])
    half = cam.at_size(320, 240)
    assert isinstance(half, CameraGeometry)
    uv2, _, _ = half.project(world[None], pose)
    assert np.allclose(uv2[0], (uv[0] + 0.5) / 2 - 0.5)
    assert isinstance(cam.at_size(320, 320), str)  # another aspect: not this camera's image
    behind = pose[:3, :3] @ np.array([-3.0, 0, 0]) + pose[:3, 3]
    assert not cam.project(behind[None], pose)[2][0]


def test_a_camera_without_calibration_or_extrinsic_or_known_model_says_why():
    assert "no CameraInfo" in CameraGeometry.of(None, _Extrinsic())
    assert "extrinsic" in CameraGeometry.of(_Info(), None)
    assert "'kannala'" in CameraGeometry.of(_Info(model="kannala"), _Extrinsic())
    pinhole = CameraGeometry.of(_Info(model="kannala", d=[0, 0, 0]), _Extrinsic())  # all-zero: no distortion
    assert isinstance(pinhole, CameraGeometry) and pinhole.model == ""
    rect = CameraGeometry.of(_Info(p=[400, 0, 300, 0, 0, 400, 200, 0, 0, 0, 1, 0]), _Extrinsic(), rectified=True)
    assert isinstance(rect, CameraGeometry) and (rect.fx, rect.cx, rect.model) == (400, 300, "")


def test_a_pixel_is_placed_on_the_nearest_surface_along_its_ray():
    """A box 3 m ahead in front of a wall 6 m ahead: its pixels give the box's face, a pixel beside
    it the wall; a stray point in front does not count."""
    cam = CameraGeometry.of(_Info(d=[]), _Extrinsic())
    assert isinstance(cam, CameraGeometry)
    g = np.mgrid[-2:2:0.05, -1:1.5:0.05].reshape(2, -1).T
    wall = np.column_stack([np.full(len(g), 6.0), g])
    box = np.mgrid[-0.3:0.3:0.05, -0.5:0.5:0.05].reshape(2, -1).T
    face = np.column_stack([np.full(len(box), 3.0), box[:, 0] + 0.5, box[:, 1]])  # 0.5 m to the left
    stray = np.array([[1.0, 0.5, 0.0]])
    pts = np.vstack([wall, face, stray])
    pose = np.eye(4)
    u, v = cam.project(np.array([[3.0, 0.5, 0.0]]), pose)[0][0]
    on_box = place_at_pixel(pts, pose, cam, u, v)
    assert on_box.position is not None and abs(on_box.position[0] - 3.0) < 0.05 and abs(on_box.position[1] - 0.5) < 0.1
    u, v = cam.project(np.array([[6.0, -1.5, 0.0]]), pose)[0][0]
    on_wall = place_at_pixel(pts, pose, cam, u, v)
    assert on_wall.position is not None and abs(on_wall.position[0] - 6.0) < 0.05
    assert place_at_pixel(pts, pose, cam, 5.0, 5.0).position is None  # top left: nothing there


# -- end to end: simulate --camera, build, a vision fake points at a pixel ---------------------------


@pytest.fixture(scope="module")
def sim_store(tmp_path_factory):
    """A simulated 6-room drive with a camera, its CameraInfo and /tf_static (real MCAP writer, real
    KISS-ICP build)."""
    from datagraph_cli import build_datagraph
    from datagraph_cli.sim.simulate import simulate_log

    d = tmp_path_factory.mktemp("camgeo")
    sim = simulate_log(d / "cam.mcap", rooms=6, seed=3, max_scans=120, camera=True, camera_rate_hz=2.0)
    result = build_datagraph(sim.log_path, d / "cam.datagraph")
    return sim, result


@pytest.mark.slow
def test_the_store_keeps_the_cameras_calibration_and_extrinsic(sim_store):
    from datagraph_cli.sim.camera import PinholeCamera

    sim, result = sim_store
    assert not [w for w in result.warnings if "camera" in w]
    topic = json.loads((result.store / "graph.json").read_text())["graph"]["camera"]["topics"][0]
    cam = PinholeCamera()
    fx, fy, cx, cy = cam.intrinsics()
    assert topic["info"]["topic"] == "/camera/front/camera_info"
    assert np.allclose(topic["info"]["k"], [fx, 0, cx, 0, fy, cy, 0, 0, 1])
    ext = topic["extrinsic"]
    assert (ext["source"], ext["parent_frame"], ext["child_frame"]) == ("tf_static", "velodyne", "camera_front")
    assert ext["chain"] == ["velodyne", "base_link", "camera_front_link", "camera_front"]
    assert np.allclose(ext["translation"], cam.mount, atol=1e-6)
    assert np.allclose(ext["rotation"], OPTICAL, atol=1e-6)
    assert topic["notes"] == []
    # info says whether what a model points at in the photographs can be placed by the lidar.
    (status,) = load_store(result.store).info().cameras
    assert (status.topic, status.calibrated, status.extrinsic) == (topic["topic"], True, "tf_static")
    assert status.choice == topic["choice"] == "cover"  # calibrated, with an extrinsic: chosen by what it shows
    assert status.keyframes == topic["keyframes"] > 0


@pytest.mark.slow
def test_info_says_a_camera_without_calibration_cannot_place_what_is_pointed_at(sim_store, tmp_path):
    import subprocess
    import sys

    _, result = sim_store
    copy = tmp_path / "nocal.datagraph"
    shutil.copytree(result.store, copy)
    graph = json.loads((copy / "graph.json").read_text())
    graph["graph"]["camera"]["topics"][0]["info"] = None  # as a log without CameraInfo builds it
    (copy / "graph.json").write_text(json.dumps(graph))
    r = subprocess.run([sys.executable, "-m", "datagraph_cli", "info", str(copy)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (line,) = [row for row in r.stdout.splitlines() if row.startswith("camera\t")]
    topic = graph["graph"]["camera"]["topics"][0]
    assert line == (
        f"camera\t{topic['topic']}: {topic['keyframes']} keyframes, chosen to show the lidar cloud, no CameraInfo, "
        "extrinsic from /tf_static "
        "(what a model points at keeps the node's position)"
    )
    info = json.loads(
        subprocess.run([sys.executable, "-m", "datagraph_cli", "info", str(copy), "--json"], capture_output=True).stdout
    )
    assert info["cameras"] == [
        {
            "topic": topic["topic"],
            "keyframes": topic["keyframes"],
            "calibrated": False,
            "extrinsic": "tf_static",
            "choice": "cover",
        }
    ]


def _ask_pointing(store, label: str, rgb):
    from fake_lmm import FakeLMM

    from datagraph_cli.ask.queries import Asking, query_all
    from datagraph_cli.backends.openai import OpenAIBackend

    with FakeLMM() as srv:
        srv.vision, srv.vision_tolerance, srv.vision_point = (label, rgb), 40, True
        backend = OpenAIBackend(srv.url, "vision-fake", max_retries=0)
        asking = Asking(backend=backend, cache=None, concurrency=2)
        try:
            res = query_all(store, f"is there a {label}?", asking)
        finally:
            asking.close()
            backend.close()
    assert not [r.error for r in res.answers if r.error]
    return [(r.node, d) for r in res.answers for d in r.detections]


def _box_distance(objects: list[dict], p) -> float:
    """How far the point ``p`` is from the nearest of the objects' boxes (0 inside one), m."""
    p = np.asarray(p, dtype=float)
    out = []
    for o in objects:
        c, h = np.asarray(o["center"]), np.asarray(o["size"]) / 2  # the scene's boxes are axis-aligned here
        out.append(float(np.linalg.norm(np.maximum(np.abs(p - c) - h, 0.0))))
    return min(out)


@pytest.mark.slow
def test_a_detection_pointed_at_in_a_photograph_is_placed_at_the_lidar_points_there(sim_store, tmp_path):
    """The fake finds a colour (a gas cylinder's green, a person's red) in the photographs and points
    at its middle pixel. Each detection lands on that object's box in the ground truth (the lidar
    points along the pixel's ray, through the stored calibration and /tf_static extrinsic), metres
    from its node; a camera turned the wrong way would not put it there; and a store without the
    calibration keeps the node's position, saying why."""
    import shutil
    from dataclasses import replace

    from datagraph_cli.backends.openai import photo_detection
    from datagraph_cli.backends.payload import CameraView
    from datagraph_cli.graph.store import load_store
    from datagraph_cli.sim.camera import LABEL_COLOURS

    sim, result = sim_store
    store = load_store(result.store)
    scene = json.loads(sim.scene_path.read_text())
    assert abs(scene["frames"]["T_world_first_scan"][0][1]) < 1e-3  # first-scan axes ~ world axes: boxes aligned
    placed = []
    for label, key in (("gas cylinder", "gas_cylinder"), ("person", "person_lying")):
        objects = [o for o in scene["objects"] if o["label"] == key]
        for node, d in _ask_pointing(store, label, LABEL_COLOURS[key]):
            assert d.placed_by == "lidar", d.placement
            assert d.image and d.image.startswith(f"nodes/{node:05d}_camera_front_") and d.pixel is not None
            assert "lidar points" in d.placement
            miss = _box_distance(objects, d.position)
            assert miss < 0.2, f"node {node}: {label} placed {miss:.2f} m from every {key}"
            assert np.linalg.norm(np.array(d.position[:2]) - np.array(store.nodes[node].position[:2])) > 1.0
            placed.append((node, d, objects))
    assert len(placed) >= 3

    # the same pixels through a camera yawed 90 degrees (a wrong extrinsic) land elsewhere, or nowhere
    yaw = transform_matrix((0, 0, 0), (0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)))
    for node, d, objects in placed:
        snap = store.snapshot(node)
        kf = next(k for k in snap.images if k.file == d.image)
        wrong = replace(kf, geometry=replace(kf.geometry, T_lidar_camera=yaw @ kf.geometry.T_lidar_camera))
        photo = CameraView("camera camera_front 0", kf.width, kf.height, b"", "", wrong)
        moved = photo_detection("x", {"image": photo.name, "pixel": d.pixel}, [photo], snap, snap.points)
        assert not isinstance(moved, str)
        assert moved.by == "node" or _box_distance(objects, moved.position) > 0.3

    copy = tmp_path / "nocal.datagraph"
    shutil.copytree(result.store, copy)
    graph = json.loads((copy / "graph.json").read_text())
    graph["graph"]["camera"]["topics"][0]["info"] = None  # as a log without CameraInfo builds it
    (copy / "graph.json").write_text(json.dumps(graph))
    bare = load_store(copy)
    kept = _ask_pointing(bare, "gas cylinder", LABEL_COLOURS["gas_cylinder"])
    assert kept
    for node, d in kept:
        assert d.placed_by == "node" and d.position == list(bare.nodes[node].position)
        assert "kept the node's position" in d.placement and "CameraInfo" in d.placement


def test_build_camera_extrinsic_on_the_command_line(tmp_path):
    """--camera-extrinsic wins over /tf_static and is stored as given; a bad one, or one naming a
    topic that is no camera read, is one line, exit 2, and no store."""
    import subprocess
    import sys

    from datagraph_cli.sim.simulate import simulate_log

    sim = simulate_log(tmp_path / "cam.mcap", rooms=6, seed=3, max_scans=20, camera=True)
    exe = [sys.executable, "-m", "datagraph_cli", "build", str(sim.log_path), "-q", "--json"]
    topic = "/camera/front/image/compressed"
    for bad, said in (
        (f"{topic}=1,2,3", "--camera-extrinsic: "),
        (f"{topic}=0,0,0,0,0,0,3", "not a unit quaternion"),
        ("/nope=0,0,0,0,0,0,1", "--camera-extrinsic names /nope, which is not a camera topic read"),
    ):
        out = tmp_path / "bad.datagraph"
        done = subprocess.run([*exe, "-o", str(out), "--camera-extrinsic", bad], capture_output=True, text=True)
        assert done.returncode == 2, done.stderr
        assert said in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert not out.exists()
    out = tmp_path / "given.datagraph"
    given = f"{topic}=0.3,0.0,0.1,-0.5,0.5,-0.5,0.5"
    done = subprocess.run([*exe, "-o", str(out), "--camera-extrinsic", given], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    ext = json.loads((out / "graph.json").read_text())["graph"]["camera"]["topics"][0]["extrinsic"]
    assert ext["source"] == "option" and ext["translation"] == [0.3, 0.0, 0.1]
    assert ext["parent_frame"] == "velodyne" and ext["child_frame"] == "camera_front"


def test_older_records_load_and_a_photo_detection_survives_the_cache_and_answers_file():
    from datagraph_cli.formats.answers import NodeRow
    from datagraph_cli.formats.graph import CameraTopicRecord
    from datagraph_cli.types import Detection

    old = CameraTopicRecord.model_validate({"topic": "/cam/image", "camera": "cam", "images": 3})
    assert (old.info, old.extrinsic, old.notes) == (None, None, [])
    d = Detection(
        "person",
        [1.0, 2.0, 0.3],
        None,
        0.8,
        "red",
        "nodes/00003_cam_1.jpg",
        [120.0, 88.5],
        "lidar",
        "9 lidar points 4.0 m along the pixel's ray",
    )
    back = Detection.from_json(json.loads(json.dumps(d.to_json())))
    assert back == d
    row = NodeRow.model_validate({"node": 3, "detections": [d.to_json()]})
    assert row.detections[0].placed_by == "lidar" and row.detections[0].pixel == (120.0, 88.5)
    plain = Detection("chair", [0.0, 0.0, 0.0]).to_json()
    assert "image" not in plain and "placed_by" not in plain  # answers without photographs: as before


# -- image coverage in the eval -----------------------------------------------------------------------


def test_an_object_is_in_the_picture_only_when_nothing_stands_between():
    """The simulator's camera model counts the rays ending on each object: a cylinder 3 m ahead is in
    the picture, the same behind a wall is not, nor one behind the camera."""
    from datagraph_cli.sim.building import Scene
    from datagraph_cli.sim.camera import CameraRenderer, PinholeCamera
    from datagraph_cli.sim.drive import pose_matrix
    from datagraph_cli.sim.raycast import RayCaster

    scene = Scene()
    scene.box((-8, -5, 0), (-7.9, 5, 3))
    scene.box((7.9, -5, 0), (8, 5, 3))
    scene.box((-8, -5, 0), (8, -4.9, 3))
    scene.box((-8, 4.9, 0), (8, 5, 3))
    scene.box((4.0, -3, 0), (4.1, 3, 3))  # a wall 4 m ahead
    for x in (3.0, 5.0, -3.0):  # ahead, behind the wall, behind the camera
        scene.box((x - 0.15, -0.15, 0), (x + 0.15, 0.15, 1.2), 120)
        scene.label("gas_cylinder", (x - 0.15, -0.15, 0), (x + 0.15, 0.15, 1.2), None)
    scene.freeze()
    renderer = CameraRenderer(scene, RayCaster(scene), PinholeCamera())
    rays = renderer.visible(pose_matrix(np.array([0.0, 0.0, 0.6]), 0.0, 0.0, 0.0), step=4)
    assert rays[0] >= 10 and rays[1] == 0 and rays[2] == 0


@pytest.mark.slow
def test_eval_reports_image_coverage_of_a_store_with_keyframes(sim_store, tmp_path):
    import shutil

    from datagraph_cli.ask.queries import Asking
    from datagraph_cli.eval.coverage import image_coverage
    from datagraph_cli.eval.questions import parse_questions
    from datagraph_cli.eval.reference import ConstantBackend
    from datagraph_cli.eval.report import markdown
    from datagraph_cli.eval.run import evaluate
    from datagraph_cli.eval.truth import SEEN_POINTS, load_truth, read_scene
    from datagraph_cli.graph.store import load_store

    sim, result = sim_store
    store = load_store(result.store)
    truth = load_truth(store, sim.scene_path)
    qs = parse_questions([{"wording": "any gas cylinder?", "labels": ["gas_cylinder"], "kind": "near"}])
    report = evaluate(store, Asking(ConstantBackend(True)), qs, truth=truth)
    cov = report.to_json()["image_coverage"]
    seen = [o for o in truth.objects if any(c.get(o.index, 0) >= SEEN_POINTS for c in truth.points_in.values())]
    assert cov["objects_seen"] == len(seen) > 0
    assert cov["keyframes"] == result.keyframes
    assert cov["objects_in_keyframes"] == len(seen) - len(cov["missed_objects"])
    assert 0.3 < cov["coverage"] <= 1.0
    assert sum(v["seen"] for v in cov["by_label"].values()) == len(seen)
    # the gas cylinders the vision fake finds green in a node's photographs are in its keyframes
    assert cov["by_label"]["gas_cylinder"]["in_keyframes"] >= 1
    assert "- image coverage: " in markdown(report)

    copy = tmp_path / "nokf.datagraph"
    shutil.copytree(result.store, copy)
    graph = json.loads((copy / "graph.json").read_text())
    for n in graph["nodes"]:
        n["keyframes"] = []
    (copy / "graph.json").write_text(json.dumps(graph))
    bare = load_store(copy)
    assert image_coverage(bare, load_truth(bare, sim.scene_path), read_scene(sim.scene_path)) is None
