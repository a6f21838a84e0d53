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
    """One bag through an opened ``AnyReader`` (opened here unless given)."""

    def __init__(self, path: Path, reader: Any = None) -> None:
        self.path = path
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
        for conn, _logtime, raw in self._reader.messages(connections=conns):
            try:
                yield self._reader.deserialize(raw, conn.msgtype)
            except Exception as err:  # noqa: BLE001 - recorded by the reader, not fatal
                yield err

    def close(self) -> None:
        self._reader.close()
