"""The simulator's scene file, ``<stem>_scene.json``: the building's rooms, corridor and labelled
objects as boxes, in the first scan's sensor frame (KISS-ICP's odometry frame; ``min``/``max``/
``center``) and in the building frame (``world_*``), with the log's sha256 and the ground truth's name.

``sim.simulate`` writes it (validated against ``SceneFile`` before it is written) and ``eval.truth``
reads it through the same model. Scene files older than a field have its default.
"""

from __future__ import annotations

from pydantic import Field

from datagraph_cli.formats.base import Count, Flag, Num, Record, Text, Vec3


class Box(Record):
    """An axis-aligned box: first-scan frame (``min``, ``max``) and building frame (``world_*``)."""

    world_min: Vec3 | None = None
    world_max: Vec3 | None = None
    min: Vec3
    max: Vec3


class Room(Box):
    index: Count
    name: Text = ""
    side: Text | None = None
    empty: Flag | None = None
    gas_cylinders: Flag | None = None
    visited: Flag | None = None
    door_x: Num | None = None
    kind: Text = "office"
    space: Count | None = Field(
        default=None, description="the open space it is part of (a hall's halves share one); null: its own"
    )


class SceneObject(Record):
    label: Text
    room: Count | None = Field(default=None, description="the room it stands in; null: the corridor")
    center: Vec3
    size: Vec3 = Field(description="world-axis extents, m")
    yaw: Num | None = Field(default=None, description="rotates the world-axis sizes into the first-scan frame")
    world_center: Vec3 | None = None
    world_size: Vec3 | None = None


class SceneParameters(Record):
    """The ``datagraph simulate`` options the log was made with."""

    rooms: Count | None = None
    seed: int | None = None
    laps: Count | None = None
    rate_hz: Num | None = None
    columns: Count | None = None
    max_range: Num | None = None
    speed: Num | None = None
    sensor_height: Num | None = None
    max_scans: Count | None = None
    layout: Text | None = None
    sensor: Text | None = None
    designs: Count | None = None
    vibration_deg: Num | None = None
    azimuth_jitter_deg: Num | None = None
    range_noise: Num | None = None
    dropout: Num | None = None


class SceneFrames(Record):
    note: Text = ""
    T_world_first_scan: list[list[Num]] | None = None


class Heights(Record):
    world: Num
    first_scan: Num


class SceneLidar(Record):
    """The simulated lidar (``sim.lidar.Lidar``) and what it looks like on the log."""

    rate_hz: Num | None = None
    columns: Count | None = None
    max_range: Num | None = None
    min_range: Num | None = None
    range_noise: Num | None = None
    angle_noise_deg: Num | None = None
    model: Text | None = None
    rings: Count | None = None
    vertical_fov_deg: tuple[Num, Num] | None = None
    topic: Text | None = None
    frame_id: Text | None = None
    sensor: Text | None = None
    point_step: Count | None = None
    azimuth_jitter_deg: Num | None = None
    dropout: Num | None = None


class SceneCamera(Record):
    """The simulated camera (``sim.camera.PinholeCamera``) and where it is on the log."""

    topic: Text | None = None
    frame_id: Text | None = None
    info_topic: Text | None = None
    width: Count
    height: Count
    hfov_deg: Num
    rate_hz: Num | None = None
    frames: Count | None = None
    mount: Text | None = None
    mount_m: Vec3 = Field(
        default=(0.0, 0.0, 0.0), description="the camera in the lidar's axes, m (absent: at the lidar)"
    )
    label_colours: dict[str, list[Count]] = {}


class SceneSummary(Record):
    log: Text | None = None
    scans: Count | None = None
    points: Count | None = None
    duration_s: Num | None = None
    path_length_m: Num | None = None
    bytes: Count | None = None


class SceneFile(Record):
    """A whole scene file."""

    generator: Text | None = None
    parameters: SceneParameters | None = None
    frames: SceneFrames | None = None
    floor_z: Heights | None = None
    ceiling_z: Heights | None = None
    sensor_height: Num | None = None
    lidar: SceneLidar | None = None
    corridor: Box
    rooms: list[Room]
    objects: list[SceneObject]
    log_sha256: Text | None = Field(default=None, description="eval refuses the scene for a store of another log")
    gt: Text | None = Field(default=None, description="the ground-truth trajectory's file name, beside the scene")
    summary: SceneSummary | None = None
    camera: SceneCamera | None = Field(default=None, description="simulate --camera: the camera's model")
