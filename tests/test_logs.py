"""open_log over every form written by the real writers, real recordings, cut files and bad input."""

from __future__ import annotations

import hashlib
import shutil

import numpy as np
import pytest
from logwriters import WRITERS, expected, random_scans, write_ros1_bag, write_ros2_mcap

from datagraph_cli.errors import LogError
from datagraph_cli.io.logs import log_fingerprint, open_log

TOPIC = "/lidar/points"
FORMATS = sorted(WRITERS)


def assert_scans_equal(got, scans, layout):
    assert len(got) == len(scans)
    for i, (g, s) in enumerate(zip(got, scans)):
        want_p, want_t = expected(s, layout)
        assert g.stamp_ns == s[0] and g.index == i
        np.testing.assert_array_equal(g.points, want_p)
        np.testing.assert_allclose(g.times, want_t, rtol=0, atol=1e-9)
        assert g.times.size in (0, len(g.points)) and (g.times.size > 0) == (want_t.size > 0)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(
    "layout, opts",
    [("ouster", {"height": 4, "row_pad": 12}), ("velodyne", {"big_endian": True}), ("hesai", {}), ("plain", {})],
)
def test_round_trip_every_form(tmp_path, fmt, layout, opts):
    scans = random_scans(3, 400, seed=len(fmt))
    path = WRITERS[fmt](tmp_path, TOPIC, scans, layout=layout, extra_topics=True, **opts)
    with open_log(path) as log:
        names = {t.name: t for t in log.topics()}
        assert names[TOPIC].msgtype == "sensor_msgs/msg/PointCloud2" and names[TOPIC].count == 3
        assert names["/status"].msgtype == "std_msgs/msg/String"
        assert names[TOPIC].encoding == ("ros1" if "ros1" in fmt else "cdr")
        assert log.select_topic(None) == TOPIC and log.scan_count(TOPIC) == 3
        got = list(log.scans(TOPIC))
        assert not log.truncated and log.stats.messages_read == 3 and log.stats.skipped == 0
    assert_scans_equal(got, scans, layout)
    if layout == "plain":
        assert all(g.times.size == 0 for g in got)


@pytest.mark.parametrize("fmt", FORMATS)
def test_stamp_is_header_stamp_not_log_time(tmp_path, fmt):
    scans = random_scans(2, 50)
    path = WRITERS[fmt](tmp_path, TOPIC, scans, log_offset_ns=3_000_000_000)
    with open_log(path) as log:
        assert [s.stamp_ns for s in log.scans()] == [s[0] for s in scans]


@pytest.mark.parametrize("fmt", FORMATS)
def test_topic_selection_errors(tmp_path, fmt):
    scans = random_scans(2, 50)
    path = WRITERS[fmt](tmp_path, TOPIC, scans, extra_topics=True, second_topic="/velo", second_scans=scans[:1])
    with open_log(path) as log:
        with pytest.raises(
            LogError,
            match=r"2 PointCloud2 topics: /lidar/points \(2 msgs\), /velo \(1 msgs\); pass `topic` to pick one$",
        ):
            log.select_topic(None)
        with pytest.raises(LogError, match=r"no topic /nope in .*PointCloud2 topics: /lidar/points"):
            log.select_topic("/nope")
        with pytest.raises(LogError, match=r"topic /status is std_msgs/msg/String, not PointCloud2"):
            log.select_topic("/status")
        assert log.select_topic("/velo") == "/velo"
        assert len(list(log.scans("/velo"))) == 1


def test_no_pointcloud_topic_lists_the_topics(tmp_path):
    from mcap_ros2.writer import Writer

    path = tmp_path / "strings.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        s = w.register_msgdef("std_msgs/msg/String", "string data")
        w.write_message("/chatter", s, {"data": "hi"}, log_time=1)
        w.finish()
    with (
        open_log(path) as log,
        pytest.raises(
            LogError,
            match=r"no sensor_msgs/PointCloud2 topic in strings.mcap; its topics: /chatter \(std_msgs/msg/String\)",
        ),
    ):
        log.select_topic(None)


def test_scans_stream_lazily(tmp_path):
    scans = random_scans(4, 50)
    path = write_ros2_mcap(tmp_path / "a.mcap", TOPIC, scans)
    with open_log(path) as log:
        it = log.scans()
        first = next(it)
        assert first.stamp_ns == scans[0][0] and log.stats.messages_read == 1


@pytest.mark.parametrize("chunk_size", [1 << 20, 1 << 12])
def test_mcap_read_ahead_reads_what_the_inline_reader_reads(tmp_path, chunk_size):
    """Chunks read and decompressed on a thread ahead of decoding, from the start or switched on after
    the first scan: same scans, same truncation, and no thread left behind when the reader stops early
    or the file is cut."""
    import threading

    from datagraph_cli.build.stages import prefetch

    started: list[int] = []  # scans decoded when the reader thread was started
    decoded = [0]

    def spy(source, depth):
        started.append(decoded[0])
        assert depth >= 1
        return prefetch(source, depth, name="test-read-ahead")

    def read(path, mode: str) -> tuple[list, list[int], object]:
        started.clear()
        decoded[0] = 0
        got = []
        with open_log(path) as log:
            if mode == "start":
                log.read_ahead_with(spy)
            for scan in log.scans(TOPIC):
                got.append(scan)
                decoded[0] += 1
                if mode == "switch" and not log.read_ahead:
                    log.read_ahead_with(spy)
            assert log.read_ahead == (mode != "off")
            return got, list(started), log.truncated_at

    scans = random_scans(6, 2000)
    path = write_ros2_mcap(tmp_path / "a.mcap", TOPIC, scans, extra_topics=True, chunk_size=chunk_size)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.7)])
    results = {}
    # Switched on at the first scan, it starts with the next chunk: 4 KB chunks hold one scan each, a
    # 1 MB chunk all six.
    switched = 1 if chunk_size < 1 << 20 else 6
    for mode, when in (("off", []), ("start", [0]), ("switch", [switched])):
        full, full_started, _ = read(path, mode)
        assert full_started == when
        part, _, truncated_at = read(cut, mode)
        results[mode] = (len(full), len(part), truncated_at)
        assert_scans_equal(full, scans, "ouster")
        assert_scans_equal(part, scans[: len(part)], "ouster")
        with open_log(path) as log:
            if mode != "off":
                log.read_ahead_with(spy)
            it = log.scans(TOPIC)
            next(it)
            it.close()  # stops early: the reader thread ends with it
        assert not [t for t in threading.enumerate() if t.name == "test-read-ahead"]
    assert results["off"] == results["start"] == results["switch"]
    assert results["off"][0] == 6 and 1 <= results["off"][1] < 6


@pytest.mark.parametrize("fmt", ["ros1_bag", "ros2_bag_sqlite3"])
def test_read_ahead_is_ignored_where_reading_has_no_work_for_a_thread(tmp_path, fmt):
    """Only MCAP files decompress in a pass of their own: the other forms read as before."""
    scans = random_scans(3, 200)
    path = WRITERS[fmt](tmp_path, TOPIC, scans)

    def refuse(source, depth):
        raise AssertionError("no read-ahead thread for this form")

    with open_log(path) as log:
        log.read_ahead_with(refuse)
        assert not log.read_ahead
        assert_scans_equal(list(log.scans(TOPIC)), scans, "ouster")


@pytest.mark.parametrize("fmt", FORMATS)
def test_bad_message_is_recorded_and_skipped(tmp_path, monkeypatch, fmt):
    import logwriters

    scans = random_scans(3, 50)
    real = logwriters.make_cloud

    def short_second(scan, *a, **kw):
        c = real(scan, *a, **kw)
        if c.stamp_ns == scans[1][0]:
            c.data = c.data[:10]  # shorter than its width * point_step declare
        return c

    monkeypatch.setattr(logwriters, "make_cloud", short_second)
    path = WRITERS[fmt](tmp_path, TOPIC, scans)
    with open_log(path) as log:
        got = list(log.scans())
    assert [g.index for g in got] == [0, 2]
    assert log.stats.messages_read == 3 and log.stats.skipped == 1 and log.stats.empty == []
    (failure,) = log.stats.failures
    assert failure.index == 1
    assert failure.reason == (
        "PointCloud2Error: PointCloud2 data is 10 bytes, shorter than declared 1x50 points "
        "(point_step 48, row_step 2400) = 2400 bytes"
    )


def test_empty_cloud_is_skipped_and_counted(tmp_path):
    scans = random_scans(2, 20, invalid=False)
    scans[0] = (scans[0][0], np.zeros((20, 3)), scans[0][2])
    path = write_ros2_mcap(tmp_path / "a.mcap", TOPIC, scans)
    with open_log(path) as log:
        got = list(log.scans())
    assert [g.index for g in got] == [1] and log.stats.empty == [0]


# ---------------------------------------------------------------------------------------- truncation


@pytest.mark.parametrize("chunk_size", [1 << 20, 1 << 12])
@pytest.mark.parametrize("writer", ["ros2_mcap", "ros1_mcap"])
def test_truncated_mcap_yields_complete_messages(tmp_path, writer, chunk_size):
    scans = random_scans(6, 2000)  # zstd only gives back complete blocks (<= 128 KiB) of a cut chunk
    path = WRITERS[writer](tmp_path, TOPIC, scans, extra_topics=True, chunk_size=chunk_size)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    counts = []
    for frac in (0.3, 0.6, 0.9):
        cut.write_bytes(data[: int(len(data) * frac)])
        with open_log(cut) as log:
            got = list(log.scans(TOPIC))
            assert log.truncated and isinstance(log.truncated_at, int) and 8 <= log.truncated_at < len(data) * frac
            assert log.truncation.startswith("file ends inside a record")
            assert log.truncation.endswith(f" starting at byte {log.truncated_at}")
        assert_scans_equal(got, scans[: len(got)], "ouster")
        counts.append(len(got))
    assert counts == sorted(counts) and counts[-1] >= 4 and counts[0] >= 1


def test_mcap_cut_in_summary_keeps_all_messages(tmp_path):
    scans = random_scans(3, 100)
    data = write_ros2_mcap(tmp_path / "a.mcap", TOPIC, scans).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:-30])
    with open_log(cut) as log:
        assert len(list(log.scans())) == 3 and log.truncated


@pytest.mark.parametrize(
    "opts", [{}, {"chunk_threshold": 4096}, {"compression": "lz4"}, {"compression": "bz2", "chunk_threshold": 4096}]
)
def test_truncated_ros1_bag_yields_complete_messages(tmp_path, opts):
    scans = random_scans(6, 600)
    data = write_ros1_bag(tmp_path / "a.bag", TOPIC, scans, extra_topics=True, **opts).read_bytes()
    cut = tmp_path / "cut.bag"
    for frac in (0.5, 0.95):
        cut.write_bytes(data[: int(len(data) * frac)])
        with open_log(cut) as log:
            got = list(log.scans(TOPIC))
            assert log.truncated
        assert 1 <= len(got) < 6 or (frac == 0.95 and len(got) >= 4)
        assert_scans_equal(got, scans[: len(got)], "ouster")


def test_ros1_bag_cut_inside_index_keeps_all_messages(tmp_path):
    scans = random_scans(3, 100)
    data = write_ros1_bag(tmp_path / "a.bag", TOPIC, scans).read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[:-20])
    with open_log(cut) as log:
        got = list(log.scans())
        assert log.truncated
        # the index starts inside the file but its end is gone: rosbags refuses it, the chunks are read in order
        assert str(log.truncated_at).startswith("bag index unreadable (")
        assert log.truncation == f"log cut short: {log.truncated_at}"
    assert_scans_equal(got, scans, "ouster")


def test_ros2_bag_folder_without_metadata_reads_its_mcap(tmp_path):
    scans = random_scans(2, 100)
    folder = WRITERS["ros2_bag_mcap"](tmp_path, TOPIC, scans)
    (folder / "metadata.yaml").unlink()
    with open_log(folder) as log:
        assert_scans_equal(list(log.scans()), scans, "ouster")


# ----------------------------------------------------------------------------------------- bad input

GUIDE = "expected a ROS 2/ROS 1 .mcap, a ROS 1 .bag or a ROS 2 bag folder"


@pytest.mark.parametrize(
    "make, what",
    [
        (lambda d: d / "missing.mcap", "no such file or folder"),
        (lambda d: (d / "empty").mkdir() or d / "empty", "not a ROS 2 bag folder (no metadata.yaml)"),
        (lambda d: (d / "x.mcap").write_text("hello, world\n") and d / "x.mcap", "not an MCAP file (bad magic)"),
        (lambda d: (d / "x.bag").write_text("hello, world\n") and d / "x.bag", "not a ROS 1 bag (bad magic)"),
        (lambda d: (d / "e.mcap").write_bytes(b"") or d / "e.mcap", "empty file"),
        (lambda d: (d / "x.txt").write_text("hello") and d / "x.txt", "unknown log format"),
        (
            lambda d: (d / "x.bag").write_bytes(b"#ROSBAG V1.2\n" + bytes(64)) and d / "x.bag",
            "unsupported ROS 1 bag version 1.2 (only 2.0)",
        ),
        (
            lambda d: (d / "x.db3").write_bytes(b"SQLite format 3\0" + bytes(64)) and d / "x.db3",
            "a ROS 2 storage file; pass its bag folder (with metadata.yaml)",
        ),
    ],
)
def test_bad_input_one_line_error(tmp_path, make, what):
    path = make(tmp_path)
    with pytest.raises(LogError) as err:
        open_log(path)
    assert str(err.value) == f"{what}: {path} — {GUIDE}"


def test_fingerprint_file_and_folder(tmp_path):
    scans = random_scans(1, 10)
    f = write_ros2_mcap(tmp_path / "a.mcap", TOPIC, scans)
    assert log_fingerprint(f) == hashlib.sha256(f.read_bytes()).hexdigest()
    folder = WRITERS["ros2_bag_sqlite3"](tmp_path, TOPIC, scans)
    fp = log_fingerprint(folder)
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    assert log_fingerprint(copy) == fp
    (copy / "metadata.yaml").write_text((copy / "metadata.yaml").read_text() + "\n")
    assert log_fingerprint(copy) != fp


# ------------------------------------------------------------------------------------- real recordings


def test_real_ouster_ros1_mcap(shared_real):
    path = shared_real / "ouster_os1_ros1mcap" / "test.mcap"
    with open_log(path) as log:
        assert log.select_topic(None) == "/os1_cloud_node/points"
        assert log.scan_count("/os1_cloud_node/points") == 2
        got = list(log.scans())
    assert len(got) == 2 and not log.truncated
    for s in got:
        assert 45_000 < len(s.points) < 46_500  # of 64*2048 = 131072; no-returns dropped
        assert np.isfinite(s.points).all() and (s.points != 0).any(axis=1).all()
        assert s.times.size == len(s.points) and 0 <= s.times.min() and s.times.max() < 0.11
        assert s.stamp_ns == 1588075038629915872 or s.stamp_ns > 1588075038629915872
        assert np.linalg.norm(s.points, axis=1).max() < 200


@pytest.mark.parametrize("fmt", ["ros2_mcap", "ros1_bag"])
def test_real_kitti_bins_round_trip(shared_real, tmp_path, fmt):
    bins = sorted((shared_real / "kitti00" / "velodyne").glob("*.bin"))[:2]
    clouds = [np.fromfile(b, dtype=np.float32).reshape(-1, 4) for b in bins]
    scans = [
        (1_317_000_000_000_000_000 + k * 100_000_000, c[:, :3].astype(np.float64), None) for k, c in enumerate(clouds)
    ]
    path = WRITERS[fmt](tmp_path, "/velodyne_points", scans, layout="plain")
    with open_log(path) as log:
        got = list(log.scans())
    assert len(got) == 2
    for g, c in zip(got, clouds):
        keep = np.isfinite(c[:, :3]).all(axis=1) & (c[:, :3] != 0).any(axis=1)
        np.testing.assert_array_equal(g.points, c[keep, :3].astype(np.float64))
        assert len(g.points) > 100_000
