"""``graph.json``: a store's graph (networkx node-link JSON, edges under ``edges``) and its provenance
(the graph attributes: how the store was built), and the summary ``datagraph info`` prints of it.

The build writes a ``GraphFile`` (``build.pipeline``), the store validates every graph.json it loads
against it (``graph.store.load_store``), and ``Store.info`` returns a ``StoreInfo``. Every part of
the provenance is a record of its own (scans, loop closure, odometry health, segmentation, frames,
...): a part added later is a new record and a new field with a default, so that stores written
before it still load. A store written before a part existed has it as ``None`` (``loop_closure``,
``odometry_health``) or at its defaults.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, Strict, field_validator

from datagraph_cli.formats.base import Count, Flag, Num, Quat, Record, Text, Vec2, Vec3

FORMAT_VERSION = 1

# Odometry-frame coordinates and edge lengths: a mission spans kilometres, never 10,000 km; a bound
# keeps extents, distances and their sums finite (and a render's pixels in range).
MAX_COORD_M = 1e7
Coord = Annotated[float, Strict(), Field(allow_inf_nan=False, ge=-MAX_COORD_M, le=MAX_COORD_M)]
Position = tuple[Coord, Coord, Coord]


# -- nodes and edges ------------------------------------------------------------------------------
def _store_relative(v: str, what: str) -> str:
    """``v`` as a path relative to the store that stays inside it (ValueError otherwise)."""
    if any(ord(c) < 32 or ord(c) == 127 for c in v):
        raise ValueError(f"{what} path {v!r} contains a control character (NUL, newline, ...)")
    p = Path(v)
    if p.is_absolute() or v.startswith(("/", "\\")) or ".." in p.parts or ":" in v:
        raise ValueError(f"{what} path {v!r} must be relative to the store and stay inside it")
    return v


class KeyframeRecord(Record):
    """One camera keyframe of a node: ``nodes/NNNNN_<camera>_<k>.jpg`` and where it was taken."""

    file: str = Field(max_length=4096, description="the JPEG's path, relative to the store")
    topic: Text = Field(description="the Image or CompressedImage topic it was read from")
    camera: Text = Field(description="the camera's short name in the file name")
    stamp: Num = Field(description="the image's header stamp, s")
    frame_id: Text = Field(default="", description="the image's header frame_id")
    position: Position = Field(description="the robot's (lidar's) position at the stamp, odometry frame, m")
    orientation: Quat = Field(description="the robot's orientation at the stamp, quaternion qx qy qz qw")
    width: Count = Field(description="px")
    height: Count = Field(description="px")
    sha256: Text = Field(description="sha256 of the JPEG bytes")
    sharpness: Num | None = Field(default=None, description="variance of the Laplacian (grey, <= 160 px)")

    @field_validator("file")
    @classmethod
    def _relative_inside(cls, v: str) -> str:
        return _store_relative(v, "keyframe")


class NodeRecord(Record):
    """One node: a place, its pose and its cloud (``nodes/<id>.ply``)."""

    id: Count
    position: Position = Field(description="sensor position of the member scan nearest the node's centre, m")
    orientation: Quat = Field(description="quaternion qx qy qz qw of that scan")
    anchor_position: Position | None = Field(default=None, description="position of the scan that opened the node")
    time_range: Vec2 = Field(description="first and last scan time of the node, s")
    visits: list[Vec2] = Field(default=[], description="[start, end] s of each visit (the robot came back)")
    scans: Count
    points: Count
    voxel_size: Num | None = Field(default=None, description="voxel (m) the node's cloud was thinned to")
    ply: str = Field(max_length=4096, description="the cloud's path, relative to the store")
    content_hash: Text = Field(default="", description="sha256 of the PLY bytes")
    degraded: Flag = Field(default=False, description="built (in part) from scans where the odometry was degraded")
    keyframes: list[KeyframeRecord] = Field(
        default=[], description="camera images taken while the robot was in this place (none: no camera read)"
    )

    @field_validator("ply")
    @classmethod
    def _relative_inside(cls, v: str) -> str:
        return _store_relative(v, "ply")


class EdgeRecord(Record):
    """An edge between two nodes: driven between (traversed) or near and clear (proximity)."""

    source: Count
    target: Count
    distance_m: Num = Field(ge=0, le=MAX_COORD_M)
    kind: Literal["traversed", "proximity"]


# -- provenance parts -----------------------------------------------------------------------------
class LogRecord(Record):
    """The log the store was built from."""

    path: Text | None = None
    name: Text | None = None
    sha256: Text | None = None


class KissIcpData(Record):
    max_range: Num | None = None
    min_range: Num | None = None
    deskew: Flag | None = None


class KissIcpRegistration(Record):
    max_num_iterations: Count | None = None
    convergence_criterion: Num | None = None
    max_num_threads: Count | None = None


class KissIcpMapping(Record):
    voxel_size: Num | None = None
    max_points_per_voxel: Count | None = None


class KissIcpThreshold(Record):
    fixed_threshold: Num | None = None
    initial_threshold: Num | None = None
    min_motion_th: Num | None = None


class KissIcpRecord(Record):
    """KISS-ICP's whole configuration, as its ``KISSConfig.model_dump()`` gives it."""

    data: KissIcpData = KissIcpData()
    registration: KissIcpRegistration = KissIcpRegistration()
    mapping: KissIcpMapping = KissIcpMapping()
    adaptive_threshold: KissIcpThreshold = KissIcpThreshold()


class OdometryRecord(Record):
    """datagraph's own odometry settings beside KISS-ICP's (``build.odometry.OdometryConfig``)."""

    redeskew_deg: Num | None = None


class SegmentationRecord(Record):
    """The settings places were cut with (``build.places.SegmentConfig``; a test keeps the two in step)."""

    node_spacing: Num | None = None
    snapshot_radius: Num | None = None
    node_voxel: Num | None = None
    max_points_per_node: Count | None = None
    proximity_radius: Num | None = None
    robot_radius: Num | None = None
    robot_height: Num | None = None
    grid_cell: Num | None = None
    keyframe_distance: Num | None = None
    keyframe_angle: Num | None = None
    saturated_keyframe_factor: Num | None = None
    map_keyframe_distance: Num | None = None
    map_keyframe_angle: Num | None = None


class LoopClosureSettings(Record):
    """The settings loops were closed with (``build.loop_closure.LoopClosureConfig`` but ``enabled``)."""

    local_map_length: Num | None = None
    local_map_voxel: Num | None = None
    density_map_resolution: Num | None = None
    density_threshold: Num | None = None
    hamming_distance_threshold: Count | None = None
    inliers_threshold: Count | None = None
    top_k: Count | None = None
    max_verified: Count | None = None
    ground_voxel: Num | None = None
    icp_voxel: Num | None = None
    icp_distance: Num | None = None
    overlap_voxel: Num | None = None
    overlap_threshold: Num | None = None
    gate_m: Num | None = None
    gate_fraction: Num | None = None
    gate_deg: Num | None = None
    gate_deg_per_m: Num | None = None
    gate_max_m: Num | None = None
    gate_max_deg: Num | None = None
    confirm_m: Num | None = None
    confirm_deg: Num | None = None
    confirm_window: Count | None = None
    max_residual_m: Num | None = None
    max_residual_deg: Num | None = None
    max_stretch_m: Num | None = None
    max_stretch_deg: Num | None = None


class LibrariesRecord(Record):
    """Versions of the loop-closure libraries."""

    map_closures: Text | None = None
    gtsam: Text | None = None


class ClosureRecord(Record):
    """One loop-closure candidate between two local maps, accepted or not and why."""

    times: Vec2 = Field(description="the two maps' middle times, s")
    spans: tuple[Vec2, Vec2] = Field(description="the two maps' [start, end] times, s")
    maps: tuple[Count, Count] = Field(description="the two maps' indices (reference, query)")
    correction_m: Num | None = None
    correction_deg: Num | None = None
    inliers: Count | None = None
    overlap: Num | None = None
    accepted: Flag
    reason: Text = ""


class FallbackWorst(Record):
    """The check a solution failed worst: a closure's residual or a local map's stretch."""

    what: Text
    maps: tuple[Count, Count]
    m: Num
    deg: Num


class FallbackRecord(Record):
    """Closures dropped because the optimised solution with them failed its check."""

    maps: list[Count] = []
    spans: list[Vec2] = []
    closures: list[tuple[Count, Count]] = []
    worst: FallbackWorst | None = None


class LoopClosureRecord(Record):
    """What loop closure did: settings, libraries, local maps, every candidate and the corrections."""

    enabled: Flag = False
    libraries: LibrariesRecord | None = None
    settings: LoopClosureSettings | None = None
    local_maps: Count | None = None
    candidates: Count | None = None
    closures: list[ClosureRecord] = []
    accepted: Count | None = None
    fallbacks: list[FallbackRecord] = []
    plausible: Flag | None = Field(default=None, description="false when closures were dropped as implausible")
    applied: Flag | None = Field(
        default=None,
        description="true when the optimised trajectory replaced the odometry's; false when every accepted "
        "closure agreed with the odometry within a closure's precision (the odometry is kept)",
    )
    final_correction_m: Num | None = None
    final_correction_deg: Num | None = None
    largest_correction_m: Num | None = None
    largest_correction_deg: Num | None = None


class HealthSpan(Record):
    """A stretch of the log where the odometry cannot be trusted."""

    time: Vec2 = Field(description="[start, end] in log time, s")
    from_start_s: Vec2 = Field(description="[start, end] s from the first scan")
    reasons: list[Text] = []
    correction_m: Num = 0.0
    correction_deg: Num = 0.0


class SpanRepairRecord(Record):
    """What the repair of degraded odometry (``build.repair``) made of one degraded span."""

    time: Vec2 = Field(description="[start, end] in log time, s")
    from_start_s: Vec2 = Field(description="[start, end] s from the first scan")
    reasons: list[Text] = []
    repaired: Flag = Field(description="its scans were re-registered onto the trusted map around it: not degraded")
    why: Text = Field(description="'repaired', or why not")
    scans: Count = Field(default=0, description="kept scans (keyframes) of the span")
    fitted: Count = Field(
        default=0, description="those that fit the map, in time order, before the first that did not (all: repaired)"
    )
    map_scans: Count = Field(default=0, description="trusted keyframes around the span in its map")
    worst_fitness: Num | None = Field(default=None, description="the lowest share of a scan's points on the map")
    largest_correction_m: Num = Field(default=0.0, description="the largest move of a fitting scan, m")
    largest_correction_deg: Num = 0.0


class HealthThresholds(Record):
    registration_jump_m: Num | None = None
    registration_jump_deg: Num | None = None
    local_map_correction_m: Num | None = None
    local_map_correction_deg: Num | None = None


class OdometryHealthRecord(Record):
    """Where the registered trajectory cannot be trusted (``build.health``)."""

    degraded: Flag = False
    spans: list[HealthSpan] = Field(default=[], description="the spans still degraded (not repaired)")
    repairs: list[SpanRepairRecord] = Field(
        default=[], description="every degraded span found and whether it was repaired (absent: before repair)"
    )
    largest_correction_m: Num | None = None
    largest_correction_deg: Num | None = None
    largest_registration_jump_m: Num | None = None
    largest_registration_jump_deg: Num | None = None
    thresholds: HealthThresholds | None = None


class DecodeFailure(Record):
    index: Count
    reason: Text


class ReaderCounts(Record):
    """The log reader's counts."""

    messages_read: Count | None = None
    scans_decoded: Count | None = None
    decode_failures: Count = 0
    decode_failure_examples: list[DecodeFailure] = []
    empty_scans: Count = 0
    skipped_chunks: Count = 0
    skipped_chunk_examples: list[Text] = []


class ScanCounts(Record):
    """Scans read, registered, and skipped or not deskewed, and why."""

    read: Count | None = None
    registered: Count | None = None
    skipped_too_few_points: Count = 0
    skipped_out_of_order: Count = 0
    skipped_duplicate: Count = Field(default=0, description="the stamp of the scan before again (a repeated message)")
    no_deskew_equal_times: Count = 0
    no_deskew_time_count_mismatch: Count = 0
    no_deskew_no_times: Count = 0
    no_deskew_absurd_times: Count = 0
    redeskewed: Count = 0  # passes that deskewed a scan again with its own motion
    unread_time_fields: list[Text] = []
    reader: ReaderCounts | None = None

    def skipped(self) -> dict[str, int]:
        """The scans skipped, by reason (``too_few_points``, ``out_of_order``), those with any."""
        out = {k[len("skipped_") :]: v for k, v in self.to_json().items() if k.startswith("skipped_")}
        return {k: v for k, v in out.items() if isinstance(v, int) and not isinstance(v, bool) and v}


class FramesRecord(Record):
    """What each coordinate and time in the store means, in words."""

    odometry_frame: Text | None = None
    node_position: Text | None = None
    node_orientation: Text | None = None
    node_anchor_position: Text | None = None
    ply: Text | None = None
    trajectory_stamps: Text | None = None
    trajectories: Text | None = None


class CameraInfoRecord(Record):
    """A camera's calibration, as its ``sensor_msgs/CameraInfo`` gives it (the first message read)."""

    topic: Text = Field(description="the CameraInfo topic")
    frame_id: Text = ""
    width: Count = Field(description="the calibrated image's width, px (keyframes of another size are scaled)")
    height: Count = Field(description="px")
    distortion_model: Text = Field(default="", description="plumb_bob, rational_polynomial, equidistant, ...")
    d: list[Num] = Field(default=[], description="distortion coefficients")
    k: Annotated[list[Num], Field(min_length=9, max_length=9)] = Field(
        description="intrinsic matrix, 3x3 row-major: fx 0 cx, 0 fy cy, 0 0 1 (px)"
    )
    p: list[Num] = Field(default=[], description="projection matrix of the rectified image, 3x4 row-major")


class ExtrinsicRecord(Record):
    """Where a camera sits: the pose of the image's frame in the lidar's frame, p_lidar = R p_camera + t.

    The image's frame is the optical frame of ROS's convention (z along the optical axis, x right, y
    down in the image)."""

    parent_frame: Text = Field(description="the lidar's frame (the scans' frame_id)")
    child_frame: Text = Field(description="the camera's frame (the images' frame_id)")
    translation: Vec3 = Field(description="t, m")
    rotation: Quat = Field(description="R as a quaternion qx qy qz qw")
    source: Literal["tf_static", "option"] = Field(description="the log's /tf_static, or --camera-extrinsic")
    chain: list[Text] = Field(default=[], description="the /tf_static frames passed, lidar's first")


class CameraTopicRecord(Record):
    """What one camera topic gave the build."""

    topic: Text
    camera: Text = Field(description="its short name in the keyframes' file names")
    frame_id: Text = ""
    images: Count = Field(description="messages read on the topic")
    decode_failures: Count = 0
    first_failure: Text | None = None
    outside_trajectory: Count = Field(default=0, description="images stamped outside the trajectory")
    in_no_place: Count = Field(default=0, description="images stamped in no node's visit")
    placed: Count = Field(default=0, description="images that fell in a node's visit")
    judged: Count | None = Field(
        default=None,
        description="placed images decoded and judged for sharpness (the others left undecoded, by pose and stamp)",
    )
    keyframes: Count = 0
    choice: Literal["cover", "spread"] | None = Field(
        default=None,
        description="how the keyframes were chosen: cover (to show the most of the node's lidar cloud: a calibrated "
        "camera with an extrinsic) or spread (in heading and time)",
    )
    info: CameraInfoRecord | None = Field(default=None, description="None: the log has no CameraInfo for it")
    extrinsic: ExtrinsicRecord | None = Field(default=None, description="None: neither /tf_static nor given")
    notes: list[Text] = Field(default=[], description="why the calibration or the extrinsic is missing")


class CameraRecord(Record):
    """The camera images read into the nodes (``build.camera``)."""

    topics: list[CameraTopicRecord] = []
    keyframes_per_node: Count | None = Field(default=None, description="at most, per node and camera")
    max_size: Count | None = Field(default=None, description="a keyframe's long side at most, px")
    keyframes: Count = Field(default=0, description="keyframes in the store")


class Provenance(Record):
    """The graph attributes of graph.json: how the store was built."""

    format_version: Count | None = None
    datagraph_version: Text | None = None
    created: Text | None = None
    log: LogRecord = LogRecord()
    topic: Text | None = None
    truncated: Flag = False
    kiss_icp: KissIcpRecord | None = None
    odometry: OdometryRecord | None = Field(default=None, description="None: built before the record existed")
    segmentation: SegmentationRecord | None = None
    loop_closure: LoopClosureRecord | None = None
    odometry_health: OdometryHealthRecord | None = None
    sensor_height_m: Num | None = None
    scans: ScanCounts = ScanCounts()
    time_span: Vec2 | None = None
    duration_s: Num | None = None
    path_length_m: Num | None = None
    frames: FramesRecord | None = None
    store_id: Text | None = None
    camera: CameraRecord | None = Field(default=None, description="None: built without camera images")

    @field_validator("loop_closure", "odometry_health", mode="before")
    @classmethod
    def _empty_is_absent(cls, v: object) -> object:
        return None if v == {} else v  # stores of an early version wrote {} before the part existed


class GraphFile(Record):
    """A whole graph.json."""

    directed: Flag = False
    multigraph: Flag = False
    graph: Provenance
    nodes: list[NodeRecord]
    edges: list[EdgeRecord]


# -- what `info` shows ----------------------------------------------------------------------------
class LoopClosureSummary(Record):
    """What ``info`` shows of the loop closure record."""

    enabled: Flag | None = None
    local_maps: Count | None = None
    candidates: Count | None = None
    accepted: Count | None = None
    largest_correction_m: Num | None = None
    largest_correction_deg: Num | None = None
    plausible: Flag | None = None
    applied: Flag | None = None

    @classmethod
    def of(cls, lc: LoopClosureRecord | None) -> LoopClosureSummary | None:
        """None for stores built before loop closure was recorded; only the fields the store has."""
        if lc is None:
            return None
        return cls.model_validate(lc.model_dump(include=set(cls.model_fields), exclude_unset=True))

    def to_json(self) -> dict:
        return self.model_dump(mode="json", exclude_unset=True)


class HealthSummary(Record):
    """What ``info`` shows of the odometry health record."""

    degraded: Flag
    spans: list[Vec2] = Field(description="[start, end] s from the first scan of each degraded span")
    repaired: list[Vec2] = Field(default=[], description="[start, end] s from the first scan of each span repaired")
    largest_correction_m: Num | None = None
    largest_correction_deg: Num | None = None
    degraded_nodes: list[Count] = []

    @classmethod
    def of(cls, health: OdometryHealthRecord | None, degraded_nodes: list[int]) -> HealthSummary | None:
        if health is None:
            return None
        return cls(
            degraded=health.degraded,
            spans=[s.from_start_s for s in health.spans],
            repaired=[r.from_start_s for r in health.repairs if r.repaired],
            largest_correction_m=health.largest_correction_m,
            largest_correction_deg=health.largest_correction_deg,
            degraded_nodes=degraded_nodes,
        )


class CameraStatus(Record):
    """What ``datagraph info`` says of one camera: whether a detection pointed at in its photographs
    can be placed by the lidar (it needs the calibration and the extrinsic)."""

    topic: Text
    keyframes: Count = Field(description="this camera's keyframes in the store")
    calibrated: Flag = Field(description="the log's CameraInfo for it was read")
    extrinsic: Literal["tf_static", "option"] | None = Field(description="where its extrinsic came from; None: none")
    choice: Literal["cover", "spread"] | None = Field(
        default=None, description="how its keyframes were chosen (graph.camera.topics[].choice); None: not recorded"
    )


class StoreInfo(Record):
    """``Store.info()``: a store summed up (``datagraph info``; ``--json`` prints ``to_json``)."""

    store: Text
    nodes: Count
    edges: Count
    edges_by_kind: dict[str, Count]
    components: Count
    extent_m: Vec3
    path_length_m: Num | None = None
    scans: ScanCounts = ScanCounts()
    time_span: Vec2 | None = None
    duration_s: Num | None = None
    log: LogRecord = LogRecord()
    topic: Text | None = None
    points: Count
    truncated: Flag = False
    format_version: Count | None = None
    datagraph_version: Text | None = None
    store_id: Text | None = None
    loop_closure: LoopClosureSummary | None = None
    odometry_health: HealthSummary | None = None
    camera_topics: list[Text] = Field(default=[], description="the image topics the nodes' keyframes come from")
    keyframes: Count = Field(default=0, description="camera keyframes in the store")
    cameras: list[CameraStatus] = Field(default=[], description="each camera topic's keyframes and calibration")

    def to_json(self) -> dict:
        """The scans and loop-closure records with the fields the store has (no defaults added)."""
        out = self.model_dump(mode="json")
        out["scans"] = self.scans.model_dump(mode="json", exclude_unset=True)
        if self.loop_closure is not None:
            out["loop_closure"] = self.loop_closure.to_json()
        return out
