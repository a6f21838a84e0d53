"""The simulator's layouts: ``offices`` is the sample log's building unchanged; ``mixed`` (the eval
testbed) has every room kind, objects where places meet, and a drive that touches nothing."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from datagraph_cli import simulate_log
from datagraph_cli.errors import InputError
from datagraph_cli.io.logs import log_fingerprint
from datagraph_cli.sim.building import CORRIDOR_HALF, ROOM_KINDS, build_scene
from datagraph_cli.sim.drive import drive_path, plan_route

SAMPLE_SCENE = Path(__file__).resolve().parent.parent / "sample_logs" / "building_scene.json"


def test_the_offices_layout_is_the_sample_logs_building():
    scene, _ = build_scene(8, np.random.default_rng([7, 1]))
    sample = json.loads(SAMPLE_SCENE.read_text())
    got = [(o.label, o.room, [round(float(v), 4) for v in o.center]) for o in scene.objects]
    assert got == [(o["label"], o["room"], o["world_center"]) for o in sample["objects"]]
    assert [r["world_min"] for r in scene.rooms] == [r["world_min"] for r in sample["rooms"]]


@pytest.mark.parametrize("rooms, seed", [(8, 1), (30, 7)])
def test_the_robot_never_drives_into_anything_in_a_mixed_building(rooms, seed):
    scene, plan = build_scene(rooms, np.random.default_rng([seed, 1]), layout="mixed")
    drive = drive_path(plan_route(plan, 1))
    xy = np.stack([drive.x, drive.y], axis=1)[::10]
    low = scene.bmin[:, 2] < 1.0
    lo, hi = scene.bmin[low, :2] - 0.2, scene.bmax[low, :2] + 0.2
    assert not np.all((xy[:, None] > lo[None]) & (xy[:, None] < hi[None]), axis=2).any()
    c = scene.cyl
    assert (np.hypot(xy[:, None, 0] - c[None, :, 0], xy[:, None, 1] - c[None, :, 1]) > c[None, :, 2] + 0.2).all()
    for room in plan.visited:  # every room it should enter, it enters at least 1.5 m past the door
        r = scene.rooms[room]
        inside = (xy[:, 0] > r["world_min"][0]) & (xy[:, 0] < r["world_max"][0])
        inside &= (xy[:, 1] > r["world_min"][1] + 1.5) & (xy[:, 1] < r["world_max"][1] - 1.5)
        assert inside.any(), r["name"]


def test_a_mixed_building_has_every_kind_and_objects_where_places_meet():
    scene, plan = build_scene(30, np.random.default_rng([7, 1]), layout="mixed")
    kinds = Counter(r["kind"] for r in scene.rooms)
    assert set(kinds) == set(ROOM_KINDS)
    for kind in ("ward", "storage", "junction"):  # each kind seen from inside and from the corridor only
        assert any(r["visited"] for r in scene.rooms if r["kind"] == kind), kind
    halls = [r for r in scene.rooms if r["kind"] == "hall"]
    assert halls and all(Counter(r["space"] for r in halls)[r["space"]] == 2 for r in halls)  # two halves, one space
    labels = Counter(o.label for o in scene.objects)
    for label in ("person_lying", "person_standing", "gas_cylinder", "barrel", "crate", "bed"):
        assert labels[label] >= 2, label
    junctions = {r["index"] for r in scene.rooms if r["kind"] == "junction"}
    assert all(o.room in junctions for o in scene.objects if o.label == "blockage")
    # in the corridor's part of the building, against its walls or in door openings: seen from two places
    corridor = [o for o in scene.objects if o.room is None and o.label in ("barrel", "gas_cylinder", "crate")]
    assert corridor and all(abs(o.center[1]) > CORRIDOR_HALF - 0.35 for o in corridor)


def test_a_bad_layout_is_refused_by_name(tmp_path):
    with pytest.raises(InputError, match="`layout` must be one of offices, mixed, ward, got 'round'") as err:
        build_scene(8, np.random.default_rng(1), layout="round")
    assert err.value.param == "layout"
    cmd = [sys.executable, "-m", "datagraph_cli", "simulate", str(tmp_path / "x.mcap"), "--layout", "round"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stdout == "" and list(tmp_path.iterdir()) == []
    assert proc.stderr == "error: --layout must be one of offices, mixed, ward, got 'round'\n"


def test_the_scene_names_its_log_its_ground_truth_and_the_room_kinds(tmp_path):
    res = simulate_log(tmp_path / "m.mcap", rooms=8, seed=1, columns=40, max_scans=6, layout="mixed")
    doc = json.loads(res.scene_path.read_text())
    assert doc["log_sha256"] == log_fingerprint(res.log_path) and doc["gt"] == "m_gt.tum"
    assert doc["parameters"]["layout"] == "mixed"
    assert {r["kind"] for r in doc["rooms"]} <= set(ROOM_KINDS) and all("space" in r for r in doc["rooms"])
