"""What a `datagraph` process starts with, before any command runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = (
    "import datagraph_cli.cli.app, json, numpy, threadpoolctl; "
    "print(json.dumps([i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas']))"
)


def _blas_threads(**env: str) -> list[int]:
    base = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env={**base, **env}, capture_output=True, text=True, check=True, timeout=60
    )
    return json.loads(out.stdout)


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="OpenBLAS starts one thread on one core anyway")
def test_blas_starts_with_one_thread_and_a_users_setting_is_kept():
    """Builds and queries hold BLAS to one thread (blas.single_thread): the process starts that way
    instead of OpenBLAS starting a thread per core at numpy's import."""
    assert _blas_threads() == [1]
    assert _blas_threads(OPENBLAS_NUM_THREADS="2") == [2]
