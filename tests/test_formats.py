"""The file formats as typed models (``datagraph_cli.formats``): one model per format, shared by its
writer and its reader; what a corrupt part of a file gives (one line, not a crash); the JSON Schema
files kept current; old files still load."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from datagraph_cli.build.loop_closure import LoopClosureConfig
from datagraph_cli.build.odometry import OdometryConfig
from datagraph_cli.build.places import SegmentConfig
from datagraph_cli.errors import StoreError
from datagraph_cli.formats import schemas
from datagraph_cli.formats.graph import (
    FORMAT_VERSION,
    GraphFile,
    KissIcpRecord,
    LoopClosureSettings,
    SegmentationRecord,
    StoreInfo,
)
from datagraph_cli.formats.scene import SceneFile
from datagraph_cli.graph.store import load_store
from datagraph_cli.io.ply import write_ply

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "datagraph_cli"]


def _store(tmp_path: Path, **provenance) -> Path:
    root = tmp_path / "s.datagraph"
    (root / "nodes").mkdir(parents=True)
    write_ply(root / "nodes" / "0.ply", np.eye(3))
    node = {"id": 0, "position": [0, 0, 0], "orientation": [0, 0, 0, 1], "time_range": [0, 1]}
    node |= {"scans": 1, "points": 3, "ply": "nodes/0.ply"}
    graph = {"format_version": FORMAT_VERSION, **provenance}
    (root / "graph.json").write_text(json.dumps({"graph": graph, "nodes": [node], "edges": []}))
    return root


def _info(store: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, "info", str(store), *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    ("provenance", "where"),
    [
        ({"loop_closure": {"enabled": True, "largest_correction_m": "big"}}, "graph.loop_closure.largest_correction_m"),
        ({"odometry_health": {"degraded": True, "spans": [{"from_start_s": 3}]}}, "graph.odometry_health.spans.0"),
        ({"odometry_health": {"degraded": True, "spans": "0-5"}}, "graph.odometry_health.spans"),
        ({"scans": {"read": "371"}}, "graph.scans.read"),
        ({"path_length_m": True}, "graph.path_length_m"),
        ({"segmentation": {"node_spacing": "3"}}, "graph.segmentation.node_spacing"),
    ],
)
def test_a_corrupt_provenance_part_is_a_one_line_load_error(tmp_path, provenance, where):
    # Before: `info` crashed on these (a string formatted as a number, spans that are not spans).
    store = _store(tmp_path, **provenance)
    with pytest.raises(StoreError, match=rf"fails the store schema at {where}"):
        load_store(store)
    r = _info(store)
    assert r.returncode == 2 and r.stdout == "", r.stderr
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: ") and where in r.stderr, r.stderr


@pytest.mark.parametrize("constant", ["NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize(
    ("part", "where"),
    [
        ('"loop_closure": {"enabled": true, "largest_correction_m": X}', "graph.loop_closure.largest_correction_m"),
        (
            '"odometry_health": {"spans": [{"time": [0, X], "from_start_s": [0, 1]}]}',
            "graph.odometry_health.spans.0.time.1",
        ),
        ('"duration_s": X', "graph.duration_s"),
    ],
)
def test_nan_and_infinity_in_a_provenance_part_are_refused_at_load(tmp_path, constant, part, where):
    # Before, the untyped parts (loop_closure, odometry_health, scans) took them as they came.
    store = _store(tmp_path)
    text = (store / "graph.json").read_text()
    (store / "graph.json").write_text(
        text.replace('"format_version": 1', f'"format_version": 1, {part.replace("X", constant)}')
    )
    with pytest.raises(StoreError, match=f"fails the store schema at {where}: Input should be a finite number"):
        load_store(store)


def test_an_old_store_without_the_later_parts_loads_and_prints(tmp_path):
    # A store from before loop closure, odometry health and the typed parts: only what it has.
    store = _store(tmp_path, loop_closure={}, scans={"read": 5, "registered": 4, "skipped_too_few_points": 1})
    info = load_store(store).info()
    assert isinstance(info, StoreInfo) and info.loop_closure is None and info.odometry_health is None
    d = info.to_json()
    assert d["scans"] == {"read": 5, "registered": 4, "skipped_too_few_points": 1}  # as stored, no defaults
    assert d["log"] == {"path": None, "name": None, "sha256": None} and d["loop_closure"] is None
    r = _info(store)
    assert r.returncode == 0, r.stderr
    assert "5 read, 4 registered, skipped: 1 too_few_points" in r.stdout
    assert "not recorded (store built before loop closure)" in r.stdout


def test_a_field_a_newer_version_adds_is_kept(tmp_path):
    store = _store(tmp_path, loop_closure={"enabled": True, "accepted": 2, "fallback": {"used": True}})
    st = load_store(store)
    assert st.provenance.loop_closure is not None
    assert st.provenance.loop_closure.model_extra == {"fallback": {"used": True}}
    assert st.provenance.undeclared() == ["loop_closure.fallback"]
    assert json.loads(_info(store, "--json").stdout)["loop_closure"] == {"enabled": True, "accepted": 2}


def test_the_records_cover_the_settings_they_record():
    # segmentation and loop_closure.settings hold the build's config: a setting added there is a field here.
    assert set(SegmentConfig.model_fields) <= set(SegmentationRecord.model_fields)
    assert set(LoopClosureConfig.model_fields) - {"enabled"} <= set(LoopClosureSettings.model_fields)
    kiss = KissIcpRecord.model_validate(OdometryConfig().kiss_settings())
    assert kiss.undeclared() == []


def test_the_sample_scene_matches_its_model():
    scene = SceneFile.model_validate(json.loads((ROOT / "sample_logs" / "building_scene.json").read_text()))
    assert scene.undeclared() == [] and scene.objects


@pytest.mark.parametrize("name", list(schemas.SCHEMAS))
def test_the_json_schema_files_are_current(name):
    # Regenerate with: python -m datagraph_cli.formats.schemas docs/schemas
    path = ROOT / "docs" / "schemas" / f"{name}.schema.json"
    assert path.is_file(), f"{path} is missing: run python -m datagraph_cli.formats.schemas docs/schemas"
    assert path.read_text() == schemas.schema_text(name), f"{path} is stale: regenerate it"


def test_a_built_store_declares_every_field_it_writes(sample_store):
    # The writer's output is the model's: nothing in a fresh graph.json is outside the schema, and it
    # reads back to the same JSON.
    raw = json.loads((sample_store / "graph.json").read_text())
    graph = GraphFile.model_validate(raw)
    assert graph.undeclared() == []
    assert graph.to_json() == raw
