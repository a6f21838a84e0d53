"""A corrupt compressed chunk costs its own scans, never the build.

Real logs (the real mcap and rosbags writers: zstd MCAP, bz2 and lz4 ROS 1 bags) with single bytes
flipped inside chunk payloads, at fixed places in every chunk. A chunk that fails to decompress, or
fails its CRC (MCAP), is skipped and counted (``scans.reader.skipped_chunks``) with one warning naming
it by byte offset; the scans of the other chunks are read, those after it included (the summary or
the bag's index repeats the channel definitions the first chunk held). An lz4 frame without a
checksum can decompress a flipped byte into other bytes: then nothing can tell, and the scan reads
(or fails to decode, counted) as it is. A ROS 2 bag whose metadata.yaml says its messages are
compressed when they are not (or the reverse) is one line and exit 2, as nothing usable is left.
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import pytest
from logwriters import write_ros1_bag, write_ros2_bag, write_ros2_mcap
from robust_helpers import BUILD_OPTS, TOPIC, assert_error, drive, leftovers, run_cli

from datagraph_cli.io.logs import open_log

N = 12
SCAN_BYTES = 276_480  # one hall scan in the ouster layout
# Where in a chunk's payload a byte is flipped: in the compressed stream's header (an lz4 frame's
# header checksum), and a tenth, half and nine tenths of the way through.
OFFSETS = (6, 0.1, 0.5, 0.9)


@pytest.fixture(scope="module")
def scans():
    return drive(N)


def mcap_chunks(path: Path) -> list[tuple[int, int, int]]:
    """(record offset, payload offset, payload length) of each chunk of an MCAP file."""
    data = path.read_bytes()
    pos, out = 8, []
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:
            (clen,) = struct.unpack_from("<I", data, pos + 9 + 28)
            (rlen,) = struct.unpack_from("<Q", data, pos + 9 + 32 + clen)
            out.append((pos, pos + 9 + 40 + clen, rlen))
        if opcode in (0x0F, 0x02):  # DataEnd, Footer
            return out
        pos += 9 + length
    return out


def _bag_fields(buf: bytes) -> dict[bytes, bytes]:
    out, pos = {}, 0
    while pos + 4 <= len(buf):
        (n,) = struct.unpack_from("<I", buf, pos)
        name, _, value = buf[pos + 4 : pos + 4 + n].partition(b"=")
        out[name] = value
        pos += 4 + n
    return out


def bag_chunks(path: Path) -> list[tuple[int, int, int]]:
    """(record offset, payload offset, payload length) of each chunk of a ROS 1 bag, before its index."""
    data = path.read_bytes()
    pos, out, index_pos = 13, [], None
    while pos + 4 <= len(data) and (index_pos is None or pos < index_pos):
        (hlen,) = struct.unpack_from("<I", data, pos)
        header = _bag_fields(data[pos + 4 : pos + 4 + hlen])
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        if index_pos is None:
            (index_pos,) = struct.unpack("<Q", header[b"index_pos"])
        elif header.get(b"op") == b"\x05":
            out.append((pos, pos + 8 + hlen, dlen))
        pos += 8 + hlen + dlen
    return out


def flipped(log: Path, offsets: list[int], name: str) -> Path:
    """A copy of ``log`` with the byte at each offset inverted."""
    data = bytearray(log.read_bytes())
    for off in offsets:
        data[off] ^= 0xFF
    out = log.with_name(name + log.suffix)
    out.write_bytes(bytes(data))
    return out


def write_log(kind: str, folder: Path, scans) -> tuple[Path, list[tuple[int, int, int]]]:
    """A real log of ``kind``, two scans a chunk, and its chunks."""
    if kind == "zstd_mcap":
        log = write_ros2_mcap(folder / "log.mcap", TOPIC, scans, chunk_size=2 * SCAN_BYTES)
        return log, mcap_chunks(log)
    compression = kind.split("_")[0]
    log = write_ros1_bag(folder / "log.bag", TOPIC, scans, compression=compression, chunk_threshold=2 * SCAN_BYTES)
    return log, bag_chunks(log)


def _read(log: Path) -> tuple[int, list[str], int]:
    with open_log(log) as reader:
        n = sum(1 for _ in reader.scans())
        return n, reader.skipped_chunks, len(reader.stats.failures)


@pytest.mark.parametrize("kind", ["zstd_mcap", pytest.param("bz2_bag", marks=pytest.mark.slow), "lz4_bag"])
def test_every_flipped_chunk_is_skipped_or_read_never_a_crash(tmp_path, scans, kind):
    log, chunks = write_log(kind, tmp_path, scans)
    assert len(chunks) >= N // 2
    per_chunk = N // len(chunks) + 1
    detected = 0
    for record, start, size in chunks:
        for frac in OFFSETS:
            off = start + (frac if isinstance(frac, int) else int(size * frac))
            bad = flipped(log, [off], f"flip-{record}-{frac}")
            n, skipped, failures = _read(bad)
            if skipped:
                detected += 1
                assert len(skipped) == 1, skipped
                assert re.fullmatch(rf"chunk at byte {record}: \w+: [^\n]+", skipped[0]), skipped
                assert N - per_chunk <= n < N, (n, skipped)
            else:  # decompressed into other bytes (lz4 has no checksum here): read as it is
                assert kind == "lz4_bag", (record, frac)
                assert n + failures == N
            bad.unlink()
    if kind != "lz4_bag":
        assert detected == len(chunks) * len(OFFSETS)  # zstd and CRC, bz2's own CRC: every flip
    else:
        assert detected > 0


@pytest.mark.parametrize("length", [2**62, 2**64 - 1])
def test_a_record_length_past_the_end_of_the_file_is_where_the_log_ends(tmp_path, scans, length):
    # A chunk's record length corrupted to 2^62: the read asked for that many bytes (MemoryError)
    # before seeing that the file is shorter. Now the log ends there, as a cut one does.
    log, chunks = write_log("zstd_mcap", tmp_path, scans)
    record = chunks[2][0]
    data = bytearray(log.read_bytes())
    struct.pack_into("<Q", data, record + 1, length)
    bad = log.with_name("long.mcap")
    bad.write_bytes(bytes(data))
    with open_log(bad) as reader:
        n = sum(1 for _ in reader.scans())
        assert reader.truncated and reader.truncated_at == record, (reader.truncated, reader.truncated_at)
    assert 4 <= n <= N  # the scans of the two chunks before it, and what the rest gives


def _build(tmp_path: Path, log: Path):
    out = tmp_path / "s.datagraph"
    proc = run_cli("build", log, "-o", out, "--json", *BUILD_OPTS)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    return proc, json.loads(proc.stdout), json.loads((out / "graph.json").read_text())["graph"]


@pytest.mark.slow  # KISS-ICP builds
@pytest.mark.parametrize("kind", ["zstd_mcap", "bz2_bag", "lz4_bag"])
@pytest.mark.parametrize("which", ["first", "middle"])
def test_build_skips_a_corrupt_chunk_counts_and_names_it(tmp_path, scans, kind, which):
    """The first chunk (it holds the channel definitions) or one in the middle: exit 0, its scans
    missing, one warning naming it, provenance counting it."""
    log, chunks = write_log(kind, tmp_path, scans)
    record, start, size = chunks[0] if which == "first" else chunks[len(chunks) // 2]
    # A flip the lz4 frame notices: its frame header's checksum byte (the frame starts the payload).
    off = start + 6 if kind == "lz4_bag" else start + size // 2
    bad = flipped(log, [off], "bad")
    proc, summary, graph = _build(tmp_path, bad)
    with open_log(bad) as reader:
        read = sum(1 for _ in reader.scans())
        reason = reader.skipped_chunks[0]
    assert reason.startswith(f"chunk at byte {record}: ")
    assert summary["scans_read"] == read and 0 < read < N
    assert graph["scans"]["reader"]["skipped_chunks"] == 1
    assert graph["scans"]["reader"]["skipped_chunk_examples"] == [reason]
    warnings = [ln for ln in proc.stderr.splitlines() if ln.startswith("warning:")]
    assert warnings == [f"warning: 1 unreadable chunk(s) of {bad.name} were skipped with the scans in them ({reason})"]
    assert leftovers(tmp_path) == []


@pytest.mark.slow
def test_unindexed_bag_skips_a_corrupt_chunk(tmp_path, scans):
    """A bag whose recording was not closed (index_pos 0) is read chunk by chunk: the same rule."""
    log, chunks = write_log("bz2_bag", tmp_path, scans)
    data = bytearray(log.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    data[at : at + 8] = bytes(8)
    log.write_bytes(bytes(data))
    record, start, size = chunks[2]
    bad = flipped(log, [start + size // 2], "bad")
    proc, summary, graph = _build(tmp_path, bad)
    assert graph["scans"]["reader"]["skipped_chunks"] == 1
    assert graph["scans"]["reader"]["skipped_chunk_examples"][0].startswith(f"chunk at byte {record}: ")
    assert 0 < summary["scans_read"] < N
    assert any("unreadable chunk(s)" in ln for ln in proc.stderr.splitlines())


@pytest.mark.parametrize("kind", ["zstd_mcap", "bz2_bag"])
def test_every_chunk_corrupt_is_one_line_and_exit_2(tmp_path, scans, kind):
    log, chunks = write_log(kind, tmp_path, scans)
    bad = flipped(log, [start + size // 2 for _, start, size in chunks], "bad")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    proc = run_cli("build", bad, "-o", out_dir / "s.datagraph", "-q")
    line = assert_error(proc, 2)
    first = chunks[0][0]
    assert re.fullmatch(
        rf"error: no scan of {TOPIC} in {re.escape(str(bad))} could be read: {len(chunks)} unreadable chunk\(s\) "
        rf"skipped \(first: chunk at byte {first}: \w+: [^\n]+\); the log is damaged",
        line,
    ), line
    assert list(out_dir.iterdir()) == []


@pytest.mark.parametrize("compressed", [False, True])
def test_ros2_bag_whose_metadata_lies_about_message_compression(tmp_path, scans, compressed):
    bag = write_ros2_bag(tmp_path / "bag", TOPIC, scans[:4], compression="message" if compressed else None)
    meta = (bag / "metadata.yaml").read_text()
    mode, fmt = ("''", "''") if compressed else ("MESSAGE", "zstd")
    lie = re.sub(r"compression_mode: .*", f"compression_mode: {mode}", meta)
    lie = re.sub(r"compression_format: .*", f"compression_format: {fmt}", lie)
    assert lie != meta
    (bag / "metadata.yaml").write_text(lie)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    proc = run_cli("build", bag, "-o", out_dir / "s.datagraph", "-q")
    line = assert_error(proc, 2)
    if compressed:  # raw zstd frames taken for CDR: every message fails to decode
        assert line.startswith(f"error: no scan of {TOPIC} in {bag} could be decoded: 4 message(s) failed (first: ")
    else:  # CDR taken for zstd frames: rosbags stops at the first message
        assert line == (
            f"error: no scan of {TOPIC} in {bag} could be read: unreadable after message 0 on {TOPIC} "
            "(ZstdError: Unable to decompress Zstandard data: Unknown frame descriptor; metadata.yaml says "
            "each message is compressed); the log is damaged"
        )
    assert list(out_dir.iterdir()) == []
