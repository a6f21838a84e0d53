"""Fixtures of the robustness corpus: real stores built once per session (helpers in robust_helpers.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from robust_helpers import (
    BUILD_OPTS,
    TOPIC,
    drive,
    run_cli,
    write_ros2_mcap,
)  # noqa: F401


@pytest.fixture(scope="session")
def hall_scans() -> list:
    return drive(40)


@pytest.fixture(scope="session")
def hall_log(tmp_path_factory, hall_scans) -> Path:
    return write_ros2_mcap(tmp_path_factory.mktemp("logs") / "hall.mcap", TOPIC, hall_scans)


@pytest.fixture(scope="session")
def hall_store(tmp_path_factory, hall_log) -> Path:
    """A real store built by the CLI from the hall drive (read-only: copy it to mutate)."""
    out = tmp_path_factory.mktemp("stores") / "hall.datagraph"
    proc = run_cli("build", hall_log, "-o", out, *BUILD_OPTS)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="session")
def small_store(tmp_path_factory, hall_log) -> Path:
    """The same drive cut into 4 nodes (the LMM fault tests ask every node twice)."""
    out = tmp_path_factory.mktemp("stores") / "small.datagraph"
    opts = [o if o != "2.5" else "3.5" for o in BUILD_OPTS]
    proc = run_cli("build", hall_log, "-o", out, *opts)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture
def small_copy(tmp_path, small_store) -> Path:
    dst = tmp_path / "small.datagraph"
    shutil.copytree(small_store, dst)
    return dst


@pytest.fixture
def store_copy(tmp_path, hall_store) -> Path:
    dst = tmp_path / "copy.datagraph"
    shutil.copytree(hall_store, dst, ignore=shutil.ignore_patterns("cache.sqlite*"))
    return dst
