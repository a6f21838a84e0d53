"""ROS 1 ``.bag`` files (v2.0): indexed bags through rosbags' ``AnyReader``, the others (the
recording was not closed, the file was cut, the index is damaged) read record by record.

Record = u32 header length, header (u32-prefixed ``name=value`` fields), u32 data length, data.
Messages (op 0x02) live in chunks (op 0x05) next to the connection records (op 0x07) that describe
them; the index section starts at the header's ``index_pos``.
"""

from __future__ import annotations

import bz2
import io
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from datagraph_cli.errors import LogError
from datagraph_cli.io.anyreader import AnyReaderLog, open_anyreader
from datagraph_cli.io.backend import LogBackend, TopicInfo, bad_log, merge_topics, normalize_msgtype

MAGIC = b"#ROSBAG V2.0\n"


class _Truncated(Exception):
    """The file ends inside a record: (bytes got) or (1, the record's header, its partial data)."""


def open_ros1_bag(path: Path) -> LogBackend:
    """Indexed bags through rosbags; unindexed or cut ones through the sequential reader. When rosbags
    fails inside an indexed bag (a chunk that does not decompress), the sequential reader goes on from
    the message after the last one read, skipping the chunks it cannot read."""
    size = path.stat().st_size
    seq = Ros1SequentialLog(path)
    if seq.index_pos == 0:
        return Ros1SequentialLog(path, "bag has no index (the recording was not closed)")
    if seq.index_pos >= size:
        return Ros1SequentialLog(path, f"file is {size} bytes but its index starts at byte {seq.index_pos}")
    if path.suffix == ".bag":  # AnyReader tells ROS 1 from ROS 2 by this suffix
        try:
            return AnyReaderLog(path, open_anyreader(path), resume=seq)
        except Exception as err:  # noqa: BLE001 - a damaged index: read the chunks in order instead
            return Ros1SequentialLog(path, f"bag index unreadable ({err})")
    return seq


class Ros1SequentialLog(LogBackend):
    """A ROS 1 bag v2.0 read record by record: for bags without a (complete) index, e.g. cut short.

    ``reason`` (why the bag is read this way) marks it truncated until a pass finds the exact cut.
    """

    def __init__(self, path: Path, reason: str | None = None) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.truncated = reason is not None
        self.truncated_at = reason
        self._typestore = get_typestore(Stores.EMPTY)
        self._known: set[str] = set()
        self._topics: list[TopicInfo] | None = None
        self.skipped_chunks: list[str] = []
        with path.open("rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise bad_log(path, "not a ROS 1 bag v2.0 (bad magic)")
            try:
                header, _ = _bag_record(f)
            except _Truncated:
                raise bad_log(path, "ROS 1 bag cut inside its header") from None
        index_pos = header.get("index_pos", b"")
        # a damaged field (missing, or not 8 bytes) is a bag without an index: read record by record
        self.index_pos: int = struct.unpack("<Q", index_pos)[0] if len(index_pos) == 8 else 0

    def _records(self) -> Iterator[tuple[dict[str, bytes], bytes]]:
        """Top-level records, chunks opened, up to the index section or the cut. A chunk that does not
        decompress, or whose records do not parse, is skipped (from its damaged record on) and noted
        in ``skipped_chunks``."""
        from rosbags.rosbag1.reader import decompressors

        self.skipped_chunks = skipped = []  # this pass's
        with self.path.open("rb", buffering=1 << 20) as f:
            f.seek(len(MAGIC))
            _bag_record(f)  # bag header
            while True:
                offset = f.tell()
                if self.index_pos and offset >= self.index_pos:
                    return
                try:
                    header, data = _bag_record(f)
                except _Truncated as cut:
                    if cut.args[0] == 0 and not self.index_pos:
                        return  # clean end of an unindexed bag
                    self.truncated = True
                    self.truncated_at = offset
                    self.cut_what = f"file ends inside a record starting at byte {offset}"
                    if len(cut.args) == 3 and cut.args[1].get("op") == b"\x05":
                        try:  # recover the complete messages of a cut chunk
                            comp = cut.args[1].get("compression", b"none").decode()
                            yield from _bag_inner(_bag_chunk_prefix(comp, cut.args[2]))
                        except Exception:  # noqa: BLE001 - best effort on a cut chunk
                            pass
                    return
                if header.get("op") == b"\x05":
                    comp = header.get("compression", b"none").decode(errors="replace")
                    decompress = decompressors.get(comp)
                    if decompress is None:
                        raise LogError(f"ROS 1 bag chunk compression {comp!r} is not supported: {self.path}")
                    try:
                        content = decompress(data)
                    except Exception as err:  # noqa: BLE001 - any decompressor's error: skip the chunk
                        skipped.append(f"chunk at byte {offset}: {_one_line(err)}")
                        continue
                    try:
                        yield from _bag_inner(content)
                    except _Damaged as err:
                        skipped.append(f"chunk at byte {offset}: {err}")
                else:
                    yield header, data

    def _iter(self, topic: str | None) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, time ns, data) of the messages in file order."""
        conns: dict[int, tuple[str, str]] = {}
        # The index section repeats the connection records: a message whose connection was defined
        # in a skipped chunk still decodes by the index's copy. The chunks' own records come first, so
        # a damaged copy in the index never overrides a definition the chunks hold intact.
        spare: dict[bytes, tuple[dict[str, bytes], bytes]] = {}
        for header, data in self._index_connections():
            spare.setdefault(header.get("conn", b""), (header, data))
        for header, data in self._records():
            op = header.get("op")
            try:
                if op == b"\x07":
                    self._connect(conns, header, data)
                elif op == b"\x02":
                    conn = struct.unpack("<I", header["conn"])[0]
                    if conn not in conns and header["conn"] in spare:
                        self._connect(conns, *spare.pop(header["conn"]))
                    if conn in conns and (topic is None or conns[conn][0] == topic):
                        secs, nsecs = struct.unpack("<II", header["time"])
                        yield conns[conn][0], conns[conn][1], secs * 1_000_000_000 + nsecs, data
            except Exception as err:  # noqa: BLE001 - a damaged record (bags have no checksum): skip it
                self.skipped_chunks.append(f"unreadable record (op {op!r}): {_one_line(err)}")

    def _connect(self, conns: dict[int, tuple[str, str]], header: dict[str, bytes], data: bytes) -> None:
        """Record a connection (op 0x07) and register its message type, once per type."""
        conn = struct.unpack("<I", header["conn"])[0]
        fields = _bag_fields(data)
        msgtype = normalize_msgtype(fields["type"].decode())
        conns[conn] = (header["topic"].decode(), msgtype)
        if msgtype not in self._known:
            from rosbags.typesys import get_types_from_msg

            self._typestore.register(get_types_from_msg(fields["message_definition"].decode(), msgtype))
            self._known.add(msgtype)

    def _index_connections(self) -> list[tuple[dict[str, bytes], bytes]]:
        """The connection records of the index section (none when the bag has no index)."""
        if not self.index_pos:
            return []
        out: list[tuple[dict[str, bytes], bytes]] = []
        with self.path.open("rb") as f:
            f.seek(self.index_pos)
            while True:
                try:
                    header, data = _bag_record(f)
                except Exception:  # noqa: BLE001 - the end of the file, or a damaged index: what was read
                    return out
                if header.get("op") == b"\x07":
                    out.append((header, data))

    def topics(self) -> list[TopicInfo]:
        if self._topics is None:
            counts: dict[tuple[str, str], int] = {}
            for name, msgtype, _, _ in self._iter(None):
                counts[(name, msgtype)] = counts.get((name, msgtype), 0) + 1
            self._topics = merge_topics((n, t, c, "ros1") for (n, t), c in counts.items())
        return self._topics

    def messages(self, topic: str, after_ns: int | None = None) -> Iterator[Any]:
        """Decoded messages on ``topic`` in file order (only those logged after ``after_ns``, if given)."""
        for _, msgtype, time_ns, data in self._iter(topic):
            if after_ns is not None and time_ns <= after_ns:
                continue
            try:
                yield self._typestore.deserialize_ros1(data, msgtype)
            except Exception as err:  # noqa: BLE001 - recorded by the reader, not fatal
                yield err


def _read_exact(f: Any, n: int) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise _Truncated(len(data))
    return data


class _Damaged(Exception):
    """A chunk's content does not parse as records (one line: where and why)."""


def _one_line(err: Exception) -> str:
    """``Type: message`` on one line (decompressors' messages may hold newlines)."""
    return f"{type(err).__name__}: {' '.join(str(err).split())}"


def _bag_inner(content: bytes) -> Iterator[tuple[dict[str, bytes], bytes]]:
    """The complete records inside a chunk's content; _Damaged after the last good one when a record
    does not parse (a cut at the end of the content is the chunk's end, not damage)."""
    inner = io.BytesIO(content)
    count = 0
    while True:
        try:
            record = _bag_record(inner)
        except _Truncated as cut:
            if cut.args[0] == 0:
                return  # the end of the content
            raise _Damaged(f"its content ends inside record {count}") from None
        except Exception as err:  # noqa: BLE001 - garbage lengths or names
            raise _Damaged(f"record {count} does not parse ({_one_line(err)})") from None
        count += 1
        yield record


def _bag_fields(buf: bytes) -> dict[str, bytes]:
    out, pos = {}, 0
    while pos + 4 <= len(buf):
        (n,) = struct.unpack_from("<I", buf, pos)
        name, _, value = buf[pos + 4 : pos + 4 + n].partition(b"=")
        out[name.decode(errors="replace")] = value  # a damaged name matches none we look for
        pos += 4 + n
    return out


def _bag_record(f: Any) -> tuple[dict[str, bytes], bytes]:
    """One record; a cut one raises _Truncated(bytes got, header or None, partial data)."""
    (hlen,) = struct.unpack("<I", _read_exact(f, 4))
    header = _bag_fields(_read_exact(f, hlen))
    try:
        (dlen,) = struct.unpack("<I", _read_exact(f, 4))
        data = f.read(dlen)
    except _Truncated:
        raise _Truncated(1, header, b"") from None
    if len(data) != dlen:
        raise _Truncated(1, header, data)
    return header, data


def _bag_chunk_prefix(compression: str, data: bytes) -> bytes:
    """As much of a cut ROS 1 chunk's content as can be recovered."""
    if compression == "none":
        return data
    if compression == "bz2":
        return bz2.BZ2Decompressor().decompress(data)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(data)
    return b""
