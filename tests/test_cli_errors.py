"""Library errors in library words, printed by the CLI in its own: `max_nodes` becomes --max-nodes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import click
import pytest
import typer
from pydantic import ValidationError

from datagraph_cli.build.pipeline import BuildConfig
from datagraph_cli.cli.app import app
from datagraph_cli.cli.options import FLAGS, in_cli_words, validation_message
from datagraph_cli.errors import InputError, LMMError

CLI = [sys.executable, "-m", "datagraph_cli"]
SAMPLE_LOG = Path(__file__).resolve().parent.parent / "sample_logs" / "building.mcap"


def error_line(*args: object) -> str:
    """The command's stderr, which must be one error line with exit code 2."""
    r = subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=300)
    assert (r.returncode, r.stdout) == (2, ""), r.stderr
    assert r.stderr.count("\n") == 1, r.stderr
    return r.stderr.rstrip("\n")


def test_every_library_parameter_maps_to_an_option_the_cli_has():
    def options(command: click.Command) -> set[str]:
        found = {o for p in command.params for o in p.opts}
        for sub in getattr(command, "commands", {}).values():
            found |= options(sub)
        return found

    assert set(FLAGS.values()) <= options(typer.main.get_command(app))


def test_named_parameters_become_options_and_others_stay():
    err = InputError("`max_nodes` must be at least 1, got 0; see `ollama list`", param="max_nodes")
    assert in_cli_words(err) == "--max-nodes must be at least 1, got 0; see `ollama list`"
    assert str(err) == "`max_nodes` must be at least 1, got 0; see `ollama list`"  # the library's words
    lmm = LMMError("timed out: raise `timeout`, lower `image_size` or `concurrency`")
    assert in_cli_words(lmm) == "timed out: raise --lmm-timeout, lower --lmm-image-size or --concurrency"


def test_the_option_at_fault_goes_in_front_when_the_message_does_not_name_it():
    assert in_cli_words(InputError("nodes 0 and 5 are not neighbours", param="path")) == (
        "--path: nodes 0 and 5 are not neighbours"
    )
    assert in_cli_words(InputError("node 9 does not exist", param="target")) == "--to: node 9 does not exist"
    # A parameter no option sets (library use only) is left as the library says it.
    assert in_cli_words(InputError("`lookahead` must be at least 4", param="lookahead")) == (
        "`lookahead` must be at least 4"
    )
    assert in_cli_words(InputError("the question is empty")) == "the question is empty"


def test_a_config_validation_error_names_the_option_not_the_field():
    with pytest.raises(ValidationError) as err:
        BuildConfig.model_validate({"odometry": {"voxel_size": 0}})
    assert validation_message(err.value) == "--voxel-size: Input should be greater than 0"


def test_config_keys_map_to_options_by_section_not_by_bare_field_name():
    """``loop_closure.enabled`` is --no-loop-closure; a field of the same name elsewhere is not, and a
    key no option sets is named as the config file spells it."""
    assert FLAGS["loop_closure.enabled"] == "--no-loop-closure" and "enabled" not in FLAGS
    assert FLAGS["odometry.voxel_size"] == "--voxel-size" and "voxel_size" not in FLAGS
    with pytest.raises(ValidationError) as err:
        BuildConfig.model_validate({"segment": {"grid_cell": 0}})
    assert validation_message(err.value) == "segment.grid_cell: Input should be greater than 0"


def test_build_option_out_of_range(tmp_path):
    # Checked before the log is opened.
    assert error_line("build", tmp_path / "none.mcap", "--voxel-size", "0") == (
        "error: bad build option: --voxel-size: Input should be greater than 0"
    )
    assert error_line("build", tmp_path / "none.mcap", "--snapshot-radius", "-1") == (
        "error: bad build option: --snapshot-radius: Input should be greater than 0"
    )


@pytest.mark.parametrize(
    "args, line",
    [
        (["--node", "0", "--max-nodes", "0"], "error: --max-nodes must be at least 1, got 0"),
        (["--node", "0", "--order", "bfs"], "error: --order 'bfs' is not known; use 'hops' or 'metric'"),
        (["--node", "0", "--radius", "-1"], "error: --radius must be a finite number of metres >= 0, got -1.0"),
        (
            ["--node", "0", "--near", "1,2"],
            "error: give exactly one of --node (an id) or --near (x, y[, z]) as the starting place",
        ),
        (
            ["--node", "99"],
            "error: --node: node 99 does not exist; the graph has 8 nodes with ids 0-7 (nearest ids: 7, 6, 5)",
        ),
        (["--node", "0", "--concurrency", "0"], "error: --concurrency must be at least 1, got 0"),
        (
            ["--node", "0", "--lmm-url", "http://127.0.0.1:9/v1", "--model", "m", "--lmm-image-size", "8"],
            "error: --lmm-image-size must be 16..4096 px, got 8",
        ),
        (
            ["--node", "0", "--lmm-url", "http://127.0.0.1:9/v1", "--model", "m", "--lmm-timeout", "0"],
            "error: --lmm-timeout must be > 0 seconds, got 0.0",
        ),
    ],
)
def test_query_near_errors_name_the_options(sample_store_copy, args, line):
    assert error_line("query-near", sample_store_copy, "q?", *args, "--no-cache") == line


@pytest.mark.parametrize(
    "args, line",
    [
        (
            ["--path", "0,5"],
            "error: --path: nodes 0 and 5 (steps 0-1) are not neighbours; neighbours of 0: 1; "
            "fix the path or give only its ends to route between them",
        ),
        (
            ["--path", "0,1", "--from", "0"],
            "error: --path lists the route itself: do not combine it with --from, --to or --routes",
        ),
        (
            ["--from", "0", "--to", "99"],
            "error: --to: node 99 does not exist; the graph has 8 nodes with ids 0-7 (nearest ids: 7, 6, 5)",
        ),
        (["--from", "0"], "error: give the route as --path (node ids, e.g. 3, 4, 9) or as --from and --to"),
    ],
)
def test_query_path_errors_name_the_options(sample_store_copy, args, line):
    assert error_line("query-path", sample_store_copy, "q?", *args, "--no-cache") == line


def test_store_errors_name_the_options(sample_store_copy):
    assert error_line("build", SAMPLE_LOG, "-o", sample_store_copy, "-q") == (
        f"error: {sample_store_copy} already holds a datagraph store; pass --force to replace it or choose another -o"
    )
    assert error_line("prepare", sample_store_copy, "--lmm-image-size", "8") == (
        "error: --lmm-image-size must be 16..4096 px, got 8"
    )
