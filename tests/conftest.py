"""Fixtures shared by the whole suite.

The sample store is built once per session with real KISS-ICP from the bundled sample log and is
read-only: a test that changes a store copies it first (``sample_store_copy``).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SAMPLE_LOG = ROOT / "sample_logs" / "building.mcap"
# The real recordings (an Ouster OS1 ROS 1-profile MCAP and KITTI HDL-64E frames) live beside the
# project in the workplace; DATAGRAPH_REAL_DATA points anywhere else.
SHARED_REAL = Path(os.environ.get("DATAGRAPH_REAL_DATA", ROOT.parent / "shared" / "data" / "real"))


@pytest.fixture(scope="session")
def shared_real() -> Path:
    if not SHARED_REAL.is_dir():
        pytest.skip(
            f"real sensor recordings not found at {SHARED_REAL}: set DATAGRAPH_REAL_DATA to the folder "
            "holding kitti00/ and ouster_os1_ros1mcap/ (see tests/README.md)"
        )
    return SHARED_REAL


@pytest.fixture(scope="session")
def sample_build(tmp_path_factory):
    """(BuildResult, store path) of the sample log, built once for the session. Do not modify the store."""
    from datagraph_cli import build_datagraph

    out = tmp_path_factory.mktemp("sample") / "building.datagraph"
    return build_datagraph(SAMPLE_LOG, out), out


@pytest.fixture(scope="session")
def sample_store(sample_build) -> Path:
    """The sample store's path (read-only)."""
    return sample_build[1]


@pytest.fixture
def sample_store_copy(sample_store, tmp_path) -> Path:
    """A private copy of the sample store, without its answer cache."""
    dst = tmp_path / "building.datagraph"
    shutil.copytree(sample_store, dst, ignore=shutil.ignore_patterns("cache.sqlite*"))
    return dst


@pytest.fixture(scope="session")
def sample_answers(sample_store, tmp_path_factory) -> tuple[Path, dict[str, Path]]:
    """A copy of the sample store and three real answers files (``--json``) of the builtin analyst on
    it: ``all`` (query-all), ``path`` (query-path, two routes) and ``near`` (query-near, stopped at the
    first yes). Read-only, like the sample store."""
    import subprocess
    import sys

    work = tmp_path_factory.mktemp("answers")
    store = work / "building.datagraph"
    shutil.copytree(sample_store, store, ignore=shutil.ignore_patterns("cache.sqlite*"))
    files = {
        "all": ("query-all", "how many gas cylinders?", "--json"),
        "path": ("query-path", "any gas cylinders?", "--from", "0", "--to", "7", "--routes", "2", "--json"),
        # node 4 counts the sample's person
        "near": ("query-near", "how many people lying on the floor?", "--node", "4", "--stop-on-found", "--json"),
    }
    out = {}
    for name, (command, *rest) in files.items():
        cmd = [sys.executable, "-m", "datagraph_cli", command, str(store), *rest]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        out[name] = work / f"{name}.jsonl"
        out[name].write_text(r.stdout)
    return store, out


# The fast subset (`pytest -m "not slow"`) leaves out what builds a store with KISS-ICP or drives
# many whole CLI builds: every test that takes one of these fixtures, the modules below (they build
# logs and stores of their own through the CLI), and tests marked slow where they stand.
SLOW_FIXTURES = frozenset(
    {
        "sample_build",
        "sample_store",
        "sample_store_copy",
        "hall_store",
        "small_store",
        "store_copy",
        "small_copy",
        "four_laps",
    }
)
SLOW_MODULES = frozenset(
    {
        "test_build_real.py",
        "test_bad_logs.py",
        "test_bad_scans.py",
        "test_corrupt_chunks.py",
        "test_fuzz_cases.py",
        "test_hostile_stores.py",
        "test_interrupt.py",
        "test_option_ranges.py",
        "test_places_revisit.py",
        "test_sample_log.py",
        "test_truncated.py",
    }
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SLOW_FIXTURES.intersection(getattr(item, "fixturenames", ())) or item.path.name in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
