"""What one log family's reader gives ``LogReader`` (``io/logs.py``): topics, messages, truncation.

Each family module (``mcap``, ``ros1``, ``anyreader``) subclasses ``LogBackend``; ``LogReader``
turns its messages into ``Scan``s and is the only thing above that sees it.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from datagraph_cli.errors import LogError

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
EXPECTED = "expected a ROS 2/ROS 1 .mcap, a ROS 1 .bag or a ROS 2 bag folder"

# ``prefetch(source, depth)``: iterate ``source`` on another thread, up to ``depth`` items ahead, in
# order, raising its errors where they happened; closing the result stops the thread. The build
# passes ``datagraph_cli.build.stages.prefetch``: io only reads, the build decides about threads.
Prefetch = Callable[[Iterator[Any], int], Generator[Any, None, None]]


@dataclass(frozen=True, slots=True)
class TopicInfo:
    """A topic of a log: name, message type (``pkg/msg/Type``), message count, message encoding."""

    name: str
    msgtype: str
    count: int
    encoding: str


class LogBackend:
    """One opened log of one family. ``messages(topic)`` yields decoded messages in log order, or an
    ``Exception`` in place of one that could not be read (the reader records it and goes on)."""

    path: Path
    truncated: bool = False
    truncated_at: int | str | None = None  # the byte offset of the cut, or why the log counts as cut
    cut_what: str = ""  # where the log ends, when a pass found a cut (one line)
    # One line per unreadable part the last pass skipped and went on after (a chunk that fails to
    # decompress or its checksum), e.g. "chunk at byte 1234: ZstdError: ...". Its messages are lost.
    skipped_chunks: Sequence[str] = ()

    @property
    def truncation(self) -> str:
        """A one-line description of where the log was cut ('' when it was not)."""
        if not self.truncated:
            return ""
        return self.cut_what or f"log cut short: {self.truncated_at}"

    @property
    def reads_ahead(self) -> bool:
        """Whether the file is read ahead of decoding on another thread (see ``read_ahead_with``)."""
        return False

    def read_ahead_with(self, prefetch: Prefetch) -> None:
        """Read the file ahead through ``prefetch`` from the next unit on. A family whose reading has
        no work worth a thread of its own (no decompression in a separate pass) ignores it."""

    def topics(self) -> list[TopicInfo]:
        raise NotImplementedError

    def messages(self, topic: str) -> Iterator[Any]:
        raise NotImplementedError

    def close(self) -> None:
        pass


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/PointCloud2`` (ROS 1) -> ``sensor_msgs/msg/PointCloud2``."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def merge_topics(rows: Iterable[tuple[str, str, int, str]]) -> list[TopicInfo]:
    """One TopicInfo per topic name from (name, msgtype, count, encoding) rows (a topic may have
    several channels or connections: counts add up, the first type and encoding stand)."""
    merged: dict[str, TopicInfo] = {}
    for name, msgtype, count, encoding in rows:
        msgtype = normalize_msgtype(msgtype)
        old = merged.get(name)
        merged[name] = TopicInfo(
            name, old.msgtype if old else msgtype, (old.count if old else 0) + count, old.encoding if old else encoding
        )
    return sorted(merged.values(), key=lambda t: t.name)


def bad_log(path: Path, what: str) -> LogError:
    """The one-line error for a file that is not a readable log: what is wrong, the path, what is expected."""
    return LogError(f"{what}: {path} — {EXPECTED}")
