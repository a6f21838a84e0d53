"""The build's configuration as a file: ``datagraph build --config FILE`` and ``--print-config``.

The printed configuration is a config file (loaded back, it is the same configuration); options given
beside ``--config`` override the file's values, options left at their default do not; a bad file (not
YAML, an unknown key, a wrong type, a value out of range) is one line naming the file and the key, exit 2.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from datagraph_cli.build.config_file import config_yaml, load_build_config, merged, read_config_file
from datagraph_cli.build.pipeline import BuildConfig
from datagraph_cli.errors import InputError

CLI = [sys.executable, "-m", "datagraph_cli"]


def _run(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=300)


def _config(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "build.yaml"
    path.write_text(text)
    return path


def test_the_printed_configuration_loads_back_as_the_same_configuration(tmp_path):
    r = _run("build", "--print-config")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert BuildConfig.model_validate(yaml.safe_load(r.stdout)) == BuildConfig()
    path = _config(tmp_path, r.stdout)
    assert _run("build", "--config", path, "--print-config").stdout == r.stdout
    # every key, each said what it means
    assert "  voxel_size: 0.3  # KISS-ICP map voxel size (m); cost grows ~1/voxel^2" in r.stdout.splitlines()


def test_a_whole_configuration_round_trips_through_its_yaml(tmp_path):
    config = BuildConfig.model_validate(
        {
            "topic": "/ouster/points",
            "overlap": True,
            "odometry": {"voxel_size": 1e-5, "deskew": False, "max_threads": 2},
            "segment": {"proximity_radius": 4.5, "max_points_per_node": 2000},
            "loop_closure": {"enabled": False, "gate_fraction": 0.0},
        }
    )
    assert load_build_config(_config(tmp_path, config_yaml(config))) == config


def test_options_given_override_the_file_and_defaults_do_not(tmp_path):
    path = _config(tmp_path, "odometry:\n  voxel_size: 0.5\n  max_range: 50\nloop_closure:\n  enabled: false\n")
    r = _run("build", "--config", path, "--max-range", "30", "--print-config")  # 30 is also the default
    printed = yaml.safe_load(r.stdout)
    assert printed["odometry"]["voxel_size"] == 0.5  # the file's, though --voxel-size defaults to 0.3
    assert printed["odometry"]["max_range"] == 30.0  # the option given, though it equals the default
    assert printed["loop_closure"]["enabled"] is False
    r = _run("build", "--config", path, "--no-deskew", "--node-spacing", "2", "--print-config")
    printed = yaml.safe_load(r.stdout)
    assert printed["odometry"]["deskew"] is False and printed["segment"]["node_spacing"] == 2.0
    assert printed["odometry"]["voxel_size"] == 0.5


def test_merged_keeps_the_other_keys_of_a_section():
    base = {"odometry": {"voxel_size": 0.5, "max_range": 50}, "topic": "/a"}
    assert merged(base, {"odometry": {"max_range": 30}}) == {
        "odometry": {"voxel_size": 0.5, "max_range": 30},
        "topic": "/a",
    }
    assert base["odometry"]["max_range"] == 50  # unchanged


@pytest.mark.parametrize(
    "text, problem",
    [
        ("odometry:\n  voxel: 0.5\n", "unknown key odometry.voxel; known keys there: voxel_size, max_range,"),
        (
            "wheels: 4\n",
            "unknown key wheels; known keys there: topic, odometry, segment, loop_closure, camera, overlap",
        ),
        ("odometry:\n  voxel_size: -1\n", "odometry.voxel_size: Input should be greater than 0 (got -1)"),
        ("odometry:\n  voxel_size: .inf\n", "odometry.voxel_size: Input should be a finite number (got inf)"),
        ("segment:\n  max_points_per_node: 10\n", "segment.max_points_per_node: Input should be greater than or"),
        ("odometry:\n  voxel_size: abc\n", "odometry.voxel_size: Input should be a valid number"),
        ("loop_closure:\n  enabled: maybe\n", "loop_closure.enabled: Input should be a valid boolean"),
        ("odometry: 3\n", "odometry: should be a section (its keys indented below it), got 3"),
        ("- odometry\n", "the top level should be a mapping of keys (topic, odometry, segment, loop_closure"),
        ("odometry: [\n", "is not YAML: expected the node content, but found '<stream end>' (line 2, column 1)"),
        ("a: b: c\n", "is not YAML: mapping values are not allowed here (line 1, column 5)"),
        ("odometry: " + "[" * 5000 + "\n", "is not YAML: nested too deeply"),  # was RecursionError, exit 1
    ],
)
def test_a_bad_config_file_is_one_line_naming_the_key(tmp_path, text, problem):
    path = _config(tmp_path, text)
    with pytest.raises(InputError) as err:
        read_config_file(path)
    assert problem in str(err.value) and str(path) in str(err.value)
    out = tmp_path / "out"
    r = _run("build", tmp_path / "none.mcap", "-o", out, "--config", path)
    assert (r.returncode, r.stdout) == (2, "") and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith(f"error: config file {path}") and problem in r.stderr
    assert not out.exists()


def test_a_missing_config_file_and_a_bad_option_beside_a_good_file(tmp_path):
    r = _run("build", tmp_path / "none.mcap", "--config", tmp_path / "none.yaml")
    assert (r.returncode, r.stderr) == (
        2,
        f"error: cannot read the config file {tmp_path / 'none.yaml'}: No such file or directory\n",
    )
    path = _config(tmp_path, "odometry:\n  voxel_size: 0.5\n")
    r = _run("build", tmp_path / "none.mcap", "--config", path, "--local-map-length", "0")
    assert (r.returncode, r.stderr) == (
        2,
        "error: bad build option: --local-map-length: Input should be greater than 0\n",
    )


def test_an_empty_config_file_is_every_default(tmp_path):
    assert load_build_config(_config(tmp_path, "")) == BuildConfig()
    assert load_build_config(_config(tmp_path, "# nothing set\n")) == BuildConfig()


def test_build_without_a_log_says_so(tmp_path):
    r = _run("build")
    assert (r.returncode, r.stdout) == (2, "") and r.stderr.startswith("error: no LOG to build"), r.stderr


@pytest.mark.slow  # a KISS-ICP build
def test_a_build_uses_its_config_file(tmp_path):
    """The store records the file's settings, with the option given beside it in place of the file's."""
    from datagraph_cli.sim.simulate import simulate_log

    log = simulate_log(tmp_path / "s.mcap", rooms=6, seed=3, max_scans=20).log_path
    path = _config(
        tmp_path,
        "odometry:\n  voxel_size: 0.5\n  max_range: 20\nsegment:\n  node_spacing: 2.5\n"
        "loop_closure:\n  enabled: false\n",
    )
    out = tmp_path / "s.datagraph"
    r = _run("build", log, "-o", out, "-q", "--config", path, "--max-range", "25")
    assert r.returncode == 0, r.stderr
    graph = json.loads((out / "graph.json").read_text())["graph"]
    assert graph["kiss_icp"]["mapping"]["voxel_size"] == 0.5
    assert graph["kiss_icp"]["data"]["max_range"] == 25.0
    assert graph["segmentation"]["node_spacing"] == 2.5
    assert graph["loop_closure"] == {"enabled": False}
