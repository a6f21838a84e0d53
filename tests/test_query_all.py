"""query-all: every node asked, detections merged in the odometry frame, each object counted once.

The merge rules on detections made here; the counts against the sample log's ground truth (its scene
file: three gas cylinders, one person lying), with the builtin analyst and with the openai backend
against the fake chat-completions server pointing at the truth by listed object id and by pixel.
"""

from __future__ import annotations

import json
import math
import os
import pty
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import networkx as nx
import pytest
from fake_lmm import FakeLMM

from datagraph_cli import Asking, load_store, make_backend, query_all
from datagraph_cli.ask.aggregate import aggregate_answers, default_mode, label_key, merge_detections
from datagraph_cli.errors import InputError
from datagraph_cli.graph.traverse import plan_all
from datagraph_cli.types import Detection

ROOT = Path(__file__).resolve().parent.parent
SCENE = json.loads((ROOT / "sample_logs" / "building_scene.json").read_text())
CYLINDERS = [o["center"] for o in SCENE["objects"] if o["label"] == "gas_cylinder"]
PERSONS = [o["center"] for o in SCENE["objects"] if o["label"] == "person_lying"]
CLI = [sys.executable, "-m", "datagraph_cli"]


def run(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=300)


def cyl(x: float, y: float, size: list[float] | None = None, conf: float | None = None) -> Detection:
    return Detection("gas cylinder", [x, y, 0.2], size, conf)


def answer(node: int, found: bool | None, *detections: Detection, error: str | None = None) -> SimpleNamespace:
    return SimpleNamespace(node=node, found=found, error=error, detections=list(detections))


def xy_dist(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


def nearest(objects, truth):
    """The object nearest the true position, and its distance (the cylinders stand 0.32 m apart, so
    'listed once' is: each truth has its own nearest object, and it is within 0.5 m)."""
    return min(((xy_dist(o.position, truth), i) for i, o in enumerate(objects)))[::-1]


def assert_each_listed_once(objects, truths):
    hits = [nearest(objects, t) for t in truths]
    assert len({i for i, _ in hits}) == len(truths) == len(objects), hits
    assert all(d <= 0.5 for _, d in hits), hits


# --------------------------------------------------------------------------------------------------
# The merge rules


def test_a_row_of_cylinders_seen_from_two_nodes_is_three_objects():
    # 0.32 m apart, 0.3 x 0.24 m footprints: neighbours do not overlap; a partial view from the
    # other side (smaller, a little off) overlaps the one it shows.
    sized = [0.3, 0.24, 1.45]
    a = [(2, cyl(4.9 + 0.32 * k, 5.6, sized)) for k in range(3)]
    b = [(1, cyl(4.95 + 0.32 * k, 5.62, [0.16, 0.1, 1.2])) for k in range(3)]
    objects = merge_detections(a + b)
    assert len(objects) == 3
    assert [o.nodes for o in objects] == [[1, 2]] * 3
    assert [o.position[0] for o in objects] == pytest.approx([4.9, 5.22, 5.54])  # the fuller view's
    assert all(o.size == sized for o in objects)


def test_without_sizes_the_merge_radius_decides_and_one_node_never_merges_with_itself():
    assert len(merge_detections([(1, cyl(0, 0)), (2, cyl(0.7, 0))])) == 1
    assert len(merge_detections([(1, cyl(0, 0)), (2, cyl(0.8, 0))])) == 2
    assert len(merge_detections([(1, cyl(0, 0)), (2, cyl(0.8, 0))], merge_radius=1.0)) == 1
    assert len(merge_detections([(1, cyl(0, 0)), (1, cyl(0.3, 0))])) == 2  # a node lists each thing once
    # Each detection joins the nearest object it matches, one per node.
    objects = merge_detections([(1, cyl(0, 0)), (1, cyl(0.32, 0)), (2, cyl(0.3, 0)), (2, cyl(0.05, 0))])
    assert sorted((o.position[0], o.nodes) for o in objects) == [(0, [1, 2]), (0.32, [1, 2])]


def test_a_row_seen_in_overlapping_parts_by_pixel_stays_a_row():
    # Node 1 sees cylinders 0 and 1, node 2 cylinders 1 and 2, no sizes: node 2's cylinder 2 is
    # nearest node 1's cylinder 1 (which has node 2's already), so it is a third object, not the
    # first one 0.64 m away.
    row = [(1, cyl(0.0, 0)), (1, cyl(0.32, 0)), (2, cyl(0.33, 0)), (2, cyl(0.64, 0))]
    objects = merge_detections(row)
    assert [(o.position[0], o.nodes) for o in objects] == [(0.0, [1]), (0.32, [1, 2]), (0.64, [2])]


def test_a_nodes_detections_are_matched_together_whatever_their_order():
    # Node 24 saw only the cylinder at 0.36; node 25 lists the one at 0 first: it must not take the
    # object at 0.36 (its own 0.36 is nearer it), so it starts the object at 0.
    seen = [(24, cyl(0.36, 0)), (25, cyl(0.0, 0)), (25, cyl(0.36, 0)), (26, cyl(0.0, 0)), (26, cyl(0.36, 0))]
    objects = merge_detections(seen)
    assert sorted((o.position[0], o.nodes) for o in objects) == [(0.0, [25, 26]), (0.36, [24, 25, 26])]


def test_labels_merge_without_case_spacing_or_plural_and_differ_otherwise():
    assert label_key("Gas  Cylinders") == label_key("gas cylinder") != label_key("person")
    people = merge_detections([(1, Detection("Person", [1, 1, 0])), (2, Detection("persons", [1.2, 1, 0]))])
    assert len(people) == 1
    mixed = merge_detections([(1, Detection("person", [1, 1, 0])), (2, Detection("gas cylinder", [1, 1, 0]))])
    assert len(mixed) == 2


def test_the_highest_confidence_is_kept_and_seeds_the_object():
    (o,) = merge_detections([(1, cyl(1.0, 0, conf=0.4)), (2, cyl(1.2, 0, conf=0.9)), (3, cyl(1.1, 0))])
    assert (o.position[0], o.confidence, o.nodes) == (1.2, 0.9, [1, 2, 3])


def test_nodes_that_cannot_be_counted_make_the_count_a_lower_bound():
    rows = [
        answer(0, True, cyl(0, 0)),
        answer(1, False),
        answer(2, None),  # undecided
        answer(3, True),  # yes, but where?
        answer(4, None, error="cannot read node 4"),
        answer(5, False, cyl(9, 9)),  # a no: its detections do not count
    ]
    agg = aggregate_answers("how many gas cylinders?", "count", rows, nodes_total=6, calls=5, cached=1)
    assert (agg.count, agg.count_text, agg.unknown_nodes) == (1, "at least 1", [2, 3, 4])
    d = agg.to_json()
    assert list(d) == [
        "question", "mode", "count", "objects", "nodes_asked", "nodes_total", "unknown_nodes", "calls", "cached",
        "stopped",
        "count_unknown",
    ]  # fmt: skip
    assert d["objects"] == [
        {"label": "gas cylinder", "position": [0.0, 0.0, 0.2], "size": None, "nodes": [0], "confidence": None}
    ]
    assert (d["nodes_asked"], d["calls"], d["cached"]) == (6, 5, 1)
    whole = aggregate_answers("q", "count", rows[:2], nodes_total=2, calls=2, cached=0)
    assert (whole.count_text, whole.found) == ("1", True)
    early = aggregate_answers("q", "any", rows[:2], nodes_total=5, calls=2, cached=0)
    assert early.count_text == "at least 1"  # three nodes were not asked


def test_the_default_mode_counts_when_the_question_asks_how_many():
    assert [default_mode(q) for q in ("How many gas cylinders?", "count the people", "number of doors")] == [
        "count"
    ] * 3
    assert default_mode("is there a person lying on the floor?") == "list"


def test_plan_all_selects_and_orders_nodes():
    g = nx.Graph()
    for i, xy in enumerate([(0, 0), (5, 0), (1, 1), (20, 20)]):
        g.add_node(i, position=[*xy, 0.0])
    g.add_edge(0, 2, distance_m=1.4)  # 1 and 3 are not connected: query-all asks them all the same
    assert [v.node for v in plan_all(g)] == [0, 1, 2, 3]
    assert all(v.hop is None and v.distance_m == 0 for v in plan_all(g))
    assert [v.node for v in plan_all(g, nodes=[3, 1, 3])] == [3, 1]
    near = plan_all(g, near=[4.5, 0], radius=5)
    assert [(v.node, round(v.distance_m, 2)) for v in near] == [(1, 0.5), (2, 3.64), (0, 4.5)]
    with pytest.raises(InputError, match="`near`") as e:
        plan_all(g, radius=5)
    assert e.value.param == "radius"
    with pytest.raises(InputError, match="node 9 does not exist") as e:
        plan_all(g, nodes=[0, 9])
    assert e.value.param == "nodes"


# --------------------------------------------------------------------------------------------------
# Against the sample log's ground truth: the builtin analyst


def test_builtin_counts_three_gas_cylinders_each_once_though_several_nodes_see_them(sample_store):
    store = load_store(sample_store)
    res = query_all(store, "how many gas cylinders?", Asking(make_backend("builtin")))
    agg = res.aggregate
    assert (agg.mode, agg.count, agg.count_text, agg.nodes_asked, agg.nodes_total) == ("count", 3, "3", 8, 8)
    assert_each_listed_once(agg.objects, CYLINDERS)
    for truth in CYLINDERS:
        # More than one node measured it (the others count it as another place's).
        seen_by = {
            r.node
            for r in res.answers
            for o in r.details["measurements"]["objects"]
            if xy_dist(o["centre"], truth) <= 0.5
        }
        assert len(seen_by) >= 2, seen_by
    assert all(r.detections == [] for r in res.answers if r.found is False)


def test_builtin_counts_one_person_lying_on_the_floor(sample_store):
    res = query_all(load_store(sample_store), "how many people lying on the floor?", Asking(make_backend("builtin")))
    (person,) = res.aggregate.objects
    assert res.aggregate.count_text == "1" and xy_dist(person.position, PERSONS[0]) <= 0.5
    assert person.label == "person-sized object, lying" and person.size[0] == pytest.approx(1.75, abs=0.3)


def test_query_all_json_ends_with_the_aggregate_and_every_answer_carries_detections(sample_store_copy):
    r = run("query-all", sample_store_copy, "how many gas cylinders?", "--json")
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    *answers, last = rows
    assert [a["node"] for a in answers] == list(range(8)) and all("hop" not in a for a in answers)
    assert all(isinstance(a["detections"], list) for a in answers)
    seen = [d for a in answers for d in a["detections"]]
    assert len(seen) == 3 and all(set(d) == {"label", "position", "size", "confidence", "evidence"} for d in seen)
    agg = last["aggregate"]
    assert (agg["count"], agg["mode"], agg["unknown_nodes"], last["count_text"]) == (3, "count", [], "3")
    assert last["store_id"] == answers[0]["store_id"]
    assert r.stderr.startswith("query-all (count): 8/8 nodes asked")
    # The other queries' JSON lines carry detections too.
    near = run("query-near", sample_store_copy, "how many people lying on the floor?", "--node", "4", "--json")
    first = json.loads(near.stdout.splitlines()[0])
    assert first["node"] == 4 and first["detections"][0]["label"] == "person-sized object, lying"
    path = run("query-path", sample_store_copy, "any gas cylinders?", "--path", "2,3", "--json")
    assert [len(json.loads(line)["detections"]) for line in path.stdout.splitlines()] == [3, 0]


def test_query_all_piped_prints_tsv_and_one_aggregate_line(sample_store_copy):
    r = run("query-all", sample_store_copy, "is there a person lying on the floor?", "--nodes", "5,6,7")
    assert r.returncode == 0, r.stderr
    *answers, last = [line.split("\t") for line in r.stdout.splitlines()]
    assert [(a[0], a[1], a[2], a[-1]) for a in answers] == [
        ("5", "no", "0", "no"),
        ("6", "yes", "1", "no"),
        ("7", "yes", "1", "no"),  # it sees the body through the door opening; one object merged
    ]
    assert last[:3] == ["aggregate", "list", "1"] and last[3].startswith("person-sized object, lying (11.7, -1.0)")
    assert last[4:] == ["3/3", "-", "3", "0"]


def test_query_all_on_a_terminal_draws_the_aggregate_as_a_table_row(sample_store_copy):
    parent, child = pty.openpty()
    env = {**os.environ, "COLUMNS": "200"}
    cmd = [*CLI, "query-all", str(sample_store_copy), "how many gas cylinders?", "--near", "5,5", "--radius", "4"]
    chunks: list[bytes] = []

    def drain() -> None:  # read as the terminal would: a live table outgrows the pty's buffer
        while True:
            try:
                chunk = os.read(parent, 65536)
            except OSError:  # EIO: every writer has closed the pty
                return
            if not chunk:
                return
            chunks.append(chunk)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    proc = subprocess.run(cmd, stdout=child, stderr=subprocess.PIPE, env=env, timeout=300)
    os.close(child)
    reader.join(timeout=30)
    os.close(parent)
    text = b"".join(chunks).decode("utf-8", "replace")
    assert proc.returncode == 0, proc.stderr
    assert "aggregate: how many gas cylinders?" in text and "nodes asked" in text
    assert text.count("nodes 2") == 3 and "1/1" in text


def test_aggregate_any_stops_at_the_first_yes(sample_store_copy):
    r = run("query-all", sample_store_copy, "is there a person lying on the floor?", "--aggregate", "any", "--json")
    assert r.returncode == 0, r.stderr
    *answers, last = [json.loads(line) for line in r.stdout.splitlines()]
    # node 3 sees the body down the corridor (node 4 counts it)
    assert [a["node"] for a in answers] == [0, 1, 2, 3] and answers[-1]["found"] is True
    agg = last["aggregate"]
    assert (agg["mode"], agg["count"], agg["nodes_asked"], agg["nodes_total"]) == ("any", 1, 4, 8)
    assert last["count_text"] == "at least 1"


def test_query_all_options_are_refused_in_cli_words(sample_store_copy):
    r = run("query-all", sample_store_copy, "how many?", "--radius", "3")
    assert (r.returncode, r.stdout) == (2, "") and r.stderr.startswith("error: --radius is a distance from a point")
    r = run("query-all", sample_store_copy, "how many?", "--aggregate", "sum")
    assert r.returncode == 2 and "--aggregate must be one of count, list, any" in r.stderr
    r = run("query-all", sample_store_copy, "how many?", "--nodes", "1,x")
    assert r.returncode == 2 and "--nodes '1,x' is not a comma-separated list" in r.stderr
    r = run("query-all", sample_store_copy, "how many?", "--merge-radius", "nan")
    assert r.stderr == "error: --merge-radius must be a distance of 0 m or more, got nan\n"
    r = run("query-all", sample_store_copy, "how many?", "--near", "5,5", "--radius", "inf")
    assert r.stderr == "error: --radius must be a distance above 0 m, got inf\n"
    r = run("query-all", sample_store_copy, "how many?", "--nodes", "1,99")
    assert r.returncode == 2 and r.stderr.startswith("error: --nodes: node 99 does not exist")


# --------------------------------------------------------------------------------------------------
# The openai backend against the fake server, pointing at the truth


def _openai_all(store, srv, question="how many gas cylinders?"):
    backend = make_backend("openai", url=srv.url, model="fake-vision", max_retries=0)
    try:
        return query_all(load_store(store), question, Asking(backend, concurrency=2, payload_workers=0))
    finally:
        backend.close()


@pytest.mark.parametrize("point_by", ["id", "pixel"])
def test_openai_detections_by_id_and_by_pixel_merge_to_the_truth(sample_store_copy, point_by):
    with FakeLMM() as srv:
        srv.targets = [("gas cylinder", c[0], c[1]) for c in CYLINDERS]
        srv.point_by = point_by
        res = _openai_all(sample_store_copy, srv)
    agg = res.aggregate
    assert (agg.count, agg.count_text, agg.unknown_nodes) == (3, "3", []), agg.to_json()
    assert_each_listed_once(agg.objects, CYLINDERS)
    for truth in CYLINDERS:
        o = agg.objects[nearest(agg.objects, truth)[0]]
        assert o.label == "gas cylinder" and len(o.nodes) >= 2, o  # seen from two places, counted once
    reporting = [r for r in res.answers if r.detections]
    assert len(reporting) >= 2
    if point_by == "id":  # node 2 lists the cylinders: pointed at by id, placed at their measured centres
        node2 = next(r for r in res.answers if r.node == 2)
        assert len(node2.detections) == 3 and all(d.size is not None for d in node2.detections)
    else:
        assert all(d.size is None for r in reporting for d in r.detections)


@pytest.mark.parametrize("size", [[300, 300, 1500], [1e308, 1e308, 1e308]])
def test_a_reply_size_larger_than_its_node_is_not_believed(sample_store_copy, size):
    # A reply in millimetres (a 0.3 m cylinder as [300, 300, 1500]) or an absurd one: believed, its
    # footprint would overlap every other and the building's cylinders merge into one object (and z,
    # the floor plus half the height, would be 5e307). The detection keeps its place, not its size.
    with FakeLMM() as srv:
        srv.targets = [("gas cylinder", c[0], c[1]) for c in CYLINDERS]
        srv.point_by, srv.pixel_size = "pixel", size
        res = _openai_all(sample_store_copy, srv)
    agg = res.aggregate
    assert (agg.count, agg.count_text) == (3, "3"), agg.to_json()
    assert_each_listed_once(agg.objects, CYLINDERS)
    reporting = [r for r in res.answers if r.detections]
    assert len(reporting) >= 2
    for r in reporting:
        assert all(d.size is None and abs(d.position[2]) < 3 for d in r.detections), r.detections
        why = r.details["detections_dropped"]
        assert len(why) == len(r.detections) and all("larger than the node" in w for w in why), why


def test_openai_detection_outside_its_node_is_dropped_and_unknown_nodes_make_it_at_least(sample_store_copy):
    with FakeLMM() as srv:
        srv.targets = [("gas cylinder", c[0], c[1]) for c in CYLINDERS]
        srv.outside = {6: [("gas cylinder", CYLINDERS[1][0], CYLINDERS[1][1])]}  # 7 m from node 6
        srv.unknown_nodes = {5}
        res = _openai_all(sample_store_copy, srv)
    node6 = next(r for r in res.answers if r.node == 6)
    assert node6.found is True and node6.detections == []
    assert node6.details["detections_dropped"] and "outside" in node6.details["detections_dropped"][0]
    agg = res.aggregate
    assert (agg.count, agg.unknown_nodes, agg.count_text) == (3, [5, 6], "at least 3")


def test_a_plain_answer_reply_stays_valid_without_detections(sample_store_copy):
    with FakeLMM(content=json.dumps({"answer": "yes, three cylinders", "found": True})) as srv:
        res = _openai_all(sample_store_copy, srv)
    assert all(r.found is True and r.detections == [] for r in res.answers)
    # Every node said yes without saying where: nothing was counted, the count is unknown.
    assert (res.aggregate.count, res.aggregate.count_text) == (0, "unknown")
    assert res.aggregate.count_unknown and res.aggregate.unknown_nodes == list(range(8))


def test_after_a_backend_failure_the_aggregate_sums_up_the_answers_printed(sample_store_copy):
    # Nodes 0 and 1 answer, node 2's request is refused (404): exit 3, and the aggregate says what the
    # two answers support: nothing found yet, at least 0, 2 of 8 asked.
    with FakeLMM() as srv:
        srv.script = ["ok", "ok", "404"]
        r = run(
            "query-all", sample_store_copy, "how many gas cylinders?", "--json", "--lmm", "openai",
            "--lmm-url", srv.url, "--model", "m", "--concurrency", "1", "--no-cache",
        )  # fmt: skip
    assert r.returncode == 3, r.stderr
    *answers, last = [json.loads(line) for line in r.stdout.splitlines()]
    assert [a["node"] for a in answers] == [0, 1]
    agg = last["aggregate"]
    assert (agg["nodes_asked"], agg["nodes_total"], agg["count"], last["count_text"]) == (2, 8, 0, "at least 0")
    assert "error: LMM server" in r.stderr and "2 answer(s) printed before the failure" in r.stderr
