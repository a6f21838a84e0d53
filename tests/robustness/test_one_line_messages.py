"""Messages stay ONE line when stderr is not a terminal and no COLUMNS is set (rich's default: 80).

Long messages (a long path, a cut log's warning, an LMM error with its note) must not be wrapped
into several lines: scripts grep for ``error:`` / ``warning:`` lines.
"""

from __future__ import annotations

from fake_lmm import closed_port
from logwriters import write_ros2_mcap
from robust_helpers import BUILD_OPTS, TOPIC, assert_error, run_cli


def test_long_error_line_is_not_wrapped(tmp_path):
    log = tmp_path / ("a-rather-long-directory-name-for-a-log" * 2) / "missing.mcap"
    proc = run_cli("build", log, "-q", width=None)
    assert_error(proc, 2, "missing.mcap", "expected a ROS 2/ROS 1 .mcap")
    assert len(proc.stderr.strip().splitlines()) == 1


def test_build_warning_is_one_line(tmp_path, hall_scans):
    full = write_ros2_mcap(tmp_path / "full.mcap", TOPIC, hall_scans[:12], chunk_size=600_000)
    data = full.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * 0.6)])
    proc = run_cli("build", tmp_path / "cut.mcap", "-o", tmp_path / "s.datagraph", *BUILD_OPTS, width=None)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines and all(ln.startswith("warning:") for ln in lines), lines


def test_lmm_error_is_one_line(small_copy):
    proc = run_cli(
        "query-near",
        small_copy,
        "q?",
        "--node",
        "0",
        "--json",
        "--lmm",
        "openai",
        "--lmm-url",
        f"http://127.0.0.1:{closed_port()}/v1",
        "--model",
        "m",
        "--concurrency",
        "1",
        width=None,
    )
    assert proc.returncode == 3
    lines = proc.stderr.strip().splitlines()
    assert lines[0].startswith("error:") and "connection refused" in lines[0]
    assert lines[1].startswith("query-near:"), lines
