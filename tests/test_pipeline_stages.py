"""The build's threading stages (build/stages.py), each on its own: order kept, errors raised on the
caller's side where they happened, no thread left behind after an early stop; and the build's rule
for reading MCAP chunks ahead."""

from __future__ import annotations

import threading
import time

import pytest

from datagraph_cli.build.stages import Background, InOrder, ReadAhead, prefetch


def _threads(name: str) -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == name]


def _counting(n: int, closed: list[bool], fail_at: int | None = None):
    """A generator of 0..n-1 that records whether its ``finally`` ran (its files would close there)."""
    try:
        for i in range(n):
            if i == fail_at:
                raise ValueError(f"bad item {i}")
            yield i
    finally:
        closed.append(True)


# ------------------------------------------------------------------------------------------ prefetch


@pytest.mark.parametrize("depth", [1, 3, 100])
def test_prefetch_keeps_the_order_of_its_source(depth):
    closed: list[bool] = []
    assert list(prefetch(_counting(500, closed), depth, name="t-order")) == list(range(500))
    assert closed == [True]
    assert _threads("t-order") == []


def test_prefetch_raises_the_source_error_at_the_item_where_it_happened():
    closed: list[bool] = []
    it = prefetch(_counting(10, closed, fail_at=2), depth=4, name="t-error")
    assert next(it) == 0 and next(it) == 1
    with pytest.raises(ValueError, match=r"^bad item 2$"):
        next(it)
    assert closed == [True]
    assert _threads("t-error") == []


def test_prefetch_closed_early_stops_its_thread_and_closes_the_source():
    closed: list[bool] = []
    it = prefetch(_counting(10_000, closed), depth=2, name="t-early")
    assert next(it) == 0
    assert len(_threads("t-early")) == 1  # blocked on its full queue
    it.close()
    assert _threads("t-early") == [] and closed == [True]


def test_prefetch_runs_its_source_on_another_thread_ahead_of_the_consumer():
    ran_on: list[str] = []

    def source():
        for i in range(3):
            ran_on.append(threading.current_thread().name)
            yield i

    it = prefetch(source(), depth=3, name="t-ahead")
    assert next(it) == 0
    deadline = time.monotonic() + 10
    while len(ran_on) < 3 and time.monotonic() < deadline:  # the rest is read without being asked for
        time.sleep(0.01)
    assert ran_on == ["t-ahead"] * 3
    assert list(it) == [1, 2]


# ----------------------------------------------------------------------------------------- ReadAhead


@pytest.mark.parametrize("depth", [0, 4])
def test_read_ahead_yields_in_order_and_counts_the_time_in_its_source(depth):
    closed: list[bool] = []
    stage = ReadAhead(_counting(5, closed), depth, name="t-read")
    assert stage.busy == 0.0
    assert list(stage) == list(range(5)) and closed == [True]
    assert stage.busy > 0.0
    assert _threads("t-read") == []


@pytest.mark.parametrize("depth", [0, 4])
def test_read_ahead_raises_the_source_error_in_order(depth):
    closed: list[bool] = []
    stage = ReadAhead(_counting(10, closed, fail_at=3), depth, name="t-read-error")
    assert [next(stage) for _ in range(3)] == [0, 1, 2]
    with pytest.raises(ValueError, match=r"^bad item 3$"):
        next(stage)
    stage.close()
    assert closed == [True] and _threads("t-read-error") == []


@pytest.mark.parametrize("depth", [0, 4])
def test_read_ahead_closed_early_closes_its_source_and_leaves_no_thread(depth):
    closed: list[bool] = []
    stage = ReadAhead(_counting(10_000, closed), depth, name="t-read-early")
    assert next(stage) == 0
    stage.close()
    assert closed == [True] and _threads("t-read-early") == []


# ------------------------------------------------------------------------------------------- InOrder


def test_inline_batches_run_in_order_at_the_count_or_the_size_limit():
    seen: list[int] = []
    stage = InOrder(seen.append, depth=0, batch=4, batch_size=100)
    for i in range(3):
        stage.submit(i, size=10)
    assert seen == []  # held: 3 calls, 30 units
    stage.submit(3, size=10)
    assert seen == [0, 1, 2, 3]  # the 4th call fills the batch
    stage.submit(4, size=60)
    stage.submit(5, size=60)  # 120 units: over the size limit before the count
    assert seen == [0, 1, 2, 3, 4, 5]
    stage.submit(6)
    stage.join()  # runs what is left
    assert seen == list(range(7))


def test_inline_default_runs_each_call_at_once():
    seen: list[int] = []
    stage = InOrder(seen.append, depth=0)
    stage.submit(1)
    assert seen == [1]


def _fail_on(bad: int, seen: list[int]):
    def fn(i: int) -> None:
        if i == bad:
            raise ValueError(f"bad {i}")
        seen.append(i)

    return fn


def test_inline_error_is_raised_by_the_submit_that_ran_it_and_the_rest_is_dropped():
    seen: list[int] = []
    stage = InOrder(_fail_on(2, seen), depth=0, batch=4)
    for i in range(3):
        stage.submit(i)
    with pytest.raises(ValueError, match=r"^bad 2$"):
        stage.submit(3)
    assert seen == [0, 1]
    stage.join()  # nothing left to run
    assert seen == [0, 1]


def test_threaded_runs_in_order_on_its_own_thread():
    seen: list[tuple[int, str]] = []
    stage = InOrder(lambda i: seen.append((i, threading.current_thread().name)), depth=2, name="t-in-order")
    for i in range(50):
        stage.submit(i)
    stage.join()
    assert seen == [(i, "t-in-order") for i in range(50)]
    assert _threads("t-in-order") == []


def test_threaded_error_is_raised_by_a_later_submit_or_join_and_the_rest_is_dropped():
    seen: list[int] = []
    stage = InOrder(_fail_on(5, seen), depth=2, name="t-in-order-error")
    with pytest.raises(ValueError, match=r"^bad 5$"):
        for i in range(10):
            stage.submit(i)
        stage.join()
    stage.close()
    assert seen == [0, 1, 2, 3, 4]
    assert _threads("t-in-order-error") == []


def test_threaded_close_stops_without_finishing_and_leaves_no_thread():
    running, release = threading.Event(), threading.Event()
    seen: list[int] = []

    def fn(i: int) -> None:
        running.set()
        release.wait(10)
        seen.append(i)

    stage = InOrder(fn, depth=2, name="t-in-order-close")
    for i in range(3):  # one running (blocked), two queued
        stage.submit(i)
    assert running.wait(10)
    threading.Timer(0.5, release.set).start()  # the running call ends after close() has begun
    stage.close()
    stage.close()  # idempotent
    assert _threads("t-in-order-close") == []
    assert seen == [0]  # the queued calls were dropped


# ---------------------------------------------------------------------------------------- Background


def test_background_returns_the_value_computed_on_its_thread():
    job = Background(lambda a, b: (a + b, threading.current_thread().name), 2, 3, name="t-bg")
    assert job.result() == (5, "t-bg")
    assert _threads("t-bg") == []


def test_background_raises_its_error_on_the_caller_thread():
    def fail() -> None:
        raise OSError("disk gone")

    job = Background(fail, name="t-bg-error")
    with pytest.raises(OSError, match=r"^disk gone$"):
        job.result()


def test_background_nice_lowers_only_its_own_thread(monkeypatch):
    import os
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("per-thread niceness is Linux's")
    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    job = Background(lambda: os.getpriority(os.PRIO_PROCESS, threading.get_native_id()), nice=5, name="t-bg-nice")
    assert job.result() == min(19, before + 5)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before


# ------------------------------------------------------------------------------- the build's rule


@pytest.mark.slow
@pytest.mark.parametrize("columns, dense", [(150, False), (900, True)])
def test_build_reads_ahead_on_a_thread_only_for_dense_scans(tmp_path, monkeypatch, columns, dense):
    """The reader thread pays where the build deskews in numpy (it leaves a core spare), and only
    contends with KISS-ICP's TBB pool on sparse scans: it starts at the first dense scan, else never."""
    from datagraph_cli.build import pipeline
    from datagraph_cli.build.odometry import NUMPY_DESKEW_FROM
    from datagraph_cli.io.logs import open_log
    from datagraph_cli.io.mcap import READ_AHEAD_CHUNKS
    from datagraph_cli.sim.simulate import simulate_log

    started: list[int] = []

    def spy(source, depth):
        started.append(depth)
        return prefetch(source, depth)

    monkeypatch.setattr(pipeline, "prefetch", spy)
    log = tmp_path / "s.mcap"
    simulate_log(log, rooms=6, seed=3, columns=columns, max_scans=12)
    with open_log(log) as reader:
        points = len(next(reader.scans()).points)
    assert (points >= NUMPY_DESKEW_FROM) == dense
    res = pipeline.build_datagraph(log, tmp_path / "s.datagraph")
    assert res.scans_registered == 12
    assert started == ([READ_AHEAD_CHUNKS] if dense else [])  # the MCAP reader's chunks, once


def test_build_result_carries_every_warning_the_build_gave(tmp_path):
    """``BuildResult.warnings``: what ``on_warning`` was told, in order (two scans with too few points
    and the time field nobody reads)."""
    from logwriters import write_ros2_mcap

    from datagraph_cli.build.odometry import OdometryConfig
    from datagraph_cli.build.pipeline import BuildConfig, build_datagraph
    from datagraph_cli.io.logs import open_log
    from datagraph_cli.sim.simulate import simulate_log

    sim = simulate_log(tmp_path / "s.mcap", rooms=6, seed=3, max_scans=14)
    with open_log(sim.log_path) as reader:
        scans = [(s.stamp_ns, s.points, s.times) for s in reader.scans()]
    scans = [
        (t, p[:40], None if ts is None else ts[:40]) if i in (4, 5) else (t, p, ts)
        for i, (t, p, ts) in enumerate(scans)
    ]
    log = write_ros2_mcap(tmp_path / "few.mcap", "/points", scans, layout="velodyne", time_names=("foo_time",))
    told: list[str] = []
    config = BuildConfig(odometry=OdometryConfig(voxel_size=0.5), loop_closure={"enabled": False})
    result = build_datagraph(log, tmp_path / "few.datagraph", config, on_warning=told.append)
    assert result.scans_registered == len(scans) - 2
    assert [w.split(":")[0] for w in told] == [
        "scans on /points have field(s) that look like per-point times but are not read",
        "2 scan(s) skipped",
    ]
    assert result.warnings == told
