"""One interface over every lidar log form: ``open_log(path)`` -> ``LogReader`` yielding ``Scan``s.

Forms (detected from the content, not the name):
  * ``.mcap`` with ROS 2 (``cdr``) or ROS 1 (``ros1``) messages - read record by record in file order,
    so a file cut short (no summary, cut mid-chunk) still yields every complete message;
  * ROS 1 ``.bag`` (v2.0) - ``rosbags`` when the bag is indexed, else a small sequential chunk reader;
  * ROS 2 bag folders (``metadata.yaml`` + sqlite3 or mcap storage) - ``rosbags.highlevel.AnyReader``.
Nothing above ``LogReader`` knows which form a scan came from.
"""

from __future__ import annotations

import bz2
import hashlib
import io
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datagraph_cli.errors import LogError
from datagraph_cli.io.pointcloud2 import decode_pointcloud2, header_stamp_ns
from datagraph_cli.types import Scan

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
EXPECTED = "expected a ROS 2/ROS 1 .mcap, a ROS 1 .bag or a ROS 2 bag folder"
MCAP_MAGIC = b"\x89MCAP0\r\n"
ROSBAG_MAGIC = b"#ROSBAG V2.0\n"


@dataclass(frozen=True, slots=True)
class TopicInfo:
    """A topic of a log: name, message type (``pkg/msg/Type``), message count, message encoding."""

    name: str
    msgtype: str
    count: int
    encoding: str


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

    @property
    def skipped(self) -> int:
        return len(self.failures) + len(self.empty)


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/PointCloud2`` (ROS 1) -> ``sensor_msgs/msg/PointCloud2``."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _bad(path: Path, what: str) -> LogError:
    return LogError(f"{what}: {path} — {EXPECTED}")


# --------------------------------------------------------------------------------------------- MCAP


class _Truncated(Exception):
    """The file ends inside a record."""


def _read_exact(f: Any, n: int) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise _Truncated(len(data))
    return data


def _parse_records(buf: bytes) -> Iterator[tuple[int, bytes]]:
    """(opcode, body) of the complete records in ``buf`` (a chunk's content); stops at a partial one."""
    pos, end = 0, len(buf)
    while pos + 9 <= end:
        opcode, length = struct.unpack_from("<BQ", buf, pos)
        if pos + 9 + length > end:
            return
        yield opcode, buf[pos + 9 : pos + 9 + length]
        pos += 9 + length


def _decompress_prefix(compression: str, data: bytes) -> bytes:
    """As much of a (possibly cut) chunk's content as can be recovered."""
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompressobj().decompress(data)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _chunk_content(body: bytes, partial: bool) -> bytes:
    # Chunk: start u64, end u64, uncompressed_size u64, crc u32, compression str, records u64-prefixed.
    (clen,) = struct.unpack_from("<I", body, 28)
    compression = body[32 : 32 + clen].decode()
    (rlen,) = struct.unpack_from("<Q", body, 32 + clen)
    data = body[40 + clen : 40 + clen + rlen]
    if not partial:
        from mcap.records import Chunk
        from mcap.stream_reader import get_chunk_data_stream

        (usize,) = struct.unpack_from("<Q", body, 16)
        chunk = Chunk(
            compression=compression,
            data=data,
            message_end_time=0,
            message_start_time=0,
            uncompressed_crc=0,
            uncompressed_size=usize,
        )
        stream, size = get_chunk_data_stream(chunk)
        return stream.read(size)
    return _decompress_prefix(compression, data)


_CHUNK = -2  # a unit of _McapLog._units: a chunk's decompressed content


def prefetch(source: Iterator[Any], depth: int) -> Iterator[Any]:
    """Iterate ``source`` on a daemon thread, up to ``depth`` items ahead; its exception is raised here
    at the item where it happened. Closing this generator stops the thread (and closes ``source``)."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    end = object()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for item in source:
                if not put((True, item)):
                    return
            put((True, end))
        except BaseException as err:  # noqa: BLE001 - raised on the consumer's side
            put((False, err))
        finally:
            source.close()

    thread = threading.Thread(target=run, name="datagraph-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is end:
                return
            yield item
    finally:
        stop.set()
        while thread.is_alive():
            try:
                q.get(timeout=0.05)
            except queue.Empty:
                pass
        thread.join()


class _McapLog:
    """Record-by-record MCAP reading (mcap's record parsers, our loop: exact offsets, cut files)."""

    # True: read and decompress chunks on a thread, two chunks ahead, from the next chunk on (it may be
    # switched on mid-read: LogReader.read_ahead). zstd and file reads drop the GIL, so this runs beside
    # the caller; whether that pays depends on what the caller does meanwhile (pipeline.build_datagraph).
    read_ahead = False

    def __init__(self, path: Path) -> None:
        from mcap_ros1.decoder import DecoderFactory as Ros1Factory
        from mcap_ros2.decoder import DecoderFactory as Ros2Factory

        self.path = path
        self.truncated = False
        self.truncated_at: int | str | None = None
        self._factories = [Ros2Factory(), Ros1Factory()]
        self._decoders: dict[int, Any] = {}
        self._topics: list[TopicInfo] | None = None
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(8)
            if size >= 16:
                f.seek(size - 8)
                tail = f.read(8)
            else:
                tail = b""
        if head != MCAP_MAGIC:
            raise _bad(path, "not an MCAP file (bad magic)")
        self._complete = tail == MCAP_MAGIC
        if not self._complete:
            self.truncated = True  # the offset is known once a pass reaches the cut
            self.truncated_at = "before the end (no closing magic)"

    # Records -------------------------------------------------------------------------------
    def _records(self) -> Iterator[tuple[int, bytes]]:
        """(opcode, body) of every data-section record in file order, chunks opened."""
        units = self._units()
        ahead = None  # units through the reader thread, once read_ahead is on
        try:
            while True:
                if ahead is None and self.read_ahead:
                    ahead = prefetch(units, depth=2)
                unit = next(units if ahead is None else ahead, None)
                if unit is None:
                    return
                opcode, body = unit
                if opcode == _CHUNK:
                    yield from _parse_records(body)
                else:
                    yield opcode, body
        finally:
            (units if ahead is None else ahead).close()

    def _units(self) -> Iterator[tuple[int, bytes]]:
        """The data section read in file order: (_CHUNK, a chunk's content), (-1, an error message) or
        (opcode, body) of a record outside chunks. Reads and decompresses only (no per-message work),
        so it can run ahead on its own thread."""
        from mcap.exceptions import McapError

        with self.path.open("rb", buffering=1 << 20) as f:
            f.seek(8)
            offset = 8
            while True:
                head = f.read(9)
                if len(head) < 9:
                    if head or not self._complete:
                        self._cut(offset, "a record header")
                    return
                opcode, length = struct.unpack("<BQ", head)
                body = f.read(length)
                if len(body) < length:
                    self._cut(offset, f"a record (opcode 0x{opcode:02x}, {length} bytes)")
                    if opcode == 0x06 and len(body) > 40:
                        try:  # recover the complete messages of a cut chunk
                            content = _chunk_content(body, partial=True)
                        except Exception:  # noqa: BLE001 - best effort on a cut chunk
                            return
                        yield _CHUNK, content
                    return
                if opcode == 0x06:  # Chunk
                    try:
                        content = _chunk_content(body, partial=False)
                    except (McapError, ValueError, struct.error, OSError) as err:
                        yield -1, f"unreadable chunk at byte {offset}: {err}".encode()
                    else:
                        yield _CHUNK, content
                elif opcode in (0x0F, 0x02):  # DataEnd / Footer: the summary section follows
                    return
                else:
                    yield opcode, body
                offset += 9 + length

    def _cut(self, offset: int, what: str) -> None:
        self.truncated = True
        self.truncated_at = offset
        self._cut_what = f"file ends inside {what} starting at byte {offset}"

    def _messages(self, topic: str | None) -> Iterator[tuple[Any, Any, bytes | str]]:
        """(channel, schema, message data) in file order; data is a str for an unreadable chunk."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Message, Schema

        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        for opcode, body in self._records():
            if opcode == 0x05:
                (cid,) = struct.unpack_from("<H", body, 0)
                channel = channels.get(cid)
                if channel is not None and (topic is None or channel.topic == topic):
                    msg = Message.read(ReadDataStream(io.BytesIO(body)), len(body))
                    yield channel, schemas.get(channel.schema_id), msg.data
            elif opcode == 0x04:
                ch = Channel.read(ReadDataStream(io.BytesIO(body)))
                channels[ch.id] = ch
            elif opcode == 0x03:
                sc = Schema.read(ReadDataStream(io.BytesIO(body)))
                schemas[sc.id] = sc
            elif opcode == -1:
                yield None, None, body.decode()

    # LogReader backend API -----------------------------------------------------------------
    def topics(self) -> list[TopicInfo]:
        if self._topics is None:
            self._topics = self._topics_from_summary() if self._complete else None
            if self._topics is None:
                self._topics = self._topics_by_scanning()
        return self._topics

    def _topics_from_summary(self) -> list[TopicInfo] | None:
        from mcap.exceptions import McapError
        from mcap.reader import SeekingReader

        try:
            with self.path.open("rb") as f:
                summary = SeekingReader(f).get_summary()
        except (McapError, struct.error, ValueError):
            return None
        if summary is None or summary.statistics is None:
            return None
        counts = summary.statistics.channel_message_counts
        return _merge_topics(
            (
                c.topic,
                summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "",
                counts.get(c.id, 0),
                c.message_encoding,
            )
            for c in summary.channels.values()
        )

    def _topics_by_scanning(self) -> list[TopicInfo]:
        counts: dict[int, int] = {}
        chans: dict[int, Any] = {}
        for channel, schema, _ in self._messages(None):
            if channel is not None:
                chans[channel.id] = (channel, schema)
                counts[channel.id] = counts.get(channel.id, 0) + 1
        return _merge_topics(
            (c.topic, s.name if s else "", counts[cid], c.message_encoding) for cid, (c, s) in chans.items()
        )

    def messages(self, topic: str) -> Iterator[Any]:
        """Decoded messages on ``topic`` in file order; an Exception object for one that failed."""
        for channel, schema, data in self._messages(topic):
            if channel is None:
                yield LogError(data)
                continue
            try:
                yield self._decoder(channel, schema)(data)
            except Exception as err:  # noqa: BLE001 - any decoder failure is recorded, not fatal
                yield err

    def _decoder(self, channel: Any, schema: Any) -> Any:
        dec = self._decoders.get(channel.id)
        if dec is None:
            for factory in self._factories:
                dec = factory.decoder_for(channel.message_encoding, schema)
                if dec is not None:
                    break
            else:
                enc = schema.encoding if schema else "none"
                raise LogError(
                    f"no decoder for message encoding {channel.message_encoding!r} (schema encoding {enc!r})"
                )
            self._decoders[channel.id] = dec
        return dec

    def close(self) -> None:
        pass


def _merge_topics(rows: Any) -> list[TopicInfo]:
    """One TopicInfo per topic name (a topic may have several channels/connections)."""
    merged: dict[str, TopicInfo] = {}
    for name, msgtype, count, encoding in rows:
        msgtype = normalize_msgtype(msgtype)
        old = merged.get(name)
        merged[name] = TopicInfo(
            name, old.msgtype if old else msgtype, (old.count if old else 0) + count, old.encoding if old else encoding
        )
    return sorted(merged.values(), key=lambda t: t.name)


# ------------------------------------------------------------------------- rosbags (bag, bag folder)


def _anyreader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader

    reader = AnyReader([path])
    reader.open()
    return reader


class _RosbagsLog:
    """ROS 1 indexed bags and ROS 2 bag folders through ``rosbags.highlevel.AnyReader``."""

    truncated = False
    truncated_at = None

    def __init__(self, path: Path, reader: Any = None) -> None:
        self.path = path
        if reader is None:
            try:
                reader = _anyreader(path)
            except Exception as err:  # noqa: BLE001 - rosbags raises several types for bad input
                raise LogError(f"cannot read bag {path}: {err} — {EXPECTED}") from None
        self._reader = reader

    def topics(self) -> list[TopicInfo]:
        rows = []
        for c in self._reader.connections:
            enc = getattr(c.ext, "serialization_format", None) or ("cdr" if self._reader.is2 else "ros1")
            rows.append((c.topic, c.msgtype, c.msgcount, enc))
        return _merge_topics(rows)

    def messages(self, topic: str) -> Iterator[Any]:
        conns = [c for c in self._reader.connections if c.topic == topic]
        for conn, _logtime, raw in self._reader.messages(connections=conns):
            try:
                yield self._reader.deserialize(raw, conn.msgtype)
            except Exception as err:  # noqa: BLE001
                yield err

    def close(self) -> None:
        self._reader.close()


class _Ros1SequentialLog:
    """A ROS 1 bag v2.0 read record by record: for bags without a (complete) index, e.g. cut short.

    Record = u32 header length, header (u32-prefixed ``name=value`` fields), u32 data length, data.
    Messages live in chunks (op 0x05) next to the connection records (op 0x07) that describe them.
    """

    def __init__(self, path: Path, reason: str | None = None) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.truncated = reason is not None
        self.truncated_at: int | str | None = reason
        self._typestore = get_typestore(Stores.EMPTY)
        self._known: set[str] = set()
        self._topics: list[TopicInfo] | None = None
        with path.open("rb") as f:
            if f.read(len(ROSBAG_MAGIC)) != ROSBAG_MAGIC:
                raise _bad(path, "not a ROS 1 bag v2.0 (bad magic)")
            try:
                header, _ = _bag_record(f)
            except _Truncated:
                raise _bad(path, "ROS 1 bag cut inside its header") from None
        self._index_pos = struct.unpack("<Q", header.get("index_pos", b"\0" * 8))[0]

    def _records(self) -> Iterator[tuple[dict[str, bytes], bytes]]:
        """Top-level records, chunks opened, up to the index section or the cut."""
        from rosbags.rosbag1.reader import decompressors

        with self.path.open("rb", buffering=1 << 20) as f:
            f.seek(len(ROSBAG_MAGIC))
            _bag_record(f)  # bag header
            while True:
                offset = f.tell()
                if self._index_pos and offset >= self._index_pos:
                    return
                try:
                    header, data = _bag_record(f)
                except _Truncated as cut:
                    if cut.args[0] == 0 and not self._index_pos:
                        return  # clean end of an unindexed bag
                    self.truncated = True
                    self.truncated_at = offset
                    self._cut_what = f"file ends inside a record starting at byte {offset}"
                    if len(cut.args) == 3 and cut.args[1].get("op") == b"\x05":
                        try:  # recover the complete messages of a cut chunk
                            comp = cut.args[1].get("compression", b"none").decode()
                            yield from _bag_inner(_bag_chunk_prefix(comp, cut.args[2]))
                        except Exception:  # noqa: BLE001 - best effort on a cut chunk
                            pass
                    return
                if header.get("op") == b"\x05":
                    comp = header.get("compression", b"none").decode()
                    decompress = decompressors.get(comp)
                    if decompress is None:
                        raise LogError(f"ROS 1 bag chunk compression {comp!r} is not supported: {self.path}")
                    yield from _bag_inner(decompress(data))
                else:
                    yield header, data

    def _iter(self, topic: str | None) -> Iterator[tuple[str, str, bytes]]:
        conns: dict[int, tuple[str, str]] = {}
        for header, data in self._records():
            op = header.get("op")
            if op == b"\x07":
                conn = struct.unpack("<I", header["conn"])[0]
                fields = _bag_fields(data)
                msgtype = normalize_msgtype(fields["type"].decode())
                conns[conn] = (header["topic"].decode(), msgtype)
                if msgtype not in self._known:
                    from rosbags.typesys import get_types_from_msg

                    self._typestore.register(get_types_from_msg(fields["message_definition"].decode(), msgtype))
                    self._known.add(msgtype)
            elif op == b"\x02":
                conn = struct.unpack("<I", header["conn"])[0]
                if conn in conns and (topic is None or conns[conn][0] == topic):
                    yield conns[conn][0], conns[conn][1], data

    def topics(self) -> list[TopicInfo]:
        if self._topics is None:
            counts: dict[tuple[str, str], int] = {}
            for name, msgtype, _ in self._iter(None):
                counts[(name, msgtype)] = counts.get((name, msgtype), 0) + 1
            self._topics = _merge_topics((n, t, c, "ros1") for (n, t), c in counts.items())
        return self._topics

    def messages(self, topic: str) -> Iterator[Any]:
        for _, msgtype, data in self._iter(topic):
            try:
                yield self._typestore.deserialize_ros1(data, msgtype)
            except Exception as err:  # noqa: BLE001
                yield err

    def close(self) -> None:
        pass


def _bag_inner(content: bytes) -> Iterator[tuple[dict[str, bytes], bytes]]:
    """The complete records inside a chunk's content."""
    inner = io.BytesIO(content)
    while True:
        try:
            yield _bag_record(inner)
        except _Truncated:
            return


def _bag_fields(buf: bytes) -> dict[str, bytes]:
    out, pos = {}, 0
    while pos + 4 <= len(buf):
        (n,) = struct.unpack_from("<I", buf, pos)
        name, _, value = buf[pos + 4 : pos + 4 + n].partition(b"=")
        out[name.decode()] = value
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


def _open_ros1_bag(path: Path) -> Any:
    """Indexed bags through rosbags; unindexed or cut ones through the sequential reader."""
    size = path.stat().st_size
    seq = _Ros1SequentialLog(path)
    if seq._index_pos == 0:
        return _Ros1SequentialLog(path, "bag has no index (the recording was not closed)")
    if seq._index_pos >= size:
        return _Ros1SequentialLog(path, f"file is {size} bytes but its index starts at byte {seq._index_pos}")
    if path.suffix == ".bag":  # AnyReader tells ROS 1 from ROS 2 by this suffix
        try:
            return _RosbagsLog(path, _anyreader(path))
        except Exception as err:  # noqa: BLE001 - a damaged index: read the chunks in order instead
            return _Ros1SequentialLog(path, f"bag index unreadable ({err})")
    return seq


# ----------------------------------------------------------------------------------------- facade


class LogReader:
    """One log, any form. ``topics()``, ``select_topic()``, ``scans()``, ``stats``, ``truncated``."""

    def __init__(self, path: Path, backend: Any) -> None:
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
        if not self.truncated:
            return ""
        return getattr(self._backend, "_cut_what", None) or f"log cut short: {self.truncated_at}"

    @property
    def read_ahead(self) -> bool:
        """Whether the file is read and decompressed on a thread ahead of decoding (MCAP only).

        Off by default; it may be switched on during ``scans()`` and applies from the next chunk on."""
        return bool(getattr(self._backend, "read_ahead", False))

    @read_ahead.setter
    def read_ahead(self, on: bool) -> None:
        if hasattr(self._backend, "read_ahead"):
            self._backend.read_ahead = bool(on)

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
        raise LogError(f"{self.path.name} has {len(clouds)} PointCloud2 topics: {listing}; pass --topic to pick one")

    def scan_count(self, topic: str) -> int | None:
        return next((t.count for t in self.topics() if t.name == topic), None)

    def scans(self, topic: str | None = None) -> Iterator[Scan]:
        """Scans on ``topic`` in log order, streaming. Bad messages are recorded in ``stats`` and skipped."""
        topic = self.select_topic(topic)
        self.stats = stats = ReadStats()
        for index, msg in enumerate(self._backend.messages(topic)):
            stats.messages_read += 1
            try:
                if isinstance(msg, Exception):
                    raise msg
                stamp_ns = header_stamp_ns(msg)
                points, times = decode_pointcloud2(msg, stamp_ns)
            except Exception as err:  # noqa: BLE001 - one bad message must not end the log
                stats.failures.append(DecodeFailure(index, f"{type(err).__name__}: {err}"))
                continue
            if len(points) == 0:
                stats.empty.append(index)
                continue
            stats.scans += 1
            yield Scan(stamp_ns, points, times, str(msg.header.frame_id), index)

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
        if (path / "metadata.yaml").is_file():
            return LogReader(path, _RosbagsLog(path))
        mcaps = sorted(path.glob("*.mcap"))
        if len(mcaps) == 1:  # a ROS 2 recording that died before writing metadata.yaml
            return LogReader(mcaps[0], _McapLog(mcaps[0]))
        raise _bad(path, "not a ROS 2 bag folder (no metadata.yaml)")
    if path.name == "metadata.yaml":
        return open_log(path.parent)
    if path.stat().st_size == 0:
        raise _bad(path, "empty file")
    with path.open("rb") as f:
        head = f.read(16)
    if head.startswith(MCAP_MAGIC):
        return LogReader(path, _McapLog(path))
    if head.startswith(ROSBAG_MAGIC):
        return LogReader(path, _open_ros1_bag(path))
    if head.startswith(b"#ROSBAG"):
        raise _bad(path, f"unsupported ROS 1 bag version {head[8:12].decode(errors='replace')} (only 2.0)")
    if head.startswith(b"SQLite format 3"):
        raise _bad(path, "a ROS 2 storage file; pass its bag folder (with metadata.yaml)")
    kinds = {".mcap": "not an MCAP file (bad magic)", ".bag": "not a ROS 1 bag (bad magic)"}
    raise _bad(path, kinds.get(path.suffix.lower(), "unknown log format"))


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
