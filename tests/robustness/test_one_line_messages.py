"""Messages stay ONE line when stderr is not a terminal and no COLUMNS is set (rich's default: 80).

Long messages (a long path, a cut log's warning, an LMM error with its note) must not be wrapped
into several lines: scripts grep for ``error:`` / ``warning:`` lines.
"""

from __future__ import annotations

import re

from fake_lmm import closed_port
from logwriters import write_ros2_mcap
from robust_helpers import BUILD_OPTS, TOPIC, run_cli


def test_long_error_line_is_not_wrapped(tmp_path):
    log = tmp_path / ("a-rather-long-directory-name-for-a-log" * 2) / "missing.mcap"
    proc = run_cli("build", log, "-q", width=None)
    assert proc.returncode == 2
    assert proc.stderr == (
        f"error: no such file or folder: {log} — expected a ROS 2/ROS 1 .mcap, a ROS 1 .bag or a ROS 2 bag folder\n"
    )


def test_build_warning_is_one_line(tmp_path, hall_scans):
    full = write_ros2_mcap(tmp_path / "full.mcap", TOPIC, hall_scans[:12], chunk_size=600_000)
    data = full.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * 0.6)])
    proc = run_cli("build", tmp_path / "cut.mcap", "-o", tmp_path / "s.datagraph", *BUILD_OPTS, width=None)
    assert proc.returncode == 0, proc.stderr
    warning = (
        r"warning: file ends inside a record \(opcode 0x[0-9a-f]{2}, \d+ bytes\) starting at byte \d+: "
        r"built from the \d+ complete scans before the cut\n"
    )
    assert re.fullmatch(warning, proc.stderr), proc.stderr


def test_lmm_error_is_one_line(small_copy):
    port = closed_port()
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
        f"http://127.0.0.1:{port}/v1",
        "--model",
        "m",
        "--concurrency",
        "1",
        width=None,
    )
    assert proc.returncode == 3
    error, summary = proc.stderr.splitlines()
    assert error == (
        f"error: connection refused by LMM server 127.0.0.1:{port}: is the server running? check the endpoint "
        "(--lmm-url) (0 answer(s) printed before the failure are kept and cached)"
    )
    assert re.fullmatch(
        r"query-near from node 0: 0/\d+ nodes asked, 0 found, 1 LMM calls, 0 cache hits, 0 node errors, "
        r"stopped: error, [\d.]+ s",
        summary,
    ), summary
