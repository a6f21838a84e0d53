"""MCAP files (ROS 2 ``cdr`` or ROS 1 ``ros1`` messages), read record by record in file order.

mcap's record parsers and decoders, our own loop over the data section: it knows each record's
offset and stops cleanly where a file was cut (no summary, cut mid-chunk), after yielding every
complete message before the cut, those of the cut chunk included. A complete chunk that fails to
decompress or its CRC is skipped and noted (``skipped_chunks``); reading goes on after it, with the
summary's channels for messages whose definitions were in it.

Reading ahead (``read_ahead_with``): chunks are read and decompressed two ahead on the thread the
caller's ``prefetch`` runs, from the next chunk on. zstd and file reads release the GIL, so this
runs beside the decoding; whether it pays depends on what the caller does meanwhile.
"""

from __future__ import annotations

import contextlib
import io
import struct
from collections.abc import Generator, Iterator
from pathlib import Path
from typing import Any

from datagraph_cli.errors import LogError
from datagraph_cli.io.backend import LogBackend, Prefetch, TopicInfo, bad_log, merge_topics

MAGIC = b"\x89MCAP0\r\n"
READ_AHEAD_CHUNKS = 2  # chunks decompressed ahead of the decoding: one being decoded, one ready

_CHUNK = -2  # a unit of McapLog._units: a chunk's decompressed content


def _one_line(err: Exception) -> str:
    """``Type: message`` on one line (decompressors' messages may hold newlines)."""
    return f"{type(err).__name__}: {' '.join(str(err).split())}"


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
    """A chunk's records. A complete chunk is checked against its uncompressed CRC when the writer
    recorded one (a flipped byte can decompress without error into other bytes); a cut one gives
    what can be recovered."""
    # Chunk: start u64, end u64, uncompressed_size u64, crc u32, compression str, records u64-prefixed.
    (clen,) = struct.unpack_from("<I", body, 28)
    compression = body[32 : 32 + clen].decode()
    (rlen,) = struct.unpack_from("<Q", body, 32 + clen)
    data = body[40 + clen : 40 + clen + rlen]
    if not partial:
        from mcap.records import Chunk
        from mcap.stream_reader import get_chunk_data_stream

        usize, crc = struct.unpack_from("<QI", body, 16)
        chunk = Chunk(
            compression=compression,
            data=data,
            message_end_time=0,
            message_start_time=0,
            uncompressed_crc=crc,
            uncompressed_size=usize,
        )
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        return stream.read(size)
    return _decompress_prefix(compression, data)


class McapLog(LogBackend):
    """Record-by-record MCAP reading (mcap's record parsers, our loop: exact offsets, cut files)."""

    def __init__(self, path: Path) -> None:
        from mcap_ros1.decoder import DecoderFactory as Ros1Factory
        from mcap_ros2.decoder import DecoderFactory as Ros2Factory

        self.path = path
        self._factories = [Ros2Factory(), Ros1Factory()]
        self._decoders: dict[int, Any] = {}
        self._topics: list[TopicInfo] | None = None
        self._summary_read: tuple[Any] | None = None  # (summary or None) once read
        self._prefetch: Prefetch | None = None
        size = self._size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(8)
            if size >= 16:
                f.seek(size - 8)
                tail = f.read(8)
            else:
                tail = b""
        if head != MAGIC:
            raise bad_log(path, "not an MCAP file (bad magic)")
        self._complete = tail == MAGIC
        if not self._complete:
            self.truncated = True  # the offset is known once a pass reaches the cut
            self.truncated_at = "before the end (no closing magic)"

    @property
    def reads_ahead(self) -> bool:
        return self._prefetch is not None

    def read_ahead_with(self, prefetch: Prefetch) -> None:
        """Read and decompress chunks ahead through ``prefetch``, from the next chunk on (also mid-read)."""
        self._prefetch = prefetch

    # Records -------------------------------------------------------------------------------
    def _records(self) -> Iterator[tuple[int, bytes]]:
        """(opcode, body) of every data-section record in file order, chunks opened."""
        units = self._units()
        ahead: Generator[tuple[int, bytes], None, None] | None = None  # units through the reader thread
        try:
            while True:
                if ahead is None and self._prefetch is not None:
                    ahead = self._prefetch(units, READ_AHEAD_CHUNKS)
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

    def _units(self) -> Generator[tuple[int, bytes], None, None]:
        """The data section read in file order: (_CHUNK, a chunk's content) or (opcode, body) of a
        record outside chunks; a chunk that cannot be read is skipped and noted in ``skipped_chunks``.
        Reads and decompresses only (no per-message work), so it can run ahead on its own thread."""
        skipped: list[str] = []
        self.skipped_chunks = skipped  # this pass's: a pass over the whole file finds them all again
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
                # never ask for more than the file holds: a corrupt length of 2^62 is a cut, not a read
                body = f.read(min(length, max(self._size - offset - 9, 0)))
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
                    except Exception as err:  # noqa: BLE001 - any decompressor's error: skip the chunk
                        skipped.append(f"chunk at byte {offset}: {_one_line(err)}")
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
        self.cut_what = f"file ends inside {what} starting at byte {offset}"

    def _messages(self, topic: str | None) -> Iterator[tuple[Any, Any, bytes | str]]:
        """(channel, schema, message data) in file order; (None, None, reason) for a damaged record."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Message, Schema

        # The summary repeats the channels and schemas: messages after a skipped first chunk (which
        # held their definitions) still decode.
        summary = self._summary()
        schemas: dict[int, Any] = dict(summary.schemas) if summary is not None else {}
        channels: dict[int, Any] = dict(summary.channels) if summary is not None else {}
        for opcode, body in self._records():
            try:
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
            except Exception as err:  # noqa: BLE001 - a damaged record (no CRC caught it): skip it
                yield None, None, f"unreadable record (opcode 0x{opcode:02x}): {_one_line(err)}"

    # LogBackend ----------------------------------------------------------------------------
    def topics(self) -> list[TopicInfo]:
        if self._topics is None:
            self._topics = self._topics_from_summary() if self._complete else None
            if self._topics is None:
                self._topics = self._topics_by_scanning()
        return self._topics

    def _summary(self) -> Any:
        """The summary section (channels, schemas, statistics) of a complete file, or None."""
        if not self._complete:
            return None
        if self._summary_read is None:
            from mcap.reader import SeekingReader

            try:
                with self.path.open("rb") as f:
                    self._summary_read = (SeekingReader(f).get_summary(),)
            except Exception:  # noqa: BLE001 - a damaged summary: read without it
                self._summary_read = (None,)
        return self._summary_read[0]

    def _topics_from_summary(self) -> list[TopicInfo] | None:
        summary = self._summary()
        if summary is None or summary.statistics is None:
            return None
        counts = summary.statistics.channel_message_counts
        return merge_topics(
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
        return merge_topics(
            (c.topic, s.name if s else "", counts[cid], c.message_encoding) for cid, (c, s) in chans.items()
        )

    def messages(self, topic: str) -> Iterator[Any]:
        """Decoded messages on ``topic`` in file order; an Exception object for one that failed."""
        for channel, schema, data in self._messages(topic):
            if channel is None:
                yield LogError(str(data))
                continue
            try:
                yield self._decoder(channel, schema)(data)
            except Exception as err:  # noqa: BLE001 - any decoder failure is recorded, not fatal
                yield err

    def _decoder(self, channel: Any, schema: Any) -> Any:
        """The channel's decoder, made once; a schema that does not parse fails every message of the
        channel with one LogError, made once too."""
        dec = self._decoders.get(channel.id)
        if dec is None:
            try:
                dec = self._make_decoder(channel, schema)
            except LogError as err:
                dec = err
            except Exception as err:  # noqa: BLE001 - the schema parsers raise many types on a damaged schema
                name = schema.name if schema else "?"
                dec = LogError(f"schema {name!r} of {channel.topic} does not parse ({_one_line(err)})")
            self._decoders[channel.id] = dec
        if isinstance(dec, LogError):
            raise dec
        return dec

    def _make_decoder(self, channel: Any, schema: Any) -> Any:
        # The ROS 2 schema parser prints each line it rejects to stderr before it raises: the error
        # is reported once, in the reader's own words, not as raw lines on the terminal.
        with contextlib.redirect_stderr(io.StringIO()):
            for factory in self._factories:
                dec = factory.decoder_for(channel.message_encoding, schema)
                if dec is not None:
                    return dec
        enc = schema.encoding if schema else "none"
        raise LogError(f"no decoder for message encoding {channel.message_encoding!r} (schema encoding {enc!r})")
