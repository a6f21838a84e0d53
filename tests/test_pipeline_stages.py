"""The build's in-order stage runner (pipeline._InOrder): batched inline, or on its own thread."""

from __future__ import annotations

import pytest

from datagraph_cli.build.pipeline import _InOrder


def test_inline_batches_run_in_order_at_the_count_or_the_size_limit():
    seen: list[int] = []
    stage = _InOrder(seen.append, depth=0, batch=4, batch_size=100)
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
    assert stage.busy > 0


def test_inline_default_runs_each_call_at_once():
    seen: list[int] = []
    stage = _InOrder(seen.append, depth=0)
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
    stage = _InOrder(_fail_on(2, seen), depth=0, batch=4)
    for i in range(3):
        stage.submit(i)
    with pytest.raises(ValueError, match="bad 2"):
        stage.submit(3)
    assert seen == [0, 1]
    stage.join()  # nothing left to run
    assert seen == [0, 1]


def test_threaded_runs_in_order_and_raises_at_join():
    seen: list[int] = []
    stage = _InOrder(seen.append, depth=2)
    for i in range(50):
        stage.submit(i)
    stage.join()
    assert seen == list(range(50))

    seen2: list[int] = []
    stage = _InOrder(_fail_on(5, seen2), depth=2)
    with pytest.raises(ValueError, match="bad 5"):
        for i in range(10):
            stage.submit(i)
        stage.join()
    stage.close()
    assert seen2 == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("columns, dense", [(150, False), (900, True)])
def test_build_reads_ahead_on_a_thread_only_for_dense_scans(tmp_path, monkeypatch, columns, dense):
    """The reader thread pays where the build deskews in numpy (it leaves a core spare), and only
    contends with KISS-ICP's TBB pool on sparse scans: it starts at the first dense scan, else never."""
    from datagraph_cli.build.odometry import NUMPY_DESKEW_FROM
    from datagraph_cli.build.pipeline import build_datagraph
    from datagraph_cli.io import logs
    from datagraph_cli.sim.simulate import simulate_log

    started: list[int] = []
    prefetch = logs.prefetch

    def spy(source, depth):
        started.append(depth)
        return prefetch(source, depth)

    monkeypatch.setattr(logs, "prefetch", spy)
    log = tmp_path / "s.mcap"
    simulate_log(log, rooms=6, seed=3, columns=columns, max_scans=12)
    with logs.open_log(log) as reader:
        points = len(next(reader.scans()).points)
    assert (points >= NUMPY_DESKEW_FROM) == dense
    res = build_datagraph(log, tmp_path / "s.datagraph")
    assert res.scans_registered == 12
    assert started == ([2] if dense else [])
