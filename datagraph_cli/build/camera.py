"""Camera keyframes per node: the images taken while the robot was in each place, a few of them.

After the places are cut (``build.pipeline``'s stage 3), each camera topic is read once more, in log
order. An image belongs to the place whose visit spans its header stamp (a visit's ends padded by
``VISIT_PAD_S``: the camera and the lidar do not tick together); where two places' visits span it, to
the one nearest the robot's position then (the final trajectory, interpolated). Images outside the
trajectory, or in no place's visit, are counted and left out.

Choosing: per place a few candidates are kept as the images stream by (at most
``CANDIDATES_PER_KEYFRAME`` x keyframes), and candidates much blurrier than the place's sharpest
(variance of the Laplacian: motion blur lowers it) are never keyframes.

* A calibrated camera (CameraInfo) with an extrinsic: the keyframes that together show the most of
  the node's own lidar cloud (``build.cover.CoverChoice``), judged from each image's pose before it is
  decoded; where coverage cannot tell them apart, the spread below picks.
* Otherwise (``KeyframeChoice``), spread in heading and time: past the capacity, the two nearest in
  (heading, time) are merged into the sharper; at the end the keyframes are picked farthest-first
  from the sharpest. Once a place's pool is full, an image within ``JUDGE_STEP`` in (heading, time)
  of the last one judged there is not decoded, unless that one was blurred (below ``BLUR_RATIO`` of
  the place's sharpest so far): at 10 Hz consecutive frames have nearly the same heading, time and
  motion blur, the merge would keep only one of such twins, and on a visit of more than a few
  seconds a full pool's candidates lie farther apart than the step. So the spread decodes one frame
  per step of the way, not every frame, and a blurred stretch is still looked at frame by frame until
  a sharp one comes.

So memory holds a bounded number of small records per place; the candidates' image bytes wait in the
store's temporary folder, not in memory.

Each keyframe is written as ``nodes/NNNNN_<camera>_<k>.jpg`` (node id on five digits, ``k`` in time
order), at most ``max_size`` px on its long side; a JPEG that fits is copied as logged.
"""

from __future__ import annotations

import hashlib
import io
import math
import re
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from datagraph_cli.build.cover import CoverChoice, CoverTarget, in_view
from datagraph_cli.build.extrinsic import EXTRINSIC_FORM, CameraModel, camera_model, check_extrinsic, parse_extrinsic
from datagraph_cli.errors import LogError
from datagraph_cli.geometry.camera import CameraGeometry
from datagraph_cli.io.images import CameraFrame, sharpness
from datagraph_cli.io.logs import LogReader, ReadStats
from datagraph_cli.io.trajectory import rotation_to_quaternion

VISIT_PAD_S = 0.3  # an image up to this long before or after a visit's scans still belongs to it
CANDIDATES_PER_KEYFRAME = 3  # candidates kept per place, per keyframe wanted
HEADING_SCALE_DEG = 45.0  # (heading, time) distance: 45 degrees of heading count as ...
TIME_SCALE_S = 2.0  # ... 2 s of time
JUDGE_STEP = 0.25  # the spread decodes one image per this (heading, time) distance (0.5 s, or 11 degrees)
LIDAR_PICTURE_ASPECT = 8  # an image this many times as wide as tall is a lidar's picture, not a photograph
BLUR_RATIO = 0.35  # a candidate below this share of the place's sharpest is taken as blurred
JPEG_QUALITY = 90


class CameraConfig(BaseModel):
    """Which camera topics are read and how many keyframes each node keeps."""

    model_config = ConfigDict(allow_inf_nan=False)

    enabled: bool = Field(default=True, description="read camera images into the nodes (False: --no-camera)")
    topics: list[str] | None = Field(
        default=None, description="Image/CompressedImage topics to read; default: every image topic of the log"
    )
    keyframes: int = Field(default=4, ge=1, le=32, description="keyframes per node and camera")
    choice: Literal["cover", "spread"] = Field(
        default="cover",
        description="cover: a calibrated camera's keyframes (CameraInfo and an extrinsic) are those that show the "
        "most of the node's lidar cloud; spread: every camera's are spread in heading and time (as a camera "
        "without calibration or extrinsic always is)",
    )
    max_size: int = Field(default=1024, ge=64, le=8192, description="a keyframe's long side at most, px")
    extrinsics: dict[str, tuple[float, float, float, float, float, float, float]] = Field(
        default={},
        description="camera topic -> x, y, z, qx, qy, qz, qw: the image's (optical) frame in the lidar frame "
        "(m, unit quaternion); wins over the log's /tf_static (on the command line: --camera-extrinsic "
        f"{EXTRINSIC_FORM})",
    )

    @field_validator("extrinsics", mode="before")
    @classmethod
    def _extrinsics(cls, v: Any) -> Any:
        """``TOPIC=x,y,z,qx,qy,qz,qw`` texts (the command line's) or a mapping (a config file's)."""
        if isinstance(v, (list, tuple)):
            pairs = [parse_extrinsic(t) if isinstance(t, str) else t for t in v]
            v = dict(pairs) if all(isinstance(p, tuple) and len(p) == 2 for p in pairs) else v
        if isinstance(v, dict):
            return {str(k): check_extrinsic(x, what=f"the extrinsic of {k}") for k, x in v.items()}
        return v


@dataclass
class Keyframe:
    """A keyframe written into the store: what graph.json records of it."""

    node: int
    file: str  # relative to the store
    topic: str
    camera: str
    stamp_ns: int
    frame_id: str
    pose: np.ndarray  # the robot's 4x4 pose at the stamp (final trajectory, odometry frame)
    width: int
    height: int
    sha256: str
    sharpness: float

    def record(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "topic": self.topic,
            "camera": self.camera,
            "stamp": self.stamp_ns / 1e9,
            "frame_id": self.frame_id,
            "position": [round(float(v), 4) for v in self.pose[:3, 3]],
            "orientation": [round(v, 6) for v in rotation_to_quaternion(self.pose[:3, :3])],
            "width": self.width,
            "height": self.height,
            "sha256": self.sha256,
            "sharpness": round(self.sharpness, 2),
        }


@dataclass
class TopicCounts:
    """What one camera topic gave: images read, decoded, placed; why the others were left out."""

    topic: str
    camera: str
    frame_id: str = ""
    images: int = 0
    decode_failures: int = 0
    first_failure: str | None = None
    outside_trajectory: int = 0
    in_no_place: int = 0
    placed: int = 0
    judged: int = 0  # placed images decoded for their sharpness
    keyframes: int = 0
    choice: str = "spread"  # "cover" or "spread" (CameraConfig.choice)


@dataclass
class CameraResult:
    """The keyframes of every node, and each topic's counts."""

    keyframes: dict[int, list[Keyframe]] = field(default_factory=dict)
    topics: list[TopicCounts] = field(default_factory=list)
    models: dict[str, CameraModel] = field(default_factory=dict)  # by topic: calibration and extrinsic
    config: CameraConfig = field(default_factory=CameraConfig)

    @property
    def total(self) -> int:
        return sum(len(v) for v in self.keyframes.values())


def camera_names(topics: Sequence[str]) -> dict[str, str]:
    """A short file-safe name per topic: ``/front/image_raw/compressed`` -> ``front``; topics whose
    short names clash keep their whole name (``/a/image`` and ``/b/image``: ``a``, ``b``)."""
    generic = {"image", "image_raw", "image_color", "image_rect", "image_rect_color", "compressed", "color", "rgb"}

    def short(topic: str) -> str:
        parts = [p for p in topic.split("/") if p]
        kept = [p for p in parts if p.lower() not in generic] or parts or ["camera"]
        return _safe("_".join(kept[:2])) or "camera"

    names = {t: short(t) for t in topics}
    if len(set(names.values())) < len(names):
        names = {t: _safe("_".join(p for p in t.split("/") if p)) or "camera" for t in topics}
    taken = list(names.values())
    for i, t in enumerate(topics):  # still clashing (names differing only in punctuation): numbered
        if taken.count(names[t]) > 1:
            names[t] = f"{names[t]}{i}"
    return names


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_")[:40]


@dataclass(slots=True)
class _Candidate:
    stamp_ns: int
    heading_deg: float
    sharpness: float
    path: Path  # the source bytes, in the temporary folder
    kind: str
    frame_id: str
    width: int
    height: int


def _distance(a: _Candidate, b: _Candidate) -> float:
    return _apart(a.stamp_ns, a.heading_deg, b.stamp_ns, b.heading_deg)


def _apart(stamp_a: int, heading_a: float, stamp_b: int, heading_b: float) -> float:
    """The (heading, time) distance: ``HEADING_SCALE_DEG`` of heading and ``TIME_SCALE_S`` each count 1."""
    dh = abs((heading_a - heading_b + 180.0) % 360.0 - 180.0)
    return dh / HEADING_SCALE_DEG + abs(stamp_a - stamp_b) / 1e9 / TIME_SCALE_S


class KeyframeChoice:
    """One place's candidates, kept spread in heading and time as images arrive (see the module)."""

    def __init__(self, keyframes: int) -> None:
        self.keyframes = keyframes
        self.capacity = CANDIDATES_PER_KEYFRAME * keyframes
        self.candidates: list[_Candidate] = []
        self.last: _Candidate | None = None  # the last image judged (offered)

    def wants(self, seen: np.ndarray | None, stamp_ns: int, heading_deg: float) -> bool:
        """Whether the image taken at ``stamp_ns`` facing ``heading_deg`` is worth decoding (``seen``:
        the cover's, unused): the pool has room, the last image judged was blurred, or this one is at
        least ``JUDGE_STEP`` from it in (heading, time) (the module says why)."""
        last = self.last
        if last is None or len(self.candidates) < self.capacity:
            return True
        # The merge always keeps the sharper of two, so the pool holds the sharpest image judged so far.
        if last.sharpness < BLUR_RATIO * max(c.sharpness for c in self.candidates):
            return True
        return _apart(stamp_ns, heading_deg, last.stamp_ns, last.heading_deg) >= JUDGE_STEP

    def blurred(self, sharpness: float) -> bool:
        """No image is refused as it comes: the blur test is made at the end, against the place's sharpest."""
        return False

    def offer(self, cand: _Candidate, seen: np.ndarray | None = None) -> _Candidate | None:
        """Take ``cand``; returns the candidate dropped to stay within capacity (maybe ``cand``)."""
        self.last = cand
        self.candidates.append(cand)
        if len(self.candidates) <= self.capacity:
            return None
        c = self.candidates
        heading = np.array([x.heading_deg for x in c])
        seconds = np.array([(x.stamp_ns - c[0].stamp_ns) / 1e9 for x in c])
        d = np.abs((heading[:, None] - heading[None, :] + 180.0) % 360.0 - 180.0) / HEADING_SCALE_DEG
        d += np.abs(seconds[:, None] - seconds[None, :]) / TIME_SCALE_S  # _distance, every pair
        d[np.tril_indices(len(c))] = np.inf
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        drop = int(i) if c[i].sharpness < c[j].sharpness else int(j)
        return c.pop(drop)

    def chosen(self) -> list[_Candidate]:
        """Up to ``keyframes`` candidates: the sharpest, then farthest-first among the sharp enough;
        in time order."""
        if not self.candidates:
            return []
        top = max(c.sharpness for c in self.candidates)
        rest = [c for c in self.candidates if c.sharpness >= BLUR_RATIO * top]
        picked: list[_Candidate] = []
        while rest and len(picked) < self.keyframes:
            far = spread_next(picked, rest)
            picked.append(far)
            rest.remove(far)
        return sorted(picked, key=lambda c: c.stamp_ns)


def spread_next(picked: Sequence[_Candidate], rest: Sequence[_Candidate]) -> _Candidate:
    """The next keyframe by spread: the sharpest first, then the one farthest in (heading, time) from
    those picked (the sharper of equals)."""
    if not picked:
        return max(rest, key=lambda c: c.sharpness)
    return max(rest, key=lambda c: (min(_distance(c, p) for p in picked), c.sharpness))


class PlaceIndex:
    """Which place an image stamp belongs to, and the robot's pose then (the final trajectory)."""

    def __init__(self, stamps: np.ndarray, poses: np.ndarray, places: Sequence[Any]) -> None:
        self.stamps = np.asarray(stamps, dtype=np.int64)
        self.poses = np.asarray(poses, dtype=np.float64)
        rows = [(t0, t1, i) for i, p in enumerate(places) for t0, t1 in p.visits]
        rows.sort()
        pad = int(VISIT_PAD_S * 1e9)
        self.t0 = np.array([r[0] - pad for r in rows], dtype=np.int64)
        self.t1 = np.array([r[1] + pad for r in rows], dtype=np.int64)
        self.which = np.array([r[2] for r in rows], dtype=np.int64)
        self.ids = [p.id for p in places]
        self.positions = np.array([(p.final_pose if p.final_pose is not None else p.pose)[:3, 3] for p in places])

    def pose_at(self, stamp_ns: int) -> np.ndarray | None:
        """The robot's pose at ``stamp_ns``: position interpolated between the two poses around it,
        rotation of the nearer; None outside the trajectory (beyond half a second of its ends)."""
        s = self.stamps
        if stamp_ns < s[0] - 500_000_000 or stamp_ns > s[-1] + 500_000_000:
            return None
        k = int(np.searchsorted(s, stamp_ns))
        if k <= 0 or k >= len(s):
            return self.poses[0 if k <= 0 else -1].copy()
        a, b = s[k - 1], s[k]
        w = 0.0 if b == a else (stamp_ns - a) / (b - a)
        pose = (self.poses[k - 1] if w < 0.5 else self.poses[k]).copy()
        pose[:3, 3] = (1 - w) * self.poses[k - 1][:3, 3] + w * self.poses[k][:3, 3]
        return pose

    def place_at(self, stamp_ns: int, position: np.ndarray) -> int | None:
        """The index of the place whose (padded) visit spans ``stamp_ns``, the nearest of several."""
        hit = np.flatnonzero((self.t0 <= stamp_ns) & (self.t1 >= stamp_ns))
        if not len(hit):
            return None
        cands = np.unique(self.which[hit])
        d = np.linalg.norm(self.positions[cands, :2] - position[:2], axis=1)
        return int(cands[int(np.argmin(d))])


def lidar_pictures(reader: LogReader, topics: Sequence[str]) -> dict[str, tuple[int, int]]:
    """The topics among ``topics`` whose first image is a spinning lidar's own picture, with its
    (width, height). An Ouster driver publishes its range, intensity and noise as images of one row
    per beam (16-128) by one column per azimuth step (512-4096): at least ``LIDAR_PICTURE_ASPECT``
    times as wide as tall, where a camera's photograph is 4:3 to 2:1 and a panorama's up to 4:1.
    Sent to a vision model as a photograph, such a picture would mislead it."""
    out = {}
    for topic in topics:
        first = next(reader.frames(topic), None)  # the generator, dropped, closes its read
        if first is not None and first.width >= LIDAR_PICTURE_ASPECT * first.height:
            out[topic] = (first.width, first.height)
    return out


def collect_keyframes(
    reader: LogReader,
    topics: Sequence[str],
    config: CameraConfig,
    stamps: np.ndarray,
    poses: np.ndarray,
    places: Sequence[Any],
    store_tmp: Path,
    on_image: Callable[[], None] | None = None,
    lidar_frame: str = "",
    clouds: Sequence[Path] | None = None,
) -> CameraResult:
    """Read each camera topic once and write every node's keyframes under ``store_tmp/nodes``, with
    each camera's CameraInfo and its extrinsic in ``lidar_frame`` (``build.extrinsic``). ``clouds``:
    each place's PLY (by place index), which a calibrated camera's keyframes are chosen to show
    (``build.cover``); without them, or for a camera without calibration or extrinsic, the keyframes
    are spread in heading and time."""
    result = CameraResult(config=config)
    if not topics or not places:
        return result
    index = PlaceIndex(stamps, poses, places)
    names = camera_names(topics)
    transforms = reader.static_transforms()
    targets = CoverTarget(clouds) if clouds is not None else None
    spool = store_tmp / "camera.spool"
    spool.mkdir(exist_ok=True)
    try:
        for topic in topics:
            counts = TopicCounts(topic, names[topic])
            result.topics.append(counts)
            first = next(reader.frames(topic), None)  # the images' frame: the extrinsic's child
            counts.frame_id = first.frame_id if first is not None else ""
            info, why = reader.camera_info(topic, counts.frame_id)
            model = camera_model(topic, counts.frame_id, lidar_frame, info, transforms, config.extrinsics, why)
            result.models[topic] = model
            camera = CameraGeometry.of_topic(topic, model.info, model.extrinsic)
            cover = None
            if config.choice == "cover" and targets is not None and not isinstance(camera, str):
                cover = (camera, targets)
                counts.choice = "cover"
            choices = _choose(reader, topic, config, index, counts, spool, on_image, cover)
            for place_idx, choice in choices.items():
                node = index.ids[place_idx]
                for k, cand in enumerate(choice.chosen()):
                    kf = _write(store_tmp, node, counts.camera, k, cand, topic, index, config.max_size)
                    result.keyframes.setdefault(node, []).append(kf)
                    counts.keyframes += 1
    finally:
        shutil.rmtree(spool, ignore_errors=True)
    return result


def check_extrinsic_topics(config: CameraConfig, topics: Sequence[str]) -> None:
    """LogError when ``--camera-extrinsic`` names a topic that is not a camera topic read."""
    for topic in config.extrinsics:
        if topic not in topics:
            read = ", ".join(topics) or "none"
            raise LogError(
                f"`camera_extrinsic` names {topic}, which is not a camera topic read (camera topics read: {read})",
                param="camera_extrinsic",
            )


def _choose(
    reader: LogReader,
    topic: str,
    config: CameraConfig,
    index: PlaceIndex,
    counts: TopicCounts,
    spool: Path,
    on_image: Callable[[], None] | None,
    cover: tuple[CameraGeometry, CoverTarget] | None = None,
) -> dict[int, KeyframeChoice | CoverChoice]:
    """Every placed image of ``topic`` offered to its place's choice: by what it shows of the place's
    cloud with ``cover`` (the calibrated camera and the clouds), else by spread. An image the choice
    does not want by its pose and stamp is never decoded; one it wants is judged for sharpness at a
    small size."""
    capacity = CANDIDATES_PER_KEYFRAME * config.keyframes

    def new_choice() -> KeyframeChoice | CoverChoice:
        if cover is None:
            return KeyframeChoice(config.keyframes)
        return CoverChoice(config.keyframes, capacity, BLUR_RATIO, spread_next)

    choices: dict[int, KeyframeChoice | CoverChoice] = {}
    sized: dict[tuple[int, int], CameraGeometry | str] = {}  # the calibration at each image size met
    stats = ReadStats()
    for frame in reader.frames(topic, stats):
        counts.images += 1
        if on_image is not None:
            on_image()
        pose = index.pose_at(frame.stamp_ns)
        if pose is None:
            counts.outside_trajectory += 1
            continue
        place = index.place_at(frame.stamp_ns, pose[:3, 3])
        if place is None:
            counts.in_no_place += 1
            continue
        counts.placed += 1
        choice = choices.setdefault(place, new_choice())
        seen = None
        if cover is not None:
            size = (frame.width, frame.height)
            if size not in sized:
                sized[size] = cover[0].at_size(*size)
            camera = sized[size]
            points = cover[1].points(place)
            # an image not of the calibration's aspect shows nothing known: it only fills a pool with room
            seen = in_view(points, camera, pose) if isinstance(camera, CameraGeometry) else np.zeros(len(points), bool)
        heading = math.degrees(math.atan2(pose[1, 0], pose[0, 0]))
        if not choice.wants(seen, frame.stamp_ns, heading):
            continue
        sharp = sharpness(frame.gray())
        counts.judged += 1
        if choice.blurred(sharp):
            continue
        path = spool / f"{counts.camera}_{frame.index}.{frame.kind}"
        cand = _Candidate(frame.stamp_ns, heading, sharp, path, frame.kind, frame.frame_id, frame.width, frame.height)
        dropped = choice.offer(cand, seen)
        if dropped is not cand:
            _spill(frame, path)
        if dropped is not None and dropped is not cand:
            dropped.path.unlink(missing_ok=True)
    counts.images += len(stats.failures)
    counts.decode_failures = len(stats.failures)
    if stats.failures:
        first = stats.failures[0]
        counts.first_failure = f"message {first.index}: {first.reason}"
    return choices


def _spill(frame: CameraFrame, path: Path) -> None:
    """A candidate's source into the temporary folder: compressed bytes as logged, raw pixels as .npy."""
    if frame.compressed is not None:
        path.write_bytes(frame.compressed)
    else:
        assert frame.pixels is not None
        with path.open("wb") as f:
            np.save(f, frame.pixels, allow_pickle=False)


def _write(
    store_tmp: Path,
    node: int,
    camera: str,
    k: int,
    cand: _Candidate,
    topic: str,
    index: PlaceIndex,
    max_size: int,
) -> Keyframe:
    from PIL import Image

    from datagraph_cli.io.images import _open_compressed

    rel = f"nodes/{node:05d}_{camera}_{k}.jpg"
    if cand.kind == "jpeg" and max(cand.width, cand.height) <= max_size:
        data = cand.path.read_bytes()  # as logged: no second compression
        width, height = cand.width, cand.height
    else:
        if cand.kind == "raw":
            img = Image.fromarray(np.load(cand.path, allow_pickle=False))
        else:
            img = _open_compressed(cand.path.read_bytes())
        img.thumbnail((max_size, max_size), Image.Resampling.LANCZOS)
        buf = io.BytesIO()
        img.convert("RGB" if img.mode != "L" else "L").save(buf, "JPEG", quality=JPEG_QUALITY)
        data, (width, height) = buf.getvalue(), img.size
    (store_tmp / rel).write_bytes(data)
    pose = index.pose_at(cand.stamp_ns)
    assert pose is not None  # it had one when it was placed
    return Keyframe(
        node=node,
        file=rel,
        topic=topic,
        camera=camera,
        stamp_ns=cand.stamp_ns,
        frame_id=cand.frame_id,
        pose=pose,
        width=int(width),
        height=int(height),
        sha256=hashlib.sha256(data).hexdigest(),
        sharpness=cand.sharpness,
    )
