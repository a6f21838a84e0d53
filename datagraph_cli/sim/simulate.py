"""A deterministic simulator of a ground robot with a spinning lidar driving through a building.

``simulate_log("out.mcap", rooms=8, seed=7)`` writes a ROS 2 MCAP with ``sensor_msgs/msg/PointCloud2``
scans (a VLP-16-like sensor on ``/velodyne_points`` in the Velodyne driver's layout by default; an
Ouster-like one with ``sensor="os-64"``: ``sim.lidar.SENSORS``), and beside it ``<stem>_gt.tum`` (the
ground-truth sensor pose at every scan's header stamp, in the first scan's sensor frame) and
``<stem>_scene.json`` (every labelled object and room, in that frame and in the world frame, and the
log's sha256, so that ``datagraph eval`` refuses the scene for a store built from another log).
``datagraph simulate`` is its command line.

The pieces: ``sim/building.py`` (the scene), ``sim/drive.py`` (route, drive, sensor motion and
vibration), ``sim/raycast.py`` (ray casting), ``sim/lidar.py`` (the sensor models, PointCloud2 messages).

A realistic testbed is a matter of options: ``laps`` (revisits), ``designs`` (rooms that look alike),
``sensor`` and ``columns`` (an Ouster-like 32/64/128-beam sensor), ``vibration_deg`` (platform pitch
and roll oscillation), ``azimuth_jitter_deg``, ``range_noise`` and ``dropout``. The defaults make the
sample log, byte for byte.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from datagraph_cli import jsonio
from datagraph_cli.errors import InputError
from datagraph_cli.formats.scene import SceneFile
from datagraph_cli.io.logs import log_fingerprint
from datagraph_cli.io.trajectory import write_tum
from datagraph_cli.sim import camera as sim_camera
from datagraph_cli.sim.building import CEILING_Z, CORRIDOR_HALF, END_MARGIN, ROOM_W, build_scene
from datagraph_cli.sim.drive import SensorMotion, drive_path, plan_route, pose_matrix
from datagraph_cli.sim.lidar import POINTCLOUD2_MSGDEF, SENSORS, Lidar, pointcloud2_message, scan_points
from datagraph_cli.sim.raycast import RayCaster

START_NS = 1_700_000_000_000_000_000  # header stamp of the first scan (2023-11-14T22:13:20Z)


@dataclass
class SimulationResult:
    log_path: Path
    gt_path: Path
    scene_path: Path
    scans: int
    points: int
    duration_s: float
    path_length_m: float
    bytes: int
    rooms: int
    seconds: float  # wall-clock generation time

    def to_json(self) -> dict[str, Any]:
        """What ``datagraph simulate`` prints: every field, paths as text."""
        return {k: str(v) if isinstance(v, Path) else v for k, v in asdict(self).items()}


class _CameraStream:
    """The simulated camera's frames into the log, in time order, as the lidar's scans are written."""

    def __init__(
        self, writer: Ros2Writer, scene: Any, caster: RayCaster, motion: SensorMotion, rate_hz: float, lidar_frame: str
    ):
        self.writer, self.motion = writer, motion
        self.renderer = sim_camera.CameraRenderer(scene, caster, sim_camera.PinholeCamera(rate_hz=rate_hz))
        self.schema = writer.register_msgdef("sensor_msgs/msg/CompressedImage", sim_camera.COMPRESSED_IMAGE_MSGDEF)
        info = "sensor_msgs/msg/CameraInfo"
        self.info_schema = writer.register_msgdef(info, sim_camera.msgdef(info))
        tf_schema = writer.register_msgdef("tf2_msgs/msg/TFMessage", sim_camera.msgdef("tf2_msgs/msg/TFMessage"))
        tf = sim_camera.static_transforms(START_NS, lidar_frame, self.renderer.camera)
        writer.write_message("/tf_static", tf_schema, tf, log_time=START_NS, publish_time=START_NS, sequence=0)
        self.period_ns = int(round(1e9 / rate_hz))
        self.frames = 0

    def write_until(self, end_ns: int) -> None:
        """Every frame stamped before ``end_ns`` not written yet."""
        while START_NS + self.frames * self.period_ns < end_ns:
            t = self.frames * self.period_ns / 1e9
            p, yaw, pitch, roll = self.motion.at(np.array([t]))
            camera = self.renderer.camera
            lidar_pose = pose_matrix(p[0], yaw[0], pitch[0], roll[0])
            jpeg = sim_camera.jpeg_bytes(self.renderer.render(camera.pose(lidar_pose)))
            stamp = START_NS + self.frames * self.period_ns
            log_time = stamp + 30_000_000  # encoding latency
            msg = sim_camera.compressed_image_message(stamp, sim_camera.FRAME_ID, jpeg)
            self.writer.write_message(
                sim_camera.TOPIC, self.schema, msg, log_time=log_time, publish_time=log_time, sequence=self.frames
            )
            info, k = sim_camera.camera_info_message(stamp, camera), self.frames
            self.writer.write_message(
                sim_camera.INFO_TOPIC, self.info_schema, info, log_time=log_time, publish_time=log_time, sequence=k
            )
            self.frames += 1


def scene_of(parameters: Any) -> Any:
    """The building (``sim.building.Scene``, world frame) a scene file's ``parameters`` describe: the
    same rooms, seed, layout and designs build the same building, walls and doors included."""
    if parameters is None or parameters.rooms is None or parameters.seed is None:
        raise InputError("the scene file records no simulate parameters (rooms, seed): its building cannot be rebuilt")
    rng = np.random.default_rng([parameters.seed, 1])
    scene, _ = build_scene(parameters.rooms, rng, parameters.layout or "offices", parameters.designs or 0)
    return scene


def _transform(T: np.ndarray, p) -> list[float]:
    return [round(float(v), 4) for v in (T[:3, :3] @ np.asarray(p, float) + T[:3, 3])]


@contextmanager
def _written_or_removed(out: Path, new: list[Path]) -> Iterator[None]:
    """The files are written, or an OSError (a folder that cannot be written, a full disk) is one line
    naming it and the files in ``new`` (those the run creates) are removed: none is left half-written."""
    try:
        yield
    except OSError as exc:
        for p in new:
            if p.is_file() and not p.is_symlink():
                p.unlink()
        where = f" ({exc.filename})" if exc.filename and Path(exc.filename) != out else ""
        raise InputError(
            f"cannot write the simulated log {out}{where}: {exc.strerror or exc}", param="out_path"
        ) from None


def simulate_log(
    out_path,
    rooms: int = 8,
    seed: int = 7,
    laps: int = 1,
    rate_hz: float | None = None,
    columns: int | None = None,
    max_range: float = 100.0,
    speed: float = 1.0,
    sensor_height: float = 0.6,
    max_scans: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    *,
    force: bool = False,
    layout: str = "offices",
    sensor: str = "vlp16",
    designs: int = 0,
    vibration_deg: float = 0.0,
    azimuth_jitter_deg: float = 0.0,
    range_noise: float | None = None,
    dropout: float = 0.0,
    camera: bool = False,
    camera_rate_hz: float = 2.0,
) -> SimulationResult:
    """Simulate a drive through a ``rooms``-room building; write the MCAP, ``<stem>_gt.tum`` and
    ``<stem>_scene.json``. ``progress(scans_done, scans_total)`` is called after every scan.

    ``laps``: times round the route (revisits); ``rate_hz``: lidar revolutions per second (default:
    the sensor's, 5 Hz for ``vlp16``, 10 Hz for an Ouster-like one); ``columns``: firings per
    revolution (default: 150 for ``vlp16``, 1024 for Ouster-like; Ouster-like: 512, 1024 or 2048);
    ``speed``: top speed (m/s); ``max_scans``: stop after this many scans (default: the whole
    route); ``layout``: ``offices`` (every room an office, the sample log's building), ``mixed`` (the
    eval testbed: wards, storage, halls, junctions, objects in doorways and where places meet; see
    ``sim.building``) or ``ward`` (a hospital floor: every room a ward); ``sensor``: ``vlp16``,
    ``os-32``, ``os-64`` or ``os-128``; ``designs``: rooms that look alike (each side's rooms take
    this many designs in turn; 0: every room its own); ``vibration_deg``: the platform's pitch and
    roll oscillation at 3-9 Hz (degrees, 0: none); ``azimuth_jitter_deg``: each column's azimuth
    error (1 sigma); ``range_noise``: metres, 1 sigma (default: the sensor's, 0.015 m VLP-16-like,
    0.02 m Ouster-like); ``dropout``: the share of returns lost; ``camera``: also a forward pinhole
    RGB camera (``sim.camera``: 320 x 240, 90 degrees, JPEG ``CompressedImage`` on
    ``/camera/front/image/compressed``) at ``camera_rate_hz`` (2-5 Hz); ``force``: replace files that
    already exist (without it an existing log, ground truth or scene file is refused and left
    untouched, as a build refuses an existing store). InputError for a value out of range.
    """
    model = SENSORS.get(sensor)
    if model is None:
        raise InputError(f"`sensor` must be one of {', '.join(SENSORS)}, got {sensor!r}", param="sensor")
    rate_hz = model.rate_hz if rate_hz is None else rate_hz
    columns = model.columns if columns is None else columns
    range_noise = model.range_noise if range_noise is None else range_noise
    if not 1.0 <= rate_hz <= 20.0:
        raise InputError(
            f"`rate_hz` must be 1-20 Hz (a spinning lidar turns at 5-20 Hz), got {rate_hz}", param="rate_hz"
        )
    if model.column_choices and columns not in model.column_choices:
        choices = ", ".join(map(str, model.column_choices))
        raise InputError(
            f"`columns` of an {model.name} sensor must be one of {choices}, got {columns}", param="columns"
        )
    if not 30 <= columns <= 4000:
        raise InputError(f"`columns` must be 30-4000 firings per revolution, got {columns}", param="columns")
    if laps < 1:
        raise InputError(f"`laps` must be at least 1, got {laps}", param="laps")
    if not speed > 0:
        raise InputError(f"`speed` must be above 0 m/s, got {speed}", param="speed")
    if not max_range > Lidar.min_range:
        raise InputError(
            f"`max_range` must be more than the lidar's minimum range ({Lidar.min_range} m), got {max_range}",
            param="max_range",
        )
    for name, value, top, unit in (
        ("vibration_deg", vibration_deg, 10.0, " degrees"),
        ("azimuth_jitter_deg", azimuth_jitter_deg, 1.0, " degrees"),
        ("range_noise", range_noise, 0.5, " m"),
        ("dropout", dropout, 0.9, ""),
    ):
        if not 0.0 <= value <= top:
            raise InputError(f"`{name}` must be 0-{top:g}{unit}, got {value}", param=name)
    if camera and not 2.0 <= camera_rate_hz <= 5.0:
        raise InputError(f"`camera_rate_hz` must be 2-5 Hz, got {camera_rate_hz}", param="camera_rate_hz")
    started = time.perf_counter()
    out = Path(out_path)
    gt_path = out.with_name(out.stem + "_gt.tum")
    scene_path = out.with_name(out.stem + "_scene.json")
    for path in (out, gt_path, scene_path):
        if path.is_dir():
            raise InputError(f"{path} is a folder; choose another log file name", param="out_path")
        if not force and (path.exists() or path.is_symlink()):
            raise InputError(
                f"{path} already exists; pass `force` to replace it or choose another file name", param="force"
            )
    rng = np.random.default_rng(seed)
    # refuses too few rooms, bad layouts
    scene, plan = build_scene(rooms, np.random.default_rng([seed, 1]), layout, designs)
    new = [p for p in (out, gt_path, scene_path) if not (p.exists() or p.is_symlink())]
    with _written_or_removed(out, new):
        out.parent.mkdir(parents=True, exist_ok=True)
        w_max = 0.6
        drive = drive_path(plan_route(plan, laps), v_max=speed, w_max=w_max)
        motion = SensorMotion(
            drive,
            sensor_height,
            np.random.default_rng([seed, 2]),
            speed,
            w_max,
            vibration_deg,
            np.random.default_rng([seed, 3]),
        )
        lidar = Lidar(
            rate_hz=rate_hz,
            columns=columns,
            max_range=max_range,
            range_noise=range_noise,
            azimuth_jitter_deg=azimuth_jitter_deg,
            dropout=dropout,
            model=sensor,
        )
        caster = RayCaster(scene)
        period_ns = int(round(1e9 / rate_hz))
        n_scans = int((drive.t[-1] - 1.0 / rate_hz) * rate_hz) + 1
        if max_scans is not None:
            n_scans = max(1, min(n_scans, int(max_scans)))

        # frames: world -> first scan's sensor pose (at its header stamp)
        p0, y0, pi0, r0 = motion.at(np.array([0.0]))
        T_w_first = pose_matrix(p0[0], y0[0], pi0[0], r0[0])
        T_first_w = np.linalg.inv(T_w_first)

        stamps, poses = [], []
        n_points = 0
        with open(out, "wb") as fh:
            writer = Ros2Writer(fh, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
            schema = writer.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
            topic, frame_id = model.topic, model.frame_id
            cam = _CameraStream(writer, scene, caster, motion, camera_rate_hz, frame_id) if camera else None
            for k in range(n_scans):
                t0 = k * period_ns / 1e9
                stamp = START_NS + k * period_ns
                cloud = scan_points(caster, motion, lidar, t0, rng)
                ranged = "range" in (cloud.dtype.names or ())
                n_points += int(np.count_nonzero(cloud["range"])) if ranged else len(cloud)
                log_time = stamp + period_ns + int(rng.integers(8_000_000, 25_000_000))  # driver latency
                msg = pointcloud2_message(stamp, frame_id, cloud)
                writer.write_message(topic, schema, msg, log_time=log_time, publish_time=log_time, sequence=k)
                if cam is not None:
                    cam.write_until(stamp + period_ns)  # the frames taken during this revolution
                p, yw, pt, rl = motion.at(np.array([t0]))
                stamps.append(stamp)
                poses.append(T_first_w @ pose_matrix(p[0], yw[0], pt[0], rl[0]))
                if progress is not None:
                    progress(k + 1, n_scans)
            writer.finish()
        write_tum(gt_path, stamps, np.array(poses))

        xy = np.array([p[:3, 3] for p in poses])
        path_length = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0
        yaw_first = round(float(-y0[0]), 6)  # world axes -> first-scan axes, about z
        objects = []
        for obj in scene.objects:
            objects.append(
                {
                    "label": obj.label,
                    "room": obj.room,
                    "center": _transform(T_first_w, obj.center),
                    "size": [round(float(v), 4) for v in obj.size],
                    "yaw": yaw_first,
                    "world_center": [round(float(v), 4) for v in obj.center],
                    "world_size": [round(float(v), 4) for v in obj.size],
                }
            )

        def local_bounds(lo, hi) -> dict:
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            local = corners @ T_first_w[:3, :3].T + T_first_w[:3, 3]
            return {
                "min": [round(float(v), 4) for v in local.min(axis=0)],
                "max": [round(float(v), 4) for v in local.max(axis=0)],
            }

        rooms_out = [room | local_bounds(room["world_min"], room["world_max"]) for room in scene.rooms]
        corridor_lo = [0.0, -CORRIDOR_HALF, 0.0]
        corridor_hi = [2 * END_MARGIN + plan.n_side * ROOM_W, CORRIDOR_HALF, CEILING_Z]
        result = SimulationResult(
            out, gt_path, scene_path, n_scans, n_points, n_scans / rate_hz, path_length, out.stat().st_size, rooms, 0.0
        )
        result.seconds = round(time.perf_counter() - started, 2)
        doc = {
            "generator": "datagraph_cli.sim.simulate",
            "parameters": {
                "rooms": rooms,
                "seed": seed,
                "laps": laps,
                "rate_hz": rate_hz,
                "columns": columns,
                "max_range": max_range,
                "speed": speed,
                "sensor_height": sensor_height,
                "max_scans": max_scans,
                "layout": layout,
                "sensor": sensor,
                "designs": designs,
                "vibration_deg": vibration_deg,
                "azimuth_jitter_deg": azimuth_jitter_deg,
                "range_noise": range_noise,
                "dropout": dropout,
            },
            "frames": {
                "note": "'center'/'min'/'max' are in the first scan's sensor frame (= KISS-ICP's odometry frame); "
                "'world_*' in the building frame (x along the corridor, z up, floor z=0); sizes are world-axis "
                "extents, 'yaw' rotates them into the first-scan frame",
                "T_world_first_scan": np.round(T_w_first, 9).tolist(),
            },
            "floor_z": {"world": 0.0, "first_scan": round(float(-T_w_first[2, 3]), 4)},
            "ceiling_z": {"world": CEILING_Z, "first_scan": round(float(CEILING_Z - T_w_first[2, 3]), 4)},
            "sensor_height": sensor_height,
            "lidar": asdict(lidar)
            | {
                "sensor": sensor,
                "model": model.name,
                "rings": model.rings,
                "vertical_fov_deg": [min(model.elevations_deg), max(model.elevations_deg)],
                "point_step": lidar.point_step,
                "topic": model.topic,
                "frame_id": model.frame_id,
            },
            "corridor": {"world_min": corridor_lo, "world_max": corridor_hi} | local_bounds(corridor_lo, corridor_hi),
            "rooms": rooms_out,
            "objects": objects,
            "log_sha256": log_fingerprint(out),  # eval refuses this scene for a store built from another log
            "gt": gt_path.name,
            "summary": {
                "log": out.name,
                "scans": n_scans,
                "points": n_points,
                "duration_s": result.duration_s,
                "path_length_m": round(path_length, 3),
                "bytes": result.bytes,
            },
        }
        if cam is not None:
            model_cam = cam.renderer.camera
            doc["camera"] = {
                "topic": sim_camera.TOPIC,
                "frame_id": sim_camera.FRAME_ID,
                "width": model_cam.width,
                "height": model_cam.height,
                "hfov_deg": model_cam.hfov_deg,
                "rate_hz": model_cam.rate_hz,
                "frames": cam.frames,
                "info_topic": sim_camera.INFO_TOPIC,
                "mount": "offset from the lidar in its axes, optical axis along the sensor's x (forward)",
                "mount_m": list(model_cam.mount),
                "label_colours": {k: list(v) for k, v in sim_camera.LABEL_COLOURS.items()},
            }
        SceneFile.model_validate(doc)  # never write a scene that eval would refuse to read
        scene_path.write_text(jsonio.dumps(doc, indent=1) + "\n")
        return result
