"""One interface over every lidar log form: ``open_log(path)`` -> ``LogReader`` yielding ``Scan``s.

Forms (detected from the content, not the name), one module per family behind ``LogBackend``:
  * ``.mcap`` with ROS 2 (``cdr``) or ROS 1 (``ros1``) messages (``io/mcap.py``) - read record by
    record in file order, so a file cut short (no summary, cut mid-chunk) still yields every
    complete message;
  * ROS 1 ``.bag`` (v2.0) (``io/ros1.py``) - ``rosbags`` when the bag is indexed, else a small
    sequential chunk reader;
  * ROS 2 bag folders (``metadata.yaml`` + sqlite3 or mcap storage) (``io/anyreader.py``) -
    ``rosbags.highlevel.AnyReader``.
Nothing above ``LogReader`` knows which form a scan came from.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from datagraph_cli.errors import LogError
from datagraph_cli.io.anyreader import AnyReaderLog
from datagraph_cli.io.backend import EXPECTED, POINTCLOUD2, LogBackend, Prefetch, TopicInfo, bad_log
from datagraph_cli.io.camera_info import (
    CAMERA_INFO,
    TF_MESSAGE,
    TF_STATIC,
    CameraInfo,
    StaticTransform,
    decode_camera_info,
    decode_transforms,
    frame_name,
    info_topic_for,
)
from datagraph_cli.io.images import IMAGE_TYPES, CameraFrame, decode_frame
from datagraph_cli.io.mcap import MAGIC as MCAP_MAGIC
from datagraph_cli.io.mcap import McapLog
from datagraph_cli.io.pointcloud2 import decode_pointcloud2, header_stamp_ns, unread_time_fields
from datagraph_cli.io.ros1 import MAGIC as ROSBAG_MAGIC
from datagraph_cli.io.ros1 import open_ros1_bag
from datagraph_cli.types import Scan

__all__ = ["DecodeFailure", "LogReader", "ReadStats", "TopicInfo", "log_fingerprint", "open_log"]


@dataclass(frozen=True, slots=True)
class DecodeFailure:
    index: int  # position of the message on its topic
    reason: str


@dataclass(slots=True)
class ReadStats:
    """What the last ``scans()`` pass saw. ``skipped`` = failed + empty messages."""

    messages_read: int = 0
    scans: int = 0
    failures: list[DecodeFailure] = field(default_factory=list)
    empty: list[int] = field(default_factory=list)  # indices of clouds with no valid point
    # Fields that look like a per-point time in clouds whose time no rule reads (first seen first).
    unread_time_fields: list[str] = field(default_factory=list)

    @property
    def skipped(self) -> int:
        return len(self.failures) + len(self.empty)


class LogReader:
    """One log, any form. ``topics()``, ``select_topic()``, ``scans()``, ``stats``, ``truncated``."""

    def __init__(self, path: Path, backend: LogBackend) -> None:
        self.path = path
        self._backend = backend
        self.stats = ReadStats()

    @property
    def truncated(self) -> bool:
        return bool(self._backend.truncated)

    @property
    def truncated_at(self) -> int | str | None:
        return self._backend.truncated_at

    @property
    def truncation(self) -> str:
        """A one-line description of where the log was cut ('' when it was not)."""
        return self._backend.truncation

    @property
    def skipped_chunks(self) -> list[str]:
        """One line per unreadable part of the log (a chunk that fails to decompress or its checksum)
        the last ``scans()`` pass skipped and read on after; the messages in them are lost."""
        return list(self._backend.skipped_chunks)

    @property
    def read_ahead(self) -> bool:
        """Whether the file is read ahead of decoding on another thread (``read_ahead_with``)."""
        return self._backend.reads_ahead

    def read_ahead_with(self, prefetch: Prefetch) -> None:
        """Read the file ahead of decoding through ``prefetch(source, depth)`` (a thread that iterates
        ``source`` ahead, e.g. ``datagraph_cli.build.stages.prefetch``), from the next unit on; it
        may be called during ``scans()``. Only MCAP files have work worth the thread (chunk
        decompression); other forms read as before."""
        self._backend.read_ahead_with(prefetch)

    def topics(self) -> list[TopicInfo]:
        return self._backend.topics()

    def pointcloud_topics(self) -> list[TopicInfo]:
        return [t for t in self.topics() if t.msgtype == POINTCLOUD2]

    def select_topic(self, topic: str | None = None) -> str:
        """The PointCloud2 topic to read: ``topic`` if valid, else the only one; LogError otherwise."""
        clouds = self.pointcloud_topics()
        listing = ", ".join(f"{t.name} ({t.count} msgs)" for t in clouds)
        if topic is not None:
            if any(t.name == topic for t in clouds):
                return topic
            other = next((t for t in self.topics() if t.name == topic), None)
            what = f"topic {topic} is {other.msgtype}, not PointCloud2" if other else f"no topic {topic}"
            hint = f"PointCloud2 topics: {listing}" if clouds else "it has no PointCloud2 topic"
            raise LogError(f"{what} in {self.path.name}; {hint}")
        if len(clouds) == 1:
            return clouds[0].name
        if not clouds:
            alltopics = ", ".join(f"{t.name} ({t.msgtype})" for t in self.topics()) or "none"
            raise LogError(f"no sensor_msgs/PointCloud2 topic in {self.path.name}; its topics: {alltopics}")
        raise LogError(
            f"{self.path.name} has {len(clouds)} PointCloud2 topics: {listing}; pass `topic` to pick one", param="topic"
        )

    def image_topics(self) -> list[TopicInfo]:
        """The camera topics: ``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage``."""
        return [t for t in self.topics() if t.msgtype in IMAGE_TYPES]

    def select_cameras(self, topics: list[str] | None = None) -> list[str]:
        """The image topics to read: ``topics`` if each is one (LogError naming the first that is not),
        else every image topic of the log (none: an empty list)."""
        cameras = self.image_topics()
        if topics is None:
            return [t.name for t in cameras]
        for topic in topics:
            if not any(t.name == topic for t in cameras):
                other = next((t for t in self.topics() if t.name == topic), None)
                what = f"topic {topic} is {other.msgtype}, not an image" if other else f"no topic {topic}"
                listing = ", ".join(f"{t.name} ({t.count} msgs)" for t in cameras)
                hint = f"image topics: {listing}" if cameras else "it has no Image or CompressedImage topic"
                raise LogError(f"{what} in {self.path.name}; {hint}", param="camera")
        return list(dict.fromkeys(topics))

    def frames(self, topic: str, stats: ReadStats | None = None) -> Iterator[CameraFrame]:
        """The images on ``topic`` in log order, streaming (decoded on demand: ``CameraFrame``). Bad
        messages are recorded in ``stats`` (when given) and skipped."""
        msgtype = next(t.msgtype for t in self.image_topics() if t.name == topic)
        stats = stats if stats is not None else ReadStats()
        for index, msg in enumerate(self._backend.messages(topic)):
            stats.messages_read += 1
            try:
                if isinstance(msg, Exception):
                    raise msg
                frame = decode_frame(msg, msgtype, index)
            except Exception as err:  # noqa: BLE001 - one bad image must not end the log
                stats.failures.append(DecodeFailure(index, f"{type(err).__name__}: {err}"))
                continue
            stats.scans += 1
            yield frame

    def camera_info(self, image_topic: str, frame_id: str = "") -> tuple[CameraInfo | None, str]:
        """The calibration of ``image_topic``'s camera: the first readable CameraInfo on the topic the
        ROS convention pairs with it (``<ns>/camera_info``), else on the one CameraInfo topic whose
        frame_id is the image's ``frame_id``; (None, why) when there is none."""
        infos = [t.name for t in self.topics() if t.msgtype == CAMERA_INFO]
        paired = info_topic_for(image_topic)
        if paired in infos:
            return self._first_camera_info(paired)
        if frame_id:
            same = [(info, why) for t in infos for info, why in [self._first_camera_info(t)] if info is not None]
            same = [(info, why) for info, why in same if info.frame_id == frame_name(frame_id)]
            if len(same) == 1:
                return same[0]
        listing = ", ".join(infos) or "none"
        return None, f"no CameraInfo for {image_topic} (looked for {paired}; CameraInfo topics: {listing})"

    def _first_camera_info(self, topic: str) -> tuple[CameraInfo | None, str]:
        why = f"no message on {topic}"
        for msg in self._backend.messages(topic):  # the first readable one: a camera's calibration is fixed
            try:
                if isinstance(msg, Exception):
                    raise msg
                return decode_camera_info(msg, topic), ""
            except Exception as err:  # noqa: BLE001 - a bad CameraInfo is a note, not the end of the build
                why = f"CameraInfo on {topic} unreadable ({type(err).__name__}: {err})"
        return None, why

    def static_transforms(self) -> list[StaticTransform]:
        """Every transform on ``/tf_static`` (``tf2_msgs/TFMessage``), in log order; none without it.
        The topic's message count bounds the read: it stops at the last one (near the log's start)."""
        topic = next((t for t in self.topics() if t.name == TF_STATIC and t.msgtype == TF_MESSAGE), None)
        if topic is None:
            return []
        out: list[StaticTransform] = []
        for n, msg in enumerate(self._backend.messages(TF_STATIC), start=1):
            if not isinstance(msg, Exception):
                try:
                    out += decode_transforms(msg)
                except Exception:  # noqa: BLE001 - a damaged TFMessage gives no transform
                    pass
            if n >= topic.count:
                break
        return out

    def scan_count(self, topic: str) -> int | None:
        return next((t.count for t in self.topics() if t.name == topic), None)

    def scans(self, topic: str | None = None) -> Iterator[Scan]:
        """Scans on ``topic`` in log order, streaming. Bad messages are recorded in ``stats`` and skipped."""
        topic = self.select_topic(topic)
        self.stats = stats = ReadStats()
        layouts: set[tuple[str, ...]] = set()  # field lists seen, checked once each for unread times
        for index, msg in enumerate(self._backend.messages(topic)):
            stats.messages_read += 1
            try:
                if isinstance(msg, Exception):
                    raise msg
                names = tuple(str(f.name) for f in msg.fields)
                if names not in layouts:
                    layouts.add(names)
                    unread = unread_time_fields(list(names))
                    stats.unread_time_fields += [n for n in unread if n not in stats.unread_time_fields]
                stamp_ns = header_stamp_ns(msg)
                frame_id = str(msg.header.frame_id)  # in the try: a damaged definition may lack it
                points, times = decode_pointcloud2(msg, stamp_ns)
            except Exception as err:  # noqa: BLE001 - one bad message must not end the log
                stats.failures.append(DecodeFailure(index, f"{type(err).__name__}: {err}"))
                continue
            if len(points) == 0:
                stats.empty.append(index)
                continue
            stats.scans += 1
            yield Scan(stamp_ns, points, times, frame_id, index)

    def close(self) -> None:
        self._backend.close()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_log(path: str | Path) -> LogReader:
    """Open a lidar log of any supported form; LogError with a one-line reason otherwise."""
    path = Path(path)
    if not path.exists():
        raise LogError(f"no such file or folder: {path} — {EXPECTED}")
    if path.is_dir():
        from datagraph_cli.graph.store import GRAPH_FILE

        if (path / GRAPH_FILE).is_file() and not (path / "metadata.yaml").is_file():
            raise LogError(f"{path} is a datagraph store, not a log: give the log (.mcap, .bag or bag folder) to build")
        if (path / "metadata.yaml").is_file():
            return LogReader(path, AnyReaderLog(path))
        mcaps = sorted(path.glob("*.mcap"))
        if len(mcaps) == 1:  # a ROS 2 recording that died before writing metadata.yaml
            return LogReader(mcaps[0], McapLog(mcaps[0]))
        logs = sorted(p.name for p in path.iterdir() if p.suffix in (".mcap", ".bag") and p.is_file())
        if len(logs) > 1:  # which one is meant is not for datagraph to guess
            shown = ", ".join(logs[:10]) + (f" and {len(logs) - 10} more" if len(logs) > 10 else "")
            raise LogError(
                f"{path} is not a ROS 2 bag folder (no metadata.yaml) and holds {len(logs)} logs: "
                f"{shown}; give one of them"
            )
        raise bad_log(path, "not a ROS 2 bag folder (no metadata.yaml)")
    if path.name == "metadata.yaml":
        return open_log(path.parent)
    if path.stat().st_size == 0:
        raise bad_log(path, "empty file")
    with path.open("rb") as f:
        head = f.read(16)
    if head.startswith(MCAP_MAGIC):
        return LogReader(path, McapLog(path))
    if head.startswith(ROSBAG_MAGIC):
        return LogReader(path, open_ros1_bag(path))
    if head.startswith(b"#ROSBAG V"):
        version = head[len(b"#ROSBAG V") :].split(b"\n")[0].decode(errors="replace")
        raise bad_log(path, f"unsupported ROS 1 bag version {version} (only 2.0)")
    if head.startswith(b"SQLite format 3"):
        raise bad_log(path, "a ROS 2 storage file; pass its bag folder (with metadata.yaml)")
    kinds = {".mcap": "not an MCAP file (bad magic)", ".bag": "not a ROS 1 bag (bad magic)"}
    raise bad_log(path, kinds.get(path.suffix.lower(), "unknown log format"))


def log_fingerprint(path: str | Path) -> str:
    """sha256 hex of a log file, or of a bag folder's files (relative name + bytes, in name order)."""
    path = Path(path)
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        if path.is_dir():
            h.update(p.relative_to(path).as_posix().encode() + b"\0")
        with p.open("rb") as f:
            hashlib.file_digest(f, lambda: h)  # into the running hash (reads and hashing drop the GIL)
    return h.hexdigest()
