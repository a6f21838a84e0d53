"""The KISS-ICP adapter (build/kiss.py): the private binding names it drives exist in the installed
kiss-icp, and a kiss-icp without one is refused with one line naming the supported versions."""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from datagraph_cli.build import kiss
from datagraph_cli.errors import DatagraphError

ROOT = Path(__file__).resolve().parent.parent


def test_the_installed_kiss_icp_has_every_binding_name_the_adapter_drives():
    """Fails on a kiss-icp release that renamed or dropped a private name: the message names it and
    the supported versions (then fix build/kiss.py, or pin kiss-icp)."""
    from kiss_icp.pybind import kiss_icp_pybind

    kiss.check_binding(kiss_icp_pybind)
    assert kiss.binding() is kiss_icp_pybind


def test_the_supported_range_is_the_one_pyproject_pins():
    assert f'"kiss-icp{kiss.SUPPORTED}"' in (ROOT / "pyproject.toml").read_text()


def _without(name: str, method: str | None = None):
    """The installed binding with one name (or one method of a class) missing, as a later release might."""
    from kiss_icp.pybind import kiss_icp_pybind

    fake = types.SimpleNamespace(**{n: getattr(kiss_icp_pybind, n) for n in kiss.BINDING_NAMES})
    if method is None:
        delattr(fake, name)
    else:
        cls = getattr(kiss_icp_pybind, name)
        setattr(fake, name, types.SimpleNamespace(**{m: getattr(cls, m) for m in dir(cls) if m != method}))
    return fake


@pytest.mark.parametrize(
    "name, method, missing",
    [
        ("_Registration", None, "_Registration"),
        ("_VoxelHashMap", "_update", "_VoxelHashMap._update"),
        ("_AdaptiveThreshold", "_compute_threshold", "_AdaptiveThreshold._compute_threshold"),
    ],
)
def test_a_kiss_icp_without_a_binding_name_is_refused_naming_the_supported_versions(name, method, missing):
    with pytest.raises(kiss.KissICPVersionError) as err:
        kiss.check_binding(_without(name, method))
    message = str(err.value)
    assert f"`{missing}`" in message
    assert f"kiss-icp{kiss.SUPPORTED}" in message and kiss.installed_version() in message
    assert "\n" not in message
    assert isinstance(err.value, DatagraphError)


def test_an_incompatible_kiss_icp_stops_the_build_with_one_line(tmp_path):
    """The CLI, with the binding's ``_Registration`` gone (as in a release that renamed it): exit 1,
    one error line naming the missing name and the supported range, no traceback, no store."""
    sample = ROOT / "sample_logs" / "building.mcap"
    code = (
        "import sys; from kiss_icp.pybind import kiss_icp_pybind as k; del k._Registration; "
        "from datagraph_cli.cli.app import main; sys.argv = ['datagraph', 'build', '-q', sys.argv[1], '-o', "
        "sys.argv[2]]; main()"
    )
    out = tmp_path / "s.datagraph"
    p = subprocess.run([sys.executable, "-c", code, str(sample), str(out)], capture_output=True, text=True)
    assert p.returncode == 1, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: kiss-icp "), p.stderr
    assert "`_Registration`" in lines[0] and kiss.SUPPORTED in lines[0]
    assert not out.exists()


def test_voxel_downsample_is_kiss_icps_and_keeps_an_empty_cloud():
    from kiss_icp.voxelization import voxel_down_sample

    pts = np.random.default_rng(2).uniform(-3, 3, size=(5000, 3))
    assert np.array_equal(kiss.voxel_downsample(pts, 0.5), voxel_down_sample(pts, 0.5))
    assert kiss.voxel_downsample(pts.astype(np.float32), 0.5).dtype == np.float64
    assert kiss.voxel_downsample(np.zeros((0, 3)), 0.5).shape == (0, 3)


def test_aligner_recovers_a_known_shift_onto_a_point_map():
    """Loop closure's verification step on its own: a cloud shifted by 0.3 m is put back onto itself."""
    rng = np.random.default_rng(5)
    walls = np.concatenate(
        [
            np.column_stack([rng.uniform(0, 8, 4000), np.zeros(4000), rng.uniform(0, 2, 4000)]),
            np.column_stack([np.zeros(4000), rng.uniform(0, 6, 4000), rng.uniform(0, 2, 4000)]),
            np.column_stack([rng.uniform(0, 8, 4000), rng.uniform(0, 6, 4000), np.zeros(4000)]),
        ]
    )
    target = kiss.PointMap(walls, voxel=0.4, max_points_per_voxel=10)
    shifted = walls + [0.3, -0.2, 0.0]
    T = kiss.Aligner(100, 1e-6, 1).align(shifted, 0.2, target, np.eye(4), max_distance=1.0, kernel=0.3)
    assert np.abs(T[:3, 3] - [-0.3, 0.2, 0.0]).max() < 0.05
