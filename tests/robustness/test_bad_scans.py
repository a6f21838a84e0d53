"""Bad topics and bad scans: clear errors for the topic choice; bad scans skipped, counted, never a crash."""

from __future__ import annotations

import json
import re

import logwriters
import numpy as np
import pytest
from logwriters import write_ros2_mcap
from robust_helpers import BUILD_OPTS, TOPIC, assert_error, drive, leftovers, run_cli

N = 30


@pytest.fixture(scope="module")
def scans():
    return drive(N)


def _build(tmp_path, log, *extra):
    out = tmp_path / "s.datagraph"
    proc = run_cli("build", log, "-o", out, "--json", *BUILD_OPTS, *extra)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    graph = json.loads((out / "graph.json").read_text())["graph"]
    return proc, json.loads(proc.stdout), graph


def _refused(tmp_path, log, *words, extra=()):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    proc = run_cli("build", log, "-o", out_dir / "s.datagraph", "-q", *extra)
    line = assert_error(proc, 2, *words)
    assert list(out_dir.iterdir()) == []
    return line


def _warnings(proc) -> list[str]:
    return [ln for ln in proc.stderr.splitlines() if ln.startswith("warning:")]


def _string_only_log(path):
    from mcap_ros2.writer import Writer

    with path.open("wb") as f:
        w = Writer(f)
        s = w.register_msgdef("std_msgs/msg/String", "string data")
        for i in range(5):
            w.write_message("/status", s, {"data": f"ok {i}"}, log_time=i * 1000)
        w.finish()
    return path


# ------------------------------------------------------------------------------------- topics


def test_no_pointcloud2_topic(tmp_path):
    log = _string_only_log(tmp_path / "status.mcap")
    line = _refused(tmp_path, log)
    assert line == "error: no sensor_msgs/PointCloud2 topic in status.mcap; its topics: /status (std_msgs/msg/String)"


def test_several_pointcloud2_topics_and_no_topic_option(tmp_path, scans):
    log = write_ros2_mcap(tmp_path / "two.mcap", TOPIC, scans[:5], second_topic="/rear/points", second_scans=scans[:3])
    line = _refused(tmp_path, log)
    assert line == (
        f"error: two.mcap has 2 PointCloud2 topics: {TOPIC} (5 msgs), /rear/points (3 msgs); pass --topic to pick one"
    )


def test_several_pointcloud2_topics_pick_one_with_topic(tmp_path, scans):
    log = write_ros2_mcap(tmp_path / "two.mcap", TOPIC, scans, second_topic="/rear/points", second_scans=scans[:3])
    _, summary, graph = _build(tmp_path, log, "--topic", TOPIC)
    assert graph["topic"] == TOPIC and summary["scans_read"] == N


def test_topic_that_does_not_exist(tmp_path, scans):
    log = write_ros2_mcap(tmp_path / "one.mcap", TOPIC, scans[:5], extra_topics=True)
    line = _refused(tmp_path, log, extra=("--topic", "/velodyne_points"))
    assert line == f"error: no topic /velodyne_points in one.mcap; PointCloud2 topics: {TOPIC} (5 msgs)"


def test_topic_that_is_not_pointcloud2(tmp_path, scans):
    log = write_ros2_mcap(tmp_path / "one.mcap", TOPIC, scans[:5], extra_topics=True)
    line = _refused(tmp_path, log, extra=("--topic", "/status"))
    assert line == (
        "error: topic /status is std_msgs/msg/String, not PointCloud2 in one.mcap; "
        f"PointCloud2 topics: {TOPIC} (5 msgs)"
    )


# ------------------------------------------------------------------------------ bad messages


def test_messages_with_corrupted_data_length_are_skipped_and_counted(tmp_path, scans, monkeypatch):
    bad = {scans[7][0], scans[19][0]}
    real = logwriters.make_cloud

    def short_data(scan, *a, **kw):
        c = real(scan, *a, **kw)
        if c.stamp_ns in bad:
            c.data = c.data[: len(c.data) // 3]  # declares width*point_step, carries a third
        return c

    monkeypatch.setattr(logwriters, "make_cloud", short_data)
    log = write_ros2_mcap(tmp_path / "corrupt.mcap", TOPIC, scans)
    proc, summary, graph = _build(tmp_path, log)
    reader = graph["scans"]["reader"]
    assert reader["decode_failures"] == 2
    assert [e["index"] for e in reader["decode_failure_examples"]] == [7, 19]
    reason = reader["decode_failure_examples"][0]["reason"]
    assert re.fullmatch(
        r"PointCloud2Error: PointCloud2 data is \d+ bytes, shorter than declared 1x\d+ points .*", reason
    )
    assert summary["scans_read"] == N - 2 and summary["scans_registered"] == N - 2
    assert _warnings(proc) == [
        f"warning: 2 message(s) on {TOPIC} failed to decode and were skipped (first: message 7: {reason})"
    ]


def test_empty_scans_are_skipped_and_counted(tmp_path, scans):
    mixed = [(s, np.zeros((0, 3)), None) if i in (3, 4, 11) else (s, p, t) for i, (s, p, t) in enumerate(scans)]
    log = write_ros2_mcap(tmp_path / "empty.mcap", TOPIC, mixed)
    proc, summary, graph = _build(tmp_path, log)
    assert graph["scans"]["reader"]["empty_scans"] == 3
    assert summary["scans_registered"] == N - 3
    assert _warnings(proc) == [f"warning: 3 scan(s) on {TOPIC} had no valid point and were skipped"]


def test_all_nan_scans_are_skipped_and_counted(tmp_path, scans):
    mixed = [(s, np.full_like(p, np.nan), t) if i in (5, 6) else (s, p, t) for i, (s, p, t) in enumerate(scans)]
    log = write_ros2_mcap(tmp_path / "nan.mcap", TOPIC, mixed)
    _, summary, graph = _build(tmp_path, log)
    assert graph["scans"]["reader"]["empty_scans"] == 2
    assert summary["scans_registered"] == N - 2


def test_scans_with_too_few_points_are_skipped_and_counted(tmp_path, scans):
    mixed = [(s, p[:40], t[:40]) if i in (9, 10) else (s, p, t) for i, (s, p, t) in enumerate(scans)]
    log = write_ros2_mcap(tmp_path / "few.mcap", TOPIC, mixed)
    proc, summary, graph = _build(tmp_path, log)
    assert graph["scans"]["skipped_too_few_points"] == 2
    assert summary["scans_registered"] == N - 2
    assert _warnings(proc) == ["warning: 2 scan(s) skipped: 2 with too few points, 0 out of time order"]


def test_log_where_no_scan_can_be_registered_is_an_error_without_store(tmp_path, scans):
    tiny = [(s, p[:20], t[:20]) for s, p, t in scans[:5]]
    log = write_ros2_mcap(tmp_path / "tiny.mcap", TOPIC, tiny)
    line = _refused(tmp_path, log)
    assert line == (
        f"error: no scan of {TOPIC} in {log} could be registered (5 read, 5 with too few points); "
        "is this the lidar topic?"
    )
    assert leftovers(tmp_path) == []


def test_a_log_of_empty_scans_says_they_were_empty(tmp_path, scans):
    # was: "(0 read, 0 with too few points); is this the lidar topic?"
    log = write_ros2_mcap(tmp_path / "void.mcap", TOPIC, [(s, np.zeros((0, 3)), None) for s, _, _ in scans[:5]])
    line = _refused(tmp_path, log)
    assert line == (
        f"error: no scan of {TOPIC} in {log} has a point: all 5 scan(s) are empty (every point NaN, infinite "
        "or 0, 0, 0); the lidar returned nothing"
    )


def test_a_duplicated_message_is_counted_as_one_not_as_out_of_time_order(tmp_path, scans):
    twice = [x for i, sc in enumerate(scans) for x in ([sc, sc] if i in (4, 7) else [sc])]
    log = write_ros2_mcap(tmp_path / "twice.mcap", TOPIC, twice)
    proc, summary, graph = _build(tmp_path, log)
    assert (graph["scans"]["skipped_duplicate"], graph["scans"]["skipped_out_of_order"]) == (2, 0)
    assert summary["scans_registered"] == N
    assert _warnings(proc) == [
        "warning: 2 scan(s) skipped: 0 with too few points, 0 out of time order, 2 duplicated (the stamp of the "
        "scan before again)"
    ]


def test_equal_per_point_timestamps_do_not_abort_kiss_icp(tmp_path, scans):
    """KISS-ICP's deskew asserts (process abort) on all-equal times: every scan here has them."""
    same = [(s, p, np.full(len(p), 0.05)) for s, p, t in scans]
    log = write_ros2_mcap(tmp_path / "same.mcap", TOPIC, same)
    _, summary, graph = _build(tmp_path, log)
    assert summary["scans_registered"] == N
    assert graph["scans"]["no_deskew_no_times"] + graph["scans"]["no_deskew_equal_times"] == N


def test_almost_equal_per_point_timestamps_are_not_deskewed(tmp_path, scans):
    """Spread below a microsecond (float32 ``time`` field): the odometry guard, not the decoder, catches it."""
    near = [(s, p, 0.05 + (np.arange(len(p)) % 3) * 4e-9) for s, p, t in scans]
    log = write_ros2_mcap(tmp_path / "near.mcap", TOPIC, near, layout="velodyne")
    _, summary, graph = _build(tmp_path, log)
    assert summary["scans_registered"] == N
    assert graph["scans"]["no_deskew_equal_times"] == N


def test_time_field_partially_nan(tmp_path, scans):
    """Fewer usable per-point times than points: registered without deskew, not an IndexError."""
    rng = np.random.default_rng(3)
    holes = []
    for s, p, t in scans:
        t = t.copy()
        t[rng.choice(len(t), len(t) // 4, replace=False)] = np.nan
        holes.append((s, p, t))
    log = write_ros2_mcap(tmp_path / "holes.mcap", TOPIC, holes, layout="velodyne")
    _, summary, graph = _build(tmp_path, log)
    assert summary["scans_registered"] == N
    st = graph["scans"]
    assert st["no_deskew_no_times"] + st["no_deskew_time_count_mismatch"] + st["no_deskew_equal_times"] == N


@pytest.mark.slow  # a KISS-ICP build
@pytest.mark.parametrize("layout, absurd", [("velodyne", 3e38), ("hesai", -3e38), ("hesai", 1e300)])
def test_absurd_per_point_times_are_no_usable_times(tmp_path, scans, layout, absurd):
    """Finite per-point times of +-3e38 s (or 1e300 in a float64 field) in two scans: those two are
    registered without deskew and counted, never an int64 overflow of the pose stamps."""
    odd = []
    for i, (s, p, t) in enumerate(scans):
        if i in (4, 17):
            t = t.copy()
            t[::9] = absurd
        odd.append((s, p, t))
    log = write_ros2_mcap(tmp_path / "absurd.mcap", TOPIC, odd, layout=layout)
    proc, summary, graph = _build(tmp_path, log)
    assert summary["scans_registered"] == N
    assert graph["scans"]["no_deskew_absurd_times"] == 2
    assert graph["scans"]["no_deskew_no_times"] == graph["scans"]["no_deskew_equal_times"] == 0
    assert _warnings(proc) == [
        f"warning: 2 scan(s) on {TOPIC} have per-point times more than 60 s from their stamp and were "
        "registered without deskew"
    ]
    t0, t1 = graph["time_span"]
    assert 0 < t1 - t0 < N * 0.1 + 1  # the pose stamps are the scans' own times
    stamps = [float(line.split()[0]) for line in (tmp_path / "s.datagraph" / "trajectory.tum").read_text().splitlines()]
    assert len(stamps) == N and stamps == sorted(stamps)


def _restamp(monkeypatch, index, shift_ns):
    """Shift the header stamp of message ``index`` only; log times stay in order (a clock glitch)."""
    real = logwriters._plan

    def plan(topic, scans, opts):
        out = real(topic, scans, opts)
        out[index][2].stamp_ns += shift_ns
        return out

    monkeypatch.setattr(logwriters, "_plan", plan)


def test_scan_far_in_the_past_is_skipped_and_counted(tmp_path, scans, monkeypatch):
    _restamp(monkeypatch, 12, -3600 * 10**9)
    log = write_ros2_mcap(tmp_path / "past.mcap", TOPIC, scans)
    proc, summary, graph = _build(tmp_path, log)
    assert graph["scans"]["skipped_out_of_order"] == 1
    assert summary["scans_registered"] == N - 1
    assert _warnings(proc) == ["warning: 1 scan(s) skipped: 0 with too few points, 1 out of time order"]


def test_scan_far_in_the_future_does_not_discard_the_rest(tmp_path, scans, monkeypatch):
    """One scan stamped an hour ahead (a clock glitch) must cost that scan, not every scan after it."""
    _restamp(monkeypatch, 12, 3600 * 10**9)
    log = write_ros2_mcap(tmp_path / "future.mcap", TOPIC, scans)
    proc, summary, graph = _build(tmp_path, log)
    assert graph["scans"]["skipped_out_of_order"] == 1
    assert summary["scans_registered"] == N - 1
    assert graph["time_span"][1] - graph["time_span"][0] < 60
    assert _warnings(proc) == ["warning: 1 scan(s) skipped: 0 with too few points, 1 out of time order"]
