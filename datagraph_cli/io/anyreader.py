"""Bags read through ``rosbags.highlevel.AnyReader``: ROS 2 bag folders (``metadata.yaml`` with
sqlite3 or mcap storage) and ROS 1 ``.bag`` files with a complete index (``io/ros1.py`` decides)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from datagraph_cli.errors import LogError
from datagraph_cli.io.backend import EXPECTED, LogBackend, TopicInfo, merge_topics


def open_anyreader(path: Path) -> Any:
    """An opened ``AnyReader`` on ``path``; rosbags' own exceptions for what it cannot read."""
    from rosbags.highlevel import AnyReader

    reader = AnyReader([path])
    reader.open()
    return reader


class AnyReaderLog(LogBackend):
    """One bag through an opened ``AnyReader`` (opened here unless given).

    rosbags ends its message stream at the first part it cannot read (a ROS 1 chunk that does not
    decompress, a message that does not decompress as the bag's metadata says it should). Then
    ``resume`` (a backend whose ``messages(topic, after_ns)`` reads on past damage) gives the messages
    logged after the last one read; without one the log counts as cut there.
    """

    def __init__(self, path: Path, reader: Any = None, resume: Any = None) -> None:
        self.path = path
        self._resume = resume
        if reader is None:
            try:
                reader = open_anyreader(path)
            except Exception as err:  # noqa: BLE001 - rosbags raises several types for bad input
                raise LogError(f"cannot read bag {path}: {err} — {EXPECTED}") from None
        self._reader = reader

    def topics(self) -> list[TopicInfo]:
        rows = []
        for c in self._reader.connections:
            enc = getattr(c.ext, "serialization_format", None) or ("cdr" if self._reader.is2 else "ros1")
            rows.append((c.topic, c.msgtype, c.msgcount, enc))
        return merge_topics(rows)

    def messages(self, topic: str) -> Iterator[Any]:
        conns = [c for c in self._reader.connections if c.topic == topic]
        self.skipped_chunks = []
        last_ns: int | None = None
        count = 0
        stream = self._reader.messages(connections=conns)
        while True:
            try:
                item = next(stream, None)
            except Exception as err:  # noqa: BLE001 - rosbags cannot read on: resume past it, or cut
                failure = f"{type(err).__name__}: {' '.join(str(err).split())}"
                break
            if item is None:
                return
            conn, last_ns, raw = item
            count += 1
            try:
                yield self._reader.deserialize(raw, conn.msgtype)
            except Exception as err:  # noqa: BLE001 - recorded by the reader, not fatal
                yield err
        if self._resume is None:
            modes = {getattr(r, "compression_mode", None) for r in getattr(self._reader, "readers", ())}
            if "message" in modes:  # the likeliest cause: metadata.yaml says what the messages are not
                failure += "; metadata.yaml says each message is compressed"
            self.truncated = True
            self.truncated_at = f"unreadable after message {count} on {topic}"
            self.cut_what = f"unreadable after message {count} on {topic} ({failure})"
            return
        yield from self._resume.messages(topic, last_ns)
        self.skipped_chunks = list(self._resume.skipped_chunks)

    def close(self) -> None:
        self._reader.close()
