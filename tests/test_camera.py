"""Camera images as node data (issue 28): reading Image/CompressedImage from every log form with the
real writers, choosing keyframes, the simulator's camera, and asking with images through a local
"vision" fake that decides from the pixels it is sent."""

from __future__ import annotations

import hashlib
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from datagraph_cli.build.camera import KeyframeChoice, _Candidate, camera_names
from datagraph_cli.io.images import COMPRESSED_IMAGE, IMAGE, raw_pixels, sharpness
from datagraph_cli.io.logs import open_log

T0 = 1_700_000_000_000_000_000


def _pattern(h: int = 24, w: int = 32) -> np.ndarray:
    """A deterministic RGB test image: horizontal red ramp, vertical green ramp, blue checker."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), ((x // 4 + y // 4) % 2) * 255], axis=-1).astype(np.uint8)


def _encoded(kind: str, rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, "JPEG" if kind == "jpeg" else "PNG", quality=95)
    return buf.getvalue()


# One message of each kind: (topic, msgtype, fields as a dict), the pixels a reader must give back.
def _messages() -> list[tuple[str, str, dict, np.ndarray, int]]:
    rgb = _pattern()
    h, w = rgb.shape[:2]
    mono16 = (np.arange(h * w, dtype=np.uint16).reshape(h, w) * 40 + 1000).astype(np.uint16)
    lo, hi = np.percentile(mono16[mono16 > 0].astype(np.float32), [0.5, 99.5])
    want16 = np.clip((mono16.astype(np.float32) - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    gray = rgb[:, :, 0]
    raw = [
        ("/cam/rgb", "rgb8", rgb.tobytes(), 3 * w, rgb, 0),
        ("/cam/bgr", "bgr8", rgb[:, :, ::-1].tobytes(), 3 * w, rgb, 0),
        ("/cam/mono", "mono8", gray.tobytes(), w, gray, 0),
        ("/cam/depth", "mono16", mono16.tobytes(), 2 * w, want16, 1),
    ]
    out = []
    for topic, enc, data, step, want, tol in raw:
        fields = {"height": h, "width": w, "encoding": enc, "is_bigendian": 0, "step": step, "data": data}
        out.append((topic, IMAGE, fields, want, tol))
    for kind in ("jpeg", "png"):
        data = _encoded(kind, rgb)
        want = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))  # JPEG: as it decodes, lossy
        fields = {"format": kind, "data": data}
        out.append((f"/cam/{kind}/compressed", COMPRESSED_IMAGE, fields, want, 0))
    assert np.abs(out[-2][3].astype(int) - rgb).mean() < 30  # the JPEG is still the pattern (4 px checker: lossy)
    return out


def _write_ros2_mcap(path: Path, msgs) -> None:
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with path.open("wb") as f:
        w = Writer(f)
        schemas = {t: w.register_msgdef(t, ts.generate_msgdef(t, ros_version=2)[0]) for t in (IMAGE, COMPRESSED_IMAGE)}
        for k in range(3):
            for topic, msgtype, fields, *_ in msgs:
                stamp = T0 + k * 100_000_000
                header = {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": "cam"}
                w.write_message(topic, schemas[msgtype], {"header": header, **fields}, log_time=stamp)
        w.finish()


def _rosbags_msgs(ts, msgs, ros1: bool):
    T = ts.types
    for k in range(3):
        for topic, msgtype, fields, *_ in msgs:
            stamp = T0 + k * 100_000_000
            st = T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9)
            hdr = T["std_msgs/msg/Header"](**({"seq": k} if ros1 else {}), stamp=st, frame_id="cam")
            f = dict(fields)
            f["data"] = np.frombuffer(f["data"], dtype=np.uint8)
            yield topic, msgtype, stamp, T[msgtype](header=hdr, **f)


def _write_ros1_bag(path: Path, msgs) -> None:
    from logwriters import write_ros1_messages
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    write_ros1_messages(path, ts, _rosbags_msgs(ts, msgs, True))


def _write_ros2_bag(path: Path, msgs) -> None:
    from logwriters import write_ros2_messages
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    write_ros2_messages(path, ts, _rosbags_msgs(ts, msgs, False))


WRITERS = {
    "ros2_mcap": (_write_ros2_mcap, "log.mcap"),
    "ros1_bag": (_write_ros1_bag, "log.bag"),
    "ros2_bag": (_write_ros2_bag, "bag"),
}


@pytest.mark.parametrize("form", sorted(WRITERS))
def test_images_read_from_every_log_form(tmp_path, form):
    """rgb8, bgr8, mono8, mono16 (scaled), JPEG and PNG read back as the pixels written, with stamps."""
    write, name = WRITERS[form]
    msgs = _messages()
    write(tmp_path / name, msgs)
    with open_log(tmp_path / name) as reader:
        topics = {t.name: t for t in reader.image_topics()}
        assert set(topics) == {m[0] for m in msgs}
        assert reader.select_cameras(None) == sorted(topics)
        for topic, msgtype, _fields, want, tol in msgs:
            assert topics[topic].msgtype == msgtype
            frames = list(reader.frames(topic))
            assert [f.stamp_ns for f in frames] == [T0, T0 + 100_000_000, T0 + 200_000_000]
            got = np.asarray(frames[0].image(), dtype=np.int16)
            assert got.shape == want.shape, topic
            assert np.abs(got - want.astype(np.int16)).max() <= tol, topic
            assert frames[0].frame_id == "cam"
            assert (frames[0].width, frames[0].height) == (32, 24)


def test_a_topic_that_is_no_camera_is_refused_by_name(tmp_path):
    from datagraph_cli.errors import LogError

    _write_ros2_mcap(tmp_path / "log.mcap", _messages()[:1])
    with open_log(tmp_path / "log.mcap") as reader, pytest.raises(LogError, match=r"no topic /nope .*/cam/rgb"):
        reader.select_cameras(["/nope"])


def test_an_unsupported_encoding_is_named():
    with pytest.raises(ValueError, match="yuv422"):
        raw_pixels("yuv422", 2, 2, 4, False, b"\0" * 8)


def test_sharpness_falls_with_motion_blur():
    from PIL import ImageFilter

    img = Image.fromarray(_pattern(120, 160))
    sharp = sharpness(np.asarray(img.convert("L"), dtype=np.float32))
    blurred = sharpness(np.asarray(img.filter(ImageFilter.BoxBlur(3)).convert("L"), dtype=np.float32))
    assert blurred < 0.3 * sharp


def test_keyframes_are_spread_in_heading_and_time_and_blur_is_refused(tmp_path):
    """A place seen while the robot turns on the spot: four headings, each seen sharp and blurred.
    The choice keeps one sharp frame per heading, never a blurred one."""
    choice = KeyframeChoice(4)
    n = 0
    for heading in (0.0, 90.0, 180.0, -90.0):
        for k, sharp in enumerate((100.0, 15.0, 95.0, 10.0)):
            t = T0 + n * 250_000_000
            cand = _Candidate(t, heading + k, sharp, tmp_path / f"{n}.jpeg", "jpeg", "cam", 4, 3)
            n += 1
            dropped = choice.offer(cand)
            assert dropped is None or len(choice.candidates) == choice.capacity
    chosen = choice.chosen()
    assert len(chosen) == 4
    assert sorted(round(c.heading_deg / 90) % 4 for c in chosen) == [0, 1, 2, 3]
    assert all(c.sharpness >= 95 for c in chosen)
    assert [c.stamp_ns for c in chosen] == sorted(c.stamp_ns for c in chosen)


def test_camera_names_are_short_and_distinct():
    assert camera_names(["/camera/front/image/compressed"]) == {"/camera/front/image/compressed": "camera_front"}
    names = camera_names(["/a/image_raw", "/b/image_raw"])
    assert names == {"/a/image_raw": "a", "/b/image_raw": "b"}
    assert all(re.fullmatch(r"[A-Za-z0-9_-]+", v) for v in camera_names(["/x y/image", "/;/image"]).values())


def test_a_store_without_keyframes_still_loads():
    """graph.json of a store built before cameras (no ``keyframes``, no ``camera``) validates."""
    from datagraph_cli.formats.graph import NodeRecord, Provenance

    rec = NodeRecord.model_validate(
        {"id": 0, "position": [0, 0, 0], "orientation": [0, 0, 0, 1], "time_range": [0, 1], "scans": 1,
         "points": 1, "ply": "nodes/0.ply"}
    )  # fmt: skip
    assert rec.keyframes == []
    assert Provenance.model_validate({}).camera is None


def test_a_keyframe_path_out_of_the_store_is_refused():
    from pydantic import ValidationError

    from datagraph_cli.formats.graph import KeyframeRecord

    base = {"topic": "/c", "camera": "c", "stamp": 1.0, "position": [0, 0, 0], "orientation": [0, 0, 0, 1],
            "width": 4, "height": 3, "sha256": "x"}  # fmt: skip
    assert KeyframeRecord.model_validate({**base, "file": "nodes/00001_c_0.jpg"}).file == "nodes/00001_c_0.jpg"
    with pytest.raises(ValidationError, match="inside"):
        KeyframeRecord.model_validate({**base, "file": "../x.jpg"})


def test_the_simulated_camera_sees_a_person_in_its_colour():
    """Facing a standing person 2 m ahead the frame shows the person's red; facing away it does not."""
    from datagraph_cli.sim.building import Scene
    from datagraph_cli.sim.camera import LABEL_COLOURS, CameraRenderer, PinholeCamera
    from datagraph_cli.sim.drive import pose_matrix
    from datagraph_cli.sim.raycast import RayCaster

    scene = Scene()
    scene.box((-5, -5, 0), (-4.9, 5, 3))  # walls around
    scene.box((4.9, -5, 0), (5, 5, 3))
    scene.box((-5, -5, 0), (5, -4.9, 3))
    scene.box((-5, 4.9, 0), (5, 5, 3))
    scene.box((1.8, -0.2, 0), (2.2, 0.2, 1.7), 120)
    scene.label("person_standing", (1.8, -0.2, 0), (2.2, 0.2, 1.7), None)
    scene.freeze()
    cam = PinholeCamera()
    renderer = CameraRenderer(scene, RayCaster(scene), cam)
    red = np.array(LABEL_COLOURS["person_standing"], dtype=np.int16)

    def reds(yaw: float) -> int:
        img = renderer.render(pose_matrix(np.array([0.0, 0.0, 0.6]), yaw, 0.0, 0.0)).astype(np.int16)
        assert img.shape == (cam.height, cam.width, 3)
        hue = (img[..., 0] > 2 * img[..., 1] + 20) & (img[..., 0] > 2 * img[..., 2] + 20)  # red, any shade
        return int(hue.sum())

    assert reds(0.0) > 0.05 * cam.width * cam.height
    assert reds(np.pi) == 0
    assert red[0] > 3 * red[1]


# -- end to end: simulate --camera, build, ask a vision fake -------------------------------------


@pytest.fixture(scope="module")
def camera_store(tmp_path_factory):
    """A simulated 6-room drive with a camera (real MCAP writer, real KISS-ICP build)."""
    from datagraph_cli import build_datagraph
    from datagraph_cli.sim.simulate import simulate_log

    d = tmp_path_factory.mktemp("camera")
    sim = simulate_log(d / "cam.mcap", rooms=6, seed=3, max_scans=120, camera=True, camera_rate_hz=2.0)
    result = build_datagraph(sim.log_path, d / "cam.datagraph")
    return sim, result


@pytest.mark.slow
def test_build_keeps_keyframes_taken_in_each_node(camera_store):
    from datagraph_cli.graph.store import load_store

    sim, result = camera_store
    store = load_store(result.store)
    graph = json.loads((result.store / "graph.json").read_text())
    cam = graph["graph"]["camera"]
    assert cam["topics"][0]["topic"] == "/camera/front/image/compressed"
    assert cam["topics"][0]["images"] == json.loads(sim.scene_path.read_text())["camera"]["frames"]
    assert result.keyframes == cam["keyframes"] > 0
    for node in graph["nodes"]:
        kfs = node["keyframes"]
        assert len(kfs) <= 4
        visits = node["visits"]
        for k, kf in enumerate(kfs):
            assert kf["file"] == f"nodes/{node['id']:05d}_camera_front_{k}.jpg"
            data = (result.store / kf["file"]).read_bytes()
            assert hashlib.sha256(data).hexdigest() == kf["sha256"]
            assert Image.open(io.BytesIO(data)).size == (kf["width"], kf["height"]) == (320, 240)
            # taken while the robot was in this node's place
            assert any(a - 0.31 <= kf["stamp"] <= b + 0.31 for a, b in visits)
        assert [kf["stamp"] for kf in kfs] == sorted(kf["stamp"] for kf in kfs)
    assert store.has_images
    from datagraph_cli.render.map import render_node_sheet

    sheet = render_node_sheet(store, graph["nodes"][0]["id"], size=256)
    assert sheet.size == (512, 256 + round(512 / (4 * 320 / 240)))  # 4 keyframes in a row below the views
    assert max(sheet.crop((0, 256, 512, sheet.height)).getextrema()[0]) > 0  # they are drawn
    info = store.info()
    assert (info.keyframes, info.camera_topics) == (result.keyframes, ["/camera/front/image/compressed"])
    snap = store.snapshot(graph["nodes"][0]["id"])
    assert [i.file for i in snap.images] == [k["file"] for k in graph["nodes"][0]["keyframes"]]
    assert snap.content_key() != snap.content_hash


@pytest.mark.slow
def test_build_cli_camera_options(camera_store, tmp_path):
    sim, _ = camera_store
    exe = [sys.executable, "-m", "datagraph_cli"]
    bad = subprocess.run(
        [*exe, "build", str(sim.log_path), "-o", str(tmp_path / "x"), "--camera", "/nope", "-q"],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2
    assert "--camera" in bad.stderr or "/nope" in bad.stderr
    assert "Traceback" not in bad.stderr
    assert not (tmp_path / "x").exists()
    none = subprocess.run(
        [*exe, "build", str(sim.log_path), "-o", str(tmp_path / "y"), "--no-camera", "-q", "--json"],
        capture_output=True,
        text=True,
    )
    assert none.returncode == 0, none.stderr
    assert json.loads(none.stdout)["keyframes"] is None
    assert not list((tmp_path / "y" / "nodes").glob("*.jpg"))
    topics = subprocess.run([*exe, "topics", str(sim.log_path), "--json"], capture_output=True, text=True)
    roles = {json.loads(line)["topic"]: json.loads(line)["role"] for line in topics.stdout.splitlines()}
    assert roles == {
        "/camera/front/image/compressed": "camera",
        "/camera/front/camera_info": "calibration",
        "/tf_static": "extrinsic",
        "/velodyne_points": "lidar",
    }


@pytest.mark.slow
def test_force_replaces_a_store_with_keyframes_but_not_a_users_file(camera_store, tmp_path):
    """The keyframes are the store's own files: --force may replace them (it refused before), and a
    file a user put beside them is still named and kept."""
    import shutil

    from datagraph_cli.errors import StoreError
    from datagraph_cli.graph.writer import check_writable

    _, result = camera_store
    copy = tmp_path / "cam.datagraph"
    shutil.copytree(result.store, copy)
    check_writable(copy, force=True)
    (copy / "nodes" / "notes.txt").write_text("mine")
    with pytest.raises(StoreError, match=r"nodes/notes.txt"):
        check_writable(copy, force=True)


@pytest.mark.slow
def test_export_writes_every_keyframe_as_a_compressed_image(camera_store, tmp_path):
    """`datagraph export` puts each node's keyframes on /datagraph/camera/<camera> as Foxglove
    CompressedImages at their own stamps (they were left out before); --no-images leaves them out,
    and a keyframe changed after the build is one line, exit 2, no file."""
    import shutil

    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.reader import make_reader

    _, result = camera_store
    graph = json.loads((result.store / "graph.json").read_text())
    expected = sorted(
        (round(k["stamp"] * 1e9), f"/datagraph/camera/{k['camera']}", k["file"])
        for n in graph["nodes"]
        for k in n["keyframes"]
    )
    out = tmp_path / "review.mcap"
    cli = [sys.executable, "-m", "datagraph_cli", "export", str(result.store), "--json", "--no-clouds"]
    done = subprocess.run([*cli, "-o", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["images"] == len(expected) == result.keyframes > 0
    images = []
    with open(out, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema.name == "foxglove.CompressedImage":
                img = CompressedImage.FromString(message.data)
                images.append((message.log_time, channel.topic, img))
    assert [(t, topic) for t, topic, _ in images] == [(t, topic) for t, topic, _ in expected]
    for (t, _, img), (_, _, file) in zip(images, expected):
        assert img.format == "jpeg" and img.data == (result.store / file).read_bytes()
        assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == t
        assert img.frame_id  # the camera's frame from the log, or the sensor's
    done = subprocess.run([*cli, "--no-images", "-o", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and json.loads(done.stdout)["images"] == 0, done.stderr

    copy = tmp_path / "cam.datagraph"
    shutil.copytree(result.store, copy)
    (copy / expected[0][2]).write_bytes(b"not the jpeg it was")
    bad = tmp_path / "bad.mcap"
    cli[4] = str(copy)
    done = subprocess.run([*cli, "-o", str(bad)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "sha256" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not bad.exists() and [p.name for p in tmp_path.iterdir() if p.name.startswith(".bad")] == []


@pytest.mark.slow
def test_export_rerun_writes_every_keyframe_as_an_encoded_image(camera_store, tmp_path):
    """`datagraph export --rerun` logs each node's keyframes to camera/<camera> as EncodedImages at
    their own stamps on the log_time timeline, read back with the SDK's reader; --no-images leaves them out."""
    from rerun.chunk import RrdReader

    _, result = camera_store
    graph = json.loads((result.store / "graph.json").read_text())
    expected = sorted(
        (round(k["stamp"] * 1e9), f"/camera/{k['camera']}", k["file"]) for n in graph["nodes"] for k in n["keyframes"]
    )
    out = tmp_path / "review.rrd"
    cli = [sys.executable, "-m", "datagraph_cli", "export", str(result.store), "--json", "--no-clouds"]
    done = subprocess.run([*cli, "--rerun", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["images"] == len(expected) == result.keyframes > 0
    images = []
    for chunk in RrdReader(out).stream().to_chunks():
        if chunk.entity_path.startswith("/camera/"):
            batch = chunk.to_record_batch()
            times = batch.column("log_time").cast("int64").to_pylist()
            blobs, media = (batch.column(f"EncodedImage:{c}").to_pylist() for c in ("blob", "media_type"))
            for t, (blob,), (kind,) in zip(times, blobs, media):
                images.append((t, chunk.entity_path, bytes(blob), kind))
    images.sort()
    assert [(t, path) for t, path, _, _ in images] == [(t, path) for t, path, _ in expected]
    for (_, _, blob, media), (_, _, file) in zip(images, expected):
        assert media == "image/jpeg" and blob == (result.store / file).read_bytes()
    done = subprocess.run([*cli, "--no-images", "--rerun", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and json.loads(done.stdout)["images"] == 0, done.stderr


def _pixels_of(jpeg: bytes, rgb: tuple[int, int, int], tolerance: int) -> int:
    px = np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB"), dtype=np.int16)
    return int(np.all(np.abs(px - np.array(rgb)) <= tolerance, axis=-1).sum())


@pytest.mark.slow
def test_a_vision_model_is_sent_each_nodes_own_keyframes(camera_store):
    """The fake decides from the photographs' pixels alone (a gas cylinder's green in the simulated
    camera): every request carries exactly its node's keyframes, the nodes it finds one in are those
    whose photographs show it (not all of them), and the node that shows it most stands beside a gas
    cylinder of the ground truth."""
    from fake_lmm import FakeLMM

    from datagraph_cli.ask.queries import Asking, query_all
    from datagraph_cli.backends.openai import OpenAIBackend
    from datagraph_cli.graph.store import load_store
    from datagraph_cli.sim.camera import LABEL_COLOURS

    sim, result = camera_store
    store = load_store(result.store)
    scene = json.loads(sim.scene_path.read_text())
    cylinders = np.array([o["center"][:2] for o in scene["objects"] if o["label"] == "gas_cylinder"])
    green = LABEL_COLOURS["gas_cylinder"]
    with FakeLMM() as srv:
        srv.vision = ("gas cylinder", green)
        srv.vision_tolerance = 40
        backend = OpenAIBackend(srv.url, "vision-fake", max_retries=0)
        asking = Asking(backend=backend, cache=None, concurrency=2)
        try:
            res = query_all(store, "is there a gas cylinder?", asking)
        finally:
            asking.close()
            backend.close()
        requests = {r.node: r for r in srv.requests}
    assert not [r.error for r in res.answers if r.error]
    found = {r.node for r in res.answers if r.found}
    expected, most = set(), (0, None)
    for n in sorted(store.nodes):
        files = [(result.store / k.file).read_bytes() for k in store.nodes[n].keyframes]
        assert requests[n].photos == files, f"node {n} was not sent its own keyframes"
        assert len(requests[n].images) == 2 + len(files)  # the two lidar views first
        seen = [_pixels_of(f, green, 40) for f in files]
        if any(c >= srv.vision_min_pixels for c in seen):
            expected.add(n)
        if sum(seen) > most[0]:
            most = (sum(seen), n)
    assert found == expected
    assert found and found != set(store.nodes)
    # ... the node nearest the gas cylinders, which lie within its snapshot radius (5 m)
    near = {n: np.linalg.norm(cylinders - np.array(store.nodes[n].position[:2]), axis=1).min() for n in store.nodes}
    assert most[1] == min(near, key=near.__getitem__)
    assert near[most[1]] < 5.0
    one = next(r for r in res.answers if r.node == most[1])
    assert one.details["camera_keyframes"]["sent"] == len(store.nodes[most[1]].keyframes)


# -- the openai request with keyframes (no build: a node snapshot with JPEGs on disk) -------------


def _keyframed_snapshot(tmp_path: Path, n: int = 4, size: tuple[int, int] = (1024, 768)):
    from test_lmm_openai import snapshot

    from datagraph_cli.types import KeyframeImage

    snap = snapshot()
    for k in range(n):
        rgb = np.zeros((size[1], size[0], 3), np.uint8)
        rgb[:, :, 0] = 40 * k  # each keyframe its own red level
        rgb[100:300, 200:500, 1] = 170
        path = tmp_path / f"00003_front_{k}.jpg"
        path.write_bytes(_encoded("jpeg", rgb))
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
        kf = KeyframeImage(path, f"nodes/{path.name}", sha, size[0], size[1], "/front", "front", 10.0 + k, 90.0 * k)
        snap.images.append(kf)
    return snap


def test_keyframes_are_sent_after_the_lidar_views_within_the_budget(tmp_path):
    from datagraph_cli.backends.openai import OpenAIBackend

    snap = _keyframed_snapshot(tmp_path)
    with OpenAIBackend("http://127.0.0.1:9/v1", "m", image_size=512) as backend:
        messages, facts = backend.build_messages(snap, "any gas cylinder?")
    urls = [p["image_url"]["url"] for p in messages[1]["content"] if p["type"] == "image_url"]
    assert [u.split(";")[0] for u in urls] == ["data:image/png"] * 2 + ["data:image/jpeg"] * 4
    assert [i["view"] for i in facts["images"]][2:] == [f"camera front {k}" for k in range(4)]
    assert all(max(i["width"], i["height"]) <= 512 for i in facts["images"])
    # the target: 4 keyframes at 512 px stay under 2,500 estimated input tokens
    assert facts["estimated_input_tokens"] < 2500
    assert facts["camera_keyframes"] == {"sent": 4, "of": 4}
    assert "camera front 0 (t = 10.0 s, robot heading 0 deg)" in messages[1]["content"][0]["text"]
    assert "photographs" in messages[0]["content"]
    with OpenAIBackend("http://127.0.0.1:9/v1", "m", max_images=4) as small:
        _, facts = small.build_messages(snap, "any gas cylinder?")
    assert [i["view"] for i in facts["images"]] == ["top", "oblique", "camera front 0", "camera front 2"]


def test_views_choose_what_is_sent(tmp_path):
    from datagraph_cli.backends.openai import OpenAIBackend

    snap = _keyframed_snapshot(tmp_path, n=2)
    with OpenAIBackend("http://127.0.0.1:9/v1", "m", views="lidar") as lidar:
        _, facts = lidar.build_messages(snap, "q?")
        assert [i["view"] for i in facts["images"]] == ["top", "oblique"]
        assert lidar.answer_content(snap) == snap.content_hash
    with OpenAIBackend("http://127.0.0.1:9/v1", "m", views="camera") as camera:
        messages, facts = camera.build_messages(snap, "q?")
        assert [i["view"] for i in facts["images"]] == ["camera front 0", "camera front 1"]
        assert "Top view pixel" not in messages[1]["content"][0]["text"]
        only_camera = camera.answer_content(snap)
    with OpenAIBackend("http://127.0.0.1:9/v1", "m") as both:
        both_key = both.answer_content(snap)
        bare = _keyframed_snapshot(tmp_path, n=0)
        assert both.answer_content(bare) == bare.content_hash  # no keyframes: as before cameras
        _, facts = both.build_messages(bare, "q?")
        assert [i["view"] for i in facts["images"]] == ["top", "oblique"]
    assert len({snap.content_hash, only_camera, both_key}) == 3


def test_the_answer_key_follows_the_keyframes_bytes(tmp_path):
    """A keyframe changed in the store changes the answer's cache key, and one that no longer matches
    its sha256 is refused when read (never sent)."""
    import dataclasses

    from datagraph_cli.backends.openai import OpenAIBackend
    from datagraph_cli.errors import StoreError

    snap = _keyframed_snapshot(tmp_path, n=2)
    with OpenAIBackend("http://127.0.0.1:9/v1", "m") as backend:
        before = backend.answer_content(snap)
        snap.images[1] = dataclasses.replace(snap.images[1], sha256="0" * 64)
        assert backend.answer_content(snap) != before
        with pytest.raises(StoreError, match="sha256"):
            backend.build_messages(snap, "q?")


def test_bad_views_are_refused_by_name():
    from datagraph_cli.backends.openai import OpenAIBackend
    from datagraph_cli.errors import InputError

    with pytest.raises(InputError, match="`views` must be one of lidar, camera, both"):
        OpenAIBackend("http://127.0.0.1:9/v1", "m", views="photos")
    with pytest.raises(InputError, match="`max_images`"):
        OpenAIBackend("http://127.0.0.1:9/v1", "m", max_images=0)


def test_the_builtin_analyst_says_it_does_not_read_images(tmp_path):
    from datagraph_cli.backends.builtin import BuiltinBackend

    snap = _keyframed_snapshot(tmp_path, n=3, size=(64, 48))
    answer = BuiltinBackend().answer(snap, "any person?")
    assert "does not read this node's 3 camera keyframe(s)" in answer.answer
    assert BuiltinBackend().answer_content(snap) == snap.content_key() != snap.content_hash


def test_keyframes_of_a_raw_camera_are_resized_and_placed_by_visit(tmp_path):
    """collect_keyframes on a real MCAP of 640 x 480 rgb8 images (no build): each image goes to the
    place whose visit spans its stamp (the nearer place where two visits' margins meet), blurred
    frames are not chosen, and the JPEGs are bounded (here to 320 px)."""
    from types import SimpleNamespace

    from PIL import ImageFilter

    from datagraph_cli.build.camera import CameraConfig, collect_keyframes

    sharp = np.asarray(Image.fromarray(_pattern(96, 128)).resize((640, 480), Image.Resampling.NEAREST))
    blurred = np.asarray(Image.fromarray(sharp).filter(ImageFilter.GaussianBlur(4)))
    _raw_camera_mcap(tmp_path / "cam.mcap", [blurred if k % 2 else sharp for k in range(20)])  # every other blurred
    stamps = np.array([T0 + k * 50_000_000 for k in range(41)])  # the robot drives along x, turning
    poses = np.repeat(np.eye(4)[None], len(stamps), axis=0)
    poses[:, 0, 3] = np.linspace(0, 4, len(stamps))
    place = lambda i, t0, t1, x: SimpleNamespace(id=i, visits=[[t0, t1]], final_pose=None, pose=_at(x))  # noqa: E731
    places = [place(0, T0, T0 + 950_000_000, 0.5), place(7, T0 + 1_000_000_000, T0 + 2_000_000_000, 3.0)]
    (tmp_path / "store" / "nodes").mkdir(parents=True)
    config = CameraConfig(keyframes=3, max_size=320)
    with open_log(tmp_path / "cam.mcap") as reader:
        res = collect_keyframes(reader, ["/cam/image_raw"], config, stamps, poses, places, tmp_path / "store")
    assert sorted(res.keyframes) == [0, 7]
    for node, kfs in res.keyframes.items():
        assert 1 <= len(kfs) <= 3
        for k, kf in enumerate(kfs):
            assert kf.file == f"nodes/{node:05d}_cam_{k}.jpg"
            img = Image.open(tmp_path / "store" / kf.file)
            assert img.size == (kf.width, kf.height) == (320, 240)
            frame = round((kf.stamp_ns - T0) / 100_000_000)
            assert frame % 2 == 0, "a blurred frame was chosen"
            assert (frame < 10) == (node == 0)  # by the visit its stamp falls in
    t = res.topics[0]
    assert (t.images, t.placed, t.keyframes) == (20, 20, res.total)
    assert not (tmp_path / "store" / "camera.spool").exists()


def _raw_camera_mcap(path: Path, images: list[np.ndarray]) -> None:
    """A real MCAP of rgb8 images on /cam/image_raw at 10 Hz from T0."""
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with path.open("wb") as f:
        w = Writer(f)
        schema = w.register_msgdef(IMAGE, ts.generate_msgdef(IMAGE, ros_version=2)[0])
        for k, rgb in enumerate(images):
            stamp = T0 + k * 100_000_000
            header = {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": "cam"}
            h, wd = rgb.shape[:2]
            fields = {"height": h, "width": wd, "encoding": "rgb8", "is_bigendian": 0, "step": 3 * wd}
            fields["data"] = rgb.tobytes()
            w.write_message("/cam/image_raw", schema, {"header": header, **fields}, log_time=stamp)
        w.finish()


def test_the_spread_decodes_one_frame_per_step_and_still_refuses_blur(tmp_path):
    """A 10 Hz camera driven straight through one place for 8 s, its frames 30-44 blurred (a bump):
    past the first pool, only about one frame per ``JUDGE_STEP`` (0.5 s here) is decoded, but the
    blurred stretch is looked at frame by frame; no blurred frame is a keyframe, and the four spread
    over the visit."""
    from types import SimpleNamespace

    from PIL import ImageFilter

    from datagraph_cli.build.camera import CANDIDATES_PER_KEYFRAME, CameraConfig, collect_keyframes

    sharp = _pattern(120, 160)
    blurred = np.asarray(Image.fromarray(sharp).filter(ImageFilter.GaussianBlur(4)))
    bump = range(30, 45)
    _raw_camera_mcap(tmp_path / "cam.mcap", [blurred if k in bump else sharp for k in range(80)])
    stamps = np.array([T0 + k * 50_000_000 for k in range(161)])
    poses = np.repeat(np.eye(4)[None], len(stamps), axis=0)
    poses[:, 0, 3] = np.linspace(0, 4, len(stamps))
    places = [SimpleNamespace(id=3, visits=[[T0, T0 + 8_000_000_000]], final_pose=None, pose=_at(2.0))]
    (tmp_path / "store" / "nodes").mkdir(parents=True)
    config = CameraConfig(choice="spread")
    with open_log(tmp_path / "cam.mcap") as reader:
        res = collect_keyframes(reader, ["/cam/image_raw"], config, stamps, poses, places, tmp_path / "store")
    t = res.topics[0]
    assert t.placed == 80
    pool = CANDIDATES_PER_KEYFRAME * config.keyframes
    assert t.judged < pool + 15 + (80 - pool - 15) // 3  # the pool, the bump, a third of the rest at most
    frames = [round((kf.stamp_ns - T0) / 100_000_000) for kf in res.keyframes[3]]
    assert len(frames) == 4
    assert not set(frames) & set(bump), "a blurred frame was chosen"
    assert frames[0] <= 5 and frames[-1] >= 70  # spread over the visit's 8 s


def _at(x: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = x
    return pose


@pytest.mark.slow  # two builds of the real recording
def test_a_spinning_lidars_own_pictures_are_no_camera_unless_named(shared_real, tmp_path):
    # The real Ouster recording publishes its range, intensity and noise as 2048 x 64 images (one row
    # per beam). Before: every one became a camera keyframe, to be sent to a vision model as a photograph.
    from datagraph_cli import BuildConfig, build_datagraph
    from datagraph_cli.build.camera import CameraConfig

    log = shared_real / "ouster_os1_ros1mcap" / "test.mcap"
    warnings: list[str] = []
    store = build_datagraph(log, tmp_path / "default.datagraph", on_warning=warnings.append).store
    assert json.loads((store / "graph.json").read_text())["graph"].get("camera") is None
    assert not any((store / "nodes").glob("*.jpg"))
    (line,) = [w for w in warnings if "image topics left out" in w]
    for topic in ("/img_node/intensity_image", "/img_node/noise_image", "/img_node/range_image"):
        assert f"{topic} (2048 x 64)" in line
    assert "--camera" in line
    # Named, one is kept: the user decides.
    named = BuildConfig(camera=CameraConfig(topics=["/img_node/range_image"]))
    store = build_datagraph(log, tmp_path / "named.datagraph", named, on_warning=warnings.append).store
    keyframes = [k for n in json.loads((store / "graph.json").read_text())["nodes"] for k in n.get("keyframes", [])]
    assert {k["topic"] for k in keyframes} == {"/img_node/range_image"} and len(keyframes) == 2
