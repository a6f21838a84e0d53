"""datagraph eval: the truth it scores against, its metrics, its output and its refusals.

The fast tests score hand-made answers against a hand-made truth (numbers known by construction);
the slow ones run the real queries on the sample store (8 nodes built by KISS-ICP from the sample
log, whose scene is known exactly: the person lying is seen from nodes 3, 4, 6 and 7 and owned by
node 4) and on a mixed building, with the reference backends (the oracle must score 1.0, always-yes
its known precision) and the CLI against the fake LMM server over HTTP.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fake_lmm import FakeLMM, closed_port

from datagraph_cli import load_store
from datagraph_cli.ask.queries import Asking
from datagraph_cli.errors import InputError
from datagraph_cli.eval.questions import Question, check_against, default_questions, load_questions, parse_questions
from datagraph_cli.eval.reference import ConstantBackend, OracleBackend
from datagraph_cli.eval.run import QuestionResult, _summary, evaluate
from datagraph_cli.eval.score import NodeScore, score_count, score_near, score_nodes
from datagraph_cli.eval.truth import SEEN_POINTS, Truth, TruthObject, load_truth, points_in_boxes
from datagraph_cli.io.trajectory import interpolate_poses, read_tum, write_tum

ROOT = Path(__file__).resolve().parent.parent
SAMPLE_SCENE = ROOT / "sample_logs" / "building_scene.json"
CLI = [sys.executable, "-m", "datagraph_cli", "eval"]


# ------------------------------------------------------------------------------------------------
# a hand-made truth: three nodes along x; a crate that node 0 sees; two barrels that node 2 sees and
# node 1 sees one of; a barrel in a room that node 1 only glimpses (5 of its points in its box)


def _truth() -> Truth:
    objects = [
        TruthObject(0, "crate", None, (0.2, 0.5, 0.2), (0.4, 0.4, 0.4)),
        TruthObject(1, "barrel", None, (8.0, 0.5, 0.4), (0.6, 0.6, 0.9)),
        TruthObject(2, "barrel", None, (8.0, -0.5, 0.4), (0.6, 0.6, 0.9)),
        TruthObject(3, "barrel", 5, (5.0, 3.0, 0.4), (0.6, 0.6, 0.9)),
    ]
    return Truth(
        scene_path=Path("scene.json"),
        gt_path=Path("gt.tum"),
        objects=objects,
        node_xyz={0: np.array([0.0, 0, 0]), 1: np.array([4.0, 0, 0]), 2: np.array([8.0, 0, 0])},
        node_space={0: None, 1: None, 2: None},
        owner={0: 0, 1: 2, 2: 2, 3: None},
        rotation=np.eye(3),
        translation=np.zeros(3),
        residual_m=0.0,
        pairs=3,
        log_checked=True,
        points_in={0: {0: 300}, 1: {1: SEEN_POINTS, 3: 5}, 2: {1: 400, 2: 380}},
    )


def test_node_truth_is_what_the_node_sees_and_excuses_a_glimpse():
    t = _truth()
    assert [t.node_truth(n, ["crate"]) for n in (0, 1, 2)] == [True, False, False]
    # node 1 sees the first barrel (though node 2 owns it) and glimpses the one in the room
    assert [t.node_truth(n, ["barrel"]) for n in (0, 1, 2)] == [False, True, True]
    assert t.node_truth(1, ["barrel"]) and t.seers(["barrel"]) == {1, 2} and t.owners(["barrel"]) == {2}
    assert [o.index for o in t.seen_by(1, ["barrel"])] == [1]
    t.points_in[1] = {3: 5}  # only the glimpse left: neither answer is wrong there
    assert t.node_truth(1, ["barrel"]) is None
    t.points_in[1] = {1: SEEN_POINTS - 1}
    assert t.node_truth(1, ["barrel"]) is None  # one point short of seeing it


def test_a_body_whose_far_half_no_point_reaches_is_seen_in_part():
    # A body 1.75 m long on the floor along y, its near 0.9 m seen (the far half in the shadow of the
    # near one, as a ward's body between two beds is seen from the door), beside one seen end to end.
    body = TruthObject(0, "person_lying", 4, (0.0, -5.0, 0.15), (0.5, 1.75, 0.3))
    rng = np.random.default_rng(0)
    near_half = np.c_[rng.uniform(-0.25, 0.25, 300), rng.uniform(-5.0, -4.125, 300), np.full(300, 0.29)]
    counts, spans = points_in_boxes(near_half, [body])
    assert counts == {0: 300} and spans[0] == pytest.approx(0.5, abs=0.06)
    whole = np.c_[rng.uniform(-0.25, 0.25, 300), rng.uniform(-5.875, -4.125, 300), np.full(300, 0.29)]
    assert points_in_boxes(whole, [body])[1][0] == 1.0
    t = _truth()
    t.objects.append(TruthObject(4, "person_lying", 5, (4.0, 3.0, 0.15), (0.5, 1.75, 0.3)))
    t.points_in.update({0: {4: 300}, 1: {4: 300}})
    t.span_in.update({0: {4: spans[0]}, 1: {4: 1.0}})
    assert t.seen_in_part(0, ["person_lying"]) and not t.seen_in_part(1, ["person_lying"])
    assert not t.seen_in_part(2, ["person_lying"])  # sees none: not "in part"
    answers = [(0, None), (1, True), (2, False)]
    plain, whole_only = score_nodes(answers, t, ["person_lying"]), score_nodes(answers, t, ["person_lying"], whole=True)
    assert (plain.tp, plain.fn, plain.excused) == (1, 1, 0)  # the unknown where it sees half is a miss
    assert (whole_only.tp, whole_only.fn, whole_only.excused, whole_only.f1) == (1, 0, 1, 1.0)
    # a node that sees one body whole and another in part is not "in part"
    t.points_in[1][5] = 300
    t.objects.append(TruthObject(5, "person_lying", 5, (6.0, 3.0, 0.15), (0.5, 1.75, 0.3)))
    t.span_in[1][5] = 0.3
    assert not t.seen_in_part(1, ["person_lying"])


def test_always_yes_scores_its_known_precision_and_perfect_answers_score_one():
    t = _truth()
    yes = score_nodes([(0, True), (1, True), (2, True)], t, ["crate"])
    assert (yes.tp, yes.fp, yes.fn) == (1, 2, 0)
    assert yes.precision == pytest.approx(1 / 3) and yes.recall == 1.0 and yes.f1 == pytest.approx(0.5)
    seeing = score_nodes([(0, False), (1, True), (2, True)], t, ["barrel"])
    assert (seeing.precision, seeing.recall, seeing.f1) == (1.0, 1.0, 1.0)  # a yes where it sees one is right
    t.points_in[1] = {3: 5}
    glimpse = score_nodes([(0, False), (1, None), (2, True)], t, ["barrel"])
    assert (glimpse.f1, glimpse.excused, glimpse.unknown_rate) == (1.0, 1, pytest.approx(1 / 3))
    missed = score_nodes([(0, False), (1, False), (2, None)], t, ["barrel"])
    assert missed.recall == 0.0 and missed.precision is None and missed.f1 == 0.0
    nothing = score_nodes([(0, False), (1, False), (2, False)], t, ["unicorn"])
    assert nothing.f1 is None and nothing.tn == 3  # nothing to find, nothing said: no score


def test_a_near_hit_is_a_stop_where_the_node_sees_one_and_its_detections_are_on_it():
    t = _truth()
    distances = {0: 0.0, 1: 4.0, 2: 8.0}  # the query's order
    first = score_near(0, (1, 4.0), distances, asked=2, nodes_total=3, calls=2, truth=t, labels=["barrel"])
    # node 1 sees a barrel it does not own: a responder sent there finds one; and it is the best possible
    assert first.hit is True and first.nearest_node == 1 and first.best_asked == 2
    assert first.to_json()["travel_ratio"] == 1.0 and first.to_json()["calls_ratio"] == 1.0
    later = score_near(0, (2, 8.0), distances, asked=3, nodes_total=3, calls=3, truth=t, labels=["barrel"])
    assert later.hit is True and later.to_json()["travel_ratio"] == 2.0 and later.to_json()["calls_ratio"] == 1.5
    early = score_near(0, (0, 0.0), distances, asked=1, nodes_total=3, calls=1, truth=t, labels=["barrel"])
    assert early.hit is False  # node 0 sees no barrel
    on_it = [[8.3, 0.4, 0.4]]
    off_it = [[5.0, 3.0, 0.4]]  # the glimpsed barrel: not one node 1 sees
    kw = {"asked": 2, "nodes_total": 3, "calls": 2, "truth": t, "labels": ["barrel"]}
    assert score_near(0, (1, 4.0), distances, detections=on_it, **kw).hit is True
    assert score_near(0, (1, 4.0), distances, detections=off_it, **kw).hit is False  # right node, wrong place
    none = score_near(0, None, distances, asked=3, nodes_total=3, calls=3, truth=t, labels=["crate"])
    assert none.hit is False and not none.false_alarm
    nothing = score_near(0, None, distances, asked=3, nodes_total=3, calls=3, truth=t, labels=["unicorn"])
    assert nothing.hit is None and nothing.best_asked is None


def test_the_hit_rate_is_over_the_runs_with_something_to_find():
    t = _truth()
    distances = {0: 0.0, 1: 4.0, 2: 8.0}
    hit = score_near(0, (2, 8.0), distances, asked=3, nodes_total=3, calls=3, truth=t, labels=["barrel"])
    nothing = score_near(0, None, distances, asked=3, nodes_total=3, calls=3, truth=t, labels=["unicorn"])
    rows = [
        QuestionResult(Question(wording="any barrels?", labels=["barrel"], kind="near"), NodeScore(), near=hit),
        QuestionResult(Question(wording="any unicorns?", labels=["unicorn"], kind="near"), NodeScore(), near=nothing),
    ]
    near = _summary(rows)["near"]
    assert (near["runs"], near["hits"], near["hit_rate"], near["false_alarms"]) == (2, 1, 1.0, 0)


def test_count_error_duplicates_and_position_error_of_merged_detections():
    t = _truth()
    aggregate = {
        "question": "how many barrels?",
        "mode": "count",
        "count": 3,
        "objects": [
            {"label": "barrel", "position": [8.1, 0.5, 0.4], "size": None, "nodes": [2], "confidence": None},
            {"label": "barrel", "position": [7.6, 0.45, 0.4], "size": None, "nodes": [1], "confidence": None},
            {"label": "barrel", "position": [20.0, 0.0, 0.0], "size": None, "nodes": [2], "confidence": None},
        ],
        "nodes_asked": 3,
        "nodes_total": 3,
        "unknown_nodes": [1],
        "calls": 3,
        "cached": 0,
    }
    c = score_count(aggregate, t, ["barrel"])
    # two barrels seen (the third only glimpsed), three counted: the 0.1 m detection is the first
    # barrel's match, the 0.4 m one a duplicate of it (1.03 m from the second barrel: too far to be
    # its match), the one at x = 20 near no barrel
    assert (c.true_count, c.in_scene, c.counted, c.count_error) == (2, 3, 3, 1)
    assert c.relative_error == 0.5 and c.at_least
    assert (c.matched, c.duplicates, c.unmatched) == (1, 1, 1)
    assert c.position_error_m == pytest.approx(0.1)
    two = [{"label": "x", "position": [8.0, 0.5, 0]}, {"label": "x", "position": [8.0, -0.5, 0]}]
    exact = score_count({"count": 2, "objects": two}, t, ["barrel"])
    assert (exact.count_error, exact.duplicates, exact.matched, exact.position_error_m) == (0, 0, 2, 0.0)


def test_a_count_below_the_truth_is_off_by_as_much_as_one_above_it():
    t = _truth()
    one = score_count({"count": 1, "objects": [{"label": "barrel", "position": [8.0, 0.5, 0.4]}]}, t, ["barrel"])
    assert (one.counted, one.true_count, one.count_error, one.relative_error) == (1, 2, 1, 0.5)
    assert one.to_json()["count_error"] == 1
    zero = score_count({"count": 0, "objects": []}, t, ["barrel"])
    assert zero.count_error == 2 and zero.relative_error == 1.0


def test_count_detections_are_carried_into_the_truth_by_the_node_that_saw_them():
    """The odometry frame is not the truth's: node 2's cloud is turned 90 degrees and shifted. Its
    detections, where its cloud has the barrels, are the barrels once carried through its transform."""
    t = _truth()
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [3.0, -2.0, 0.0]
    t.local[2] = T  # odometry -> truth near node 2
    barrels = [o.center for o in t.objects if o.index in (1, 2)]
    in_odometry = [t.to_odometry_frame(c, 2).tolist() for c in barrels]
    assert np.allclose(t.to_truth_frame(in_odometry, 2), barrels)
    dets = [{"label": "barrel", "position": p, "nodes": [2]} for p in in_odometry]
    c = score_count({"count": 2, "objects": dets}, t, ["barrel"])
    assert (c.matched, c.unmatched, c.duplicates) == (2, 0, 0) and c.position_error_m == pytest.approx(0.0)


# ------------------------------------------------------------------------------------------------
# question sets


def test_default_set_asks_only_about_labels_the_scene_has_in_several_wordings():
    qs = default_questions({"person_lying", "gas_cylinder", "chair"})
    topics = {q.topic for q in qs}
    assert topics == {"person lying", "gas cylinders"}
    assert sum(q.topic == "person lying" for q in qs) >= 2
    assert {q.kind for q in qs if q.topic == "person lying"} == {"near"}
    assert len({q.id for q in qs}) == len(qs)


def test_yaml_and_json_sets_read_alike(tmp_path):
    doc = [
        {"wording": "is there a person lying on the floor?", "labels": ["person_lying"], "kind": "near", "start": 0},
        {"wording": "is the way blocked?", "labels": ["blockage"], "kind": "path", "from": 0, "to": 7},
    ]
    (tmp_path / "q.json").write_text(json.dumps({"questions": doc}))
    (tmp_path / "q.yaml").write_text(
        "- wording: is there a person lying on the floor?\n  labels: [person_lying]\n  kind: near\n  start: 0\n"
        "- wording: is the way blocked?\n  labels: [blockage]\n  kind: path\n  from: 0\n  to: 7\n"
    )
    a, b = load_questions(tmp_path / "q.json"), load_questions(tmp_path / "q.yaml")
    assert a == b
    assert a[1].source == 0 and a[1].target == 7 and a[0].id == "person_lying-1"


@pytest.mark.parametrize(
    "doc, message",
    [
        ([], "holds no questions"),
        ([{"wording": "x?", "labels": [], "kind": "near"}], "question 1: labels"),
        ([{"wording": "x?", "labels": ["a"], "kind": "sideways"}], "question 1: kind"),
        ([{"wording": "x?", "labels": ["a"], "colour": "red"}], "question 1: colour"),
    ],
)
def test_a_bad_question_set_is_one_line_naming_the_question(doc, message):
    with pytest.raises(InputError) as err:
        parse_questions(doc, "q.yaml")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_question_file_nested_too_deeply_is_one_line(tmp_path):
    path = tmp_path / "q.yaml"
    path.write_text("- wording: " + "[" * 5000 + "\n")  # was RecursionError, exit 1
    with pytest.raises(InputError, match=r"q.yaml is not YAML: nested too deeply$"):
        load_questions(path)


def test_a_label_the_scene_does_not_have_is_refused_with_the_labels_it_has():
    q = parse_questions([{"wording": "any unicorns?", "labels": ["unicorn"]}])
    with pytest.raises(InputError, match=r"'unicorn', which the scene does not have; its labels are: crate, person"):
        check_against(q, {"person", "crate"}, [0, 1])
    q = parse_questions([{"wording": "any crate?", "labels": ["crate"], "kind": "near", "start": 9}])
    with pytest.raises(InputError, match="names node.s. 9, which the store does not have"):
        check_against(q, {"crate"}, [0, 1])


# ------------------------------------------------------------------------------------------------
# the sample store, with real queries


SAMPLE_QUESTIONS = [
    {"wording": "is there a person lying on the floor?", "labels": ["person_lying"], "kind": "near", "start": 0},
    {"wording": "any gas cylinders?", "labels": ["gas_cylinder"], "kind": "node"},
    {"wording": "is a person lying on the way?", "labels": ["person_lying"], "kind": "path", "from": 0, "to": 7},
    {"wording": "any crate here?", "labels": ["crate"], "kind": "path", "route": [0, 1, 3]},
    {"wording": "anyone lying on the way?", "labels": ["person_lying"], "kind": "path"},  # to the dead ends
    {"wording": "how many gas cylinders are there?", "labels": ["gas_cylinder"], "kind": "count"},
]


def test_sample_truth_aligns_and_the_person_is_seen_from_four_nodes_and_owned_by_one(sample_store):
    truth = load_truth(load_store(sample_store), SAMPLE_SCENE)
    assert truth.residual_m < 0.2 and truth.pairs > 300 and truth.log_checked and not truth.warnings
    person = next(o for o in truth.objects if o.label == "person_lying")
    assert truth.owner[person.index] == 4  # the nearest node that sees it, for counting
    assert truth.seers(["person_lying"]) == {3, 4, 6, 7}  # in the corridor: seen from along it
    assert len(truth.owners(["gas_cylinder"])) == 1 and len(truth.seers(["gas_cylinder"])) >= 1
    # crates and barrels stand in rooms the robot only passes: no node sees them, no question asks
    assert {"person_lying", "gas_cylinder"} <= truth.seen_labels and not {"crate", "barrel"} & truth.seen_labels


def _oracle_figures(store, truth, qs) -> dict:
    return evaluate(store, Asking(OracleBackend(truth, qs), concurrency=2), qs, truth=truth).to_json()


def test_the_oracle_scores_one_and_always_yes_its_known_precision_on_the_sample(sample_store):
    store = load_store(sample_store)
    truth = load_truth(store, SAMPLE_SCENE)
    qs = parse_questions(SAMPLE_QUESTIONS)
    oracle = _oracle_figures(store, truth, qs)
    node = oracle["overall"]["node"]
    assert node["f1"] >= 0.95 and (node["precision"], node["recall"]) == (1.0, 1.0)
    assert oracle["overall"]["near"]["hit_rate"] == 1.0 and oracle["overall"]["path"]["accuracy"] == 1.0
    assert oracle["overall"]["count"]["count_error"] == 0.0 and oracle["overall"]["count"]["duplicates"] == 0
    ends = oracle["questions"][4]["path"]["routes"]  # the sample's dead ends: rooms S2 (node 5) and N3 (node 7)
    assert [(r["nodes"][0], r["nodes"][-1], r["truth"]) for r in ends] == [(0, 5, "found"), (0, 7, "found")]
    near = oracle["questions"][0]["near"]
    # Algorithm 1 stops at the first node that sees the person: node 3, not its owner (node 4)
    assert near["stopped_at"] == near["nearest_node"] == 3 and near["hit"] is True
    assert near["travel_ratio"] == 1.0 and near["asked"] == near["best_asked"]
    assert oracle["shortfalls"] == []
    # every node that sees the person sees it end to end (node 3, the farthest, 83 % of its length):
    # nothing is seen in part, so the score over the nodes that see it whole is the same
    body = next(o for o in truth.objects if o.label == "person_lying")
    assert min(truth.span_in[n][body.index] for n in (3, 4, 6, 7)) >= 0.8
    assert oracle["overall"]["node_seen_whole"] == node
    assert all(q["missed_in_part_nodes"] == [] for q in oracle["questions"])

    yes = evaluate(store, Asking(ConstantBackend(True), concurrency=2), qs, truth=truth).to_json()
    rows = {q["id"]: q for q in yes["questions"]}
    for qid, label in (("person_lying-1", "person_lying"), ("gas_cylinder-1", "gas_cylinder")):
        judged = [n for n in store.nodes if truth.node_truth(n, [label]) is not None]
        seeing = [n for n in judged if truth.node_truth(n, [label])]
        assert rows[qid]["node"]["precision"] == pytest.approx(len(seeing) / len(judged), abs=1e-4)  # share seeing one
    assert rows["person_lying-1"]["near"]["stopped_at"] == 0 and rows["person_lying-1"]["near"]["hit"] is False
    assert rows["person_lying-2"]["path"]["accuracy"] == 1.0  # yes everywhere: found, and the person is seen on it
    # no node of the route 0, 1, 3 sees a crate: "found" is wrong
    assert rows["crate-1"]["path"]["routes"][0]["truth"] == "not found" and rows["crate-1"]["path"]["accuracy"] == 0.0
    assert {s["id"] for s in yes["shortfalls"]} >= {"person_lying-1", "gas_cylinder-1"}
    no = evaluate(store, Asking(ConstantBackend(False)), qs, truth=truth).to_json()
    assert no["overall"]["node"]["recall"] == 0.0 and no["overall"]["near"]["hit_rate"] == 0.0


@pytest.fixture(scope="module")
def mixed_store(tmp_path_factory) -> Path:
    """A mixed building (every room kind) cut to its first 200 scans, as docs/eval.md makes one."""
    from datagraph_cli import build_datagraph, simulate_log

    folder = tmp_path_factory.mktemp("mixed")
    res = simulate_log(folder / "mixed.mcap", rooms=8, seed=1, layout="mixed", max_scans=200)
    build_datagraph(res.log_path, folder / "mixed.datagraph")
    return folder / "mixed.datagraph"


@pytest.mark.slow
def test_the_oracle_scores_one_on_a_mixed_building(mixed_store):
    store = load_store(mixed_store)
    truth = load_truth(store)
    qs = default_questions(truth.seen_labels)
    assert qs and all(set(q.labels) <= truth.seen_labels for q in qs)
    oracle = _oracle_figures(store, truth, qs)["overall"]
    assert oracle["node"]["f1"] >= 0.95
    assert oracle["near"]["hit_rate"] in (1.0, None) and oracle["count"]["count_error"] in (0.0, None)


def test_the_default_set_asks_only_about_what_the_sample_shows_and_counts_in_counting_words(sample_store):
    from datagraph_cli.ask.aggregate import default_mode

    truth = load_truth(load_store(sample_store), SAMPLE_SCENE)
    qs = default_questions(truth.seen_labels)
    assert {q.topic for q in qs} == {"person lying", "gas cylinders"}  # no crates: no node sees one
    assert all(default_mode(q.wording) == "count" for q in qs if q.kind == "count")


def test_the_question_sets_of_docs_eval_md_run_as_written_on_the_sample(sample_store, tmp_path):
    import re

    store = load_store(sample_store)
    truth = load_truth(store, SAMPLE_SCENE)
    blocks = re.findall(r"```yaml\n(.*?)```", (ROOT / "docs" / "eval.md").read_text(), flags=re.S)
    assert blocks
    for k, block in enumerate(blocks):
        path = tmp_path / f"set{k}.yaml"
        path.write_text(block)
        qs = load_questions(path)
        report = evaluate(store, Asking(ConstantBackend(False)), qs, truth=truth)  # refuses a label or node it lacks
        assert len(report.questions) == len(qs)


def test_counts_from_query_all_on_the_sample(sample_store):
    import datagraph_cli

    store = load_store(sample_store)
    qs = parse_questions(
        [
            {"wording": "how many gas cylinders are there?", "labels": ["gas_cylinder"], "kind": "count"},
            {"wording": "how many people are lying on the floor?", "labels": ["person_lying"], "kind": "count"},
        ]
    )
    rows = evaluate(store, Asking(datagraph_cli.make_backend("builtin")), qs, scene=SAMPLE_SCENE).to_json()["questions"]
    cylinders, person = rows[0]["count"], rows[1]["count"]
    assert (cylinders["counted"], cylinders["true_count"], cylinders["duplicates"]) == (3, 3, 0)
    assert cylinders["matched"] == 3 and cylinders["position_error_m"] < 0.5
    assert (person["counted"], person["true_count"], person["duplicates"], person["matched"]) == (1, 1, 0, 1)


def _run(*args, **kw):
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=300, **kw)


def test_cli_json_against_an_always_yes_server_over_http(sample_store_copy, tmp_path):
    qs = tmp_path / "q.yaml"
    qs.write_text("- wording: is there a person lying on the floor?\n  labels: [person_lying]\n  kind: near\n")
    with FakeLMM(content='{"answer": "yes, there is", "found": true}') as srv:
        proc = _run(
            sample_store_copy, "--scene", SAMPLE_SCENE, "--questions", qs, "--json",
            "--lmm-url", srv.url, "--model", "m", "--concurrency", "2", "--payload-workers", "0",
        )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 1
    doc = json.loads(lines[0])
    assert set(doc) >= {"store", "scene", "alignment", "backend", "overall", "topics", "questions", "cost"}
    assert doc["backend"] == "openai" and doc["model"] == "m"
    (row,) = doc["questions"]
    assert set(row) >= {"id", "topic", "kind", "wording", "labels", "node", "near", "path", "count", "cost"}
    assert set(row["node"]) >= {"tp", "fp", "fn", "precision", "recall", "f1", "unknown_rate"}
    store = load_store(sample_store_copy)
    truth = load_truth(store, SAMPLE_SCENE)
    judged = [n for n in store.nodes if truth.node_truth(n, ["person_lying"]) is not None]
    seeing = [n for n in judged if truth.node_truth(n, ["person_lying"])]
    assert len(seeing) == 4 and len(judged) < len(store.nodes)  # seen from 4 nodes, glimpsed (not judged) from others
    assert row["node"]["precision"] == pytest.approx(len(seeing) / len(judged), abs=1e-4)
    assert row["near"]["stopped_at"] == 0 and row["near"]["hit"] is False
    assert doc["cost"]["calls"] == len(srv.requests) == 8  # the near run's one call, then the 7 others
    assert doc["cost"]["estimated_tokens"] > 0


def test_a_models_words_reach_the_report_as_one_printable_line(sample_store_copy, tmp_path):
    qs = tmp_path / "q.yaml"
    qs.write_text("- wording: is there a person lying on the floor?\n  labels: [person_lying]\n")
    hostile = json.dumps({"answer": "no\x1b[2J one | two\nthree\u202e", "found": False})
    with FakeLMM(content=hostile) as srv:
        proc = _run(
            sample_store_copy, "--scene", SAMPLE_SCENE, "--questions", qs, "--markdown",
            "--lmm-url", srv.url, "--model", "m", "--payload-workers", "0",
        )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    (line,) = [x for x in proc.stdout.splitlines() if "missed at node(s) 3-4, 6-7 that see one" in x]
    assert "\x1b" not in proc.stdout and "\u202e" not in proc.stdout
    assert "no\\x1b[2J one | two three\\u202e" in line


def test_markdown_report(sample_store_copy):
    proc = _run(sample_store_copy, "--scene", SAMPLE_SCENE, "--markdown")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("# datagraph eval: ")
    assert "| person lying-1 | near | " in proc.stdout


@pytest.fixture(scope="module")
def other_scene(tmp_path_factory) -> Path:
    """The scene of another simulated log (it records that log's hash)."""
    from datagraph_cli import simulate_log

    res = simulate_log(tmp_path_factory.mktemp("other") / "other.mcap", rooms=6, seed=3, columns=60, max_scans=12)
    return res.scene_path


def test_bad_inputs_exit_2_with_one_line(sample_store, other_scene, tmp_path):
    bad_label = tmp_path / "q.yaml"
    bad_label.write_text("- wording: any unicorns?\n  labels: [unicorn]\n")
    zero_quaternions = tmp_path / "zero_gt.tum"  # before: every node scored 0, exit 0
    lines = SAMPLE_SCENE.with_name("building_gt.tum").read_text().splitlines()
    zero_quaternions.write_text("".join(" ".join(line.split()[:4] + ["0"] * 4) + "\n" for line in lines))
    backwards = tmp_path / "backwards_gt.tum"  # before: "share no time span"; empty: IndexError, exit 1
    backwards.write_text("\n".join(reversed(lines)) + "\n")
    (tmp_path / "empty_gt.tum").write_text("")
    cases = [
        (["--scene", tmp_path / "none_scene.json"], "no scene file"),
        (["--scene", other_scene], "belongs to another log"),
        (["--scene", SAMPLE_SCENE, "--gt", zero_quaternions], "the quaternion 0 0 0 0 is not a rotation"),
        (["--scene", SAMPLE_SCENE, "--gt", backwards], "needs 2 or more poses in increasing time order"),
        (["--scene", SAMPLE_SCENE, "--gt", tmp_path / "empty_gt.tum"], "needs 2 or more poses"),
        (["--scene", SAMPLE_SCENE, "--questions", bad_label], "'unicorn', which the scene does not have"),
        (["--scene", SAMPLE_SCENE, "--questions", tmp_path / "missing.yaml"], "no question set"),
        (["--json", "--markdown"], "--json and --markdown do not combine"),
    ]
    for args, message in cases:
        proc = _run(sample_store, *args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stdout == "" and len(proc.stderr.splitlines()) == 1, proc.stderr
        assert proc.stderr.startswith("error: ") and message in proc.stderr, proc.stderr


def _without_hash(scene: Path, dst: Path, *drop: str) -> Path:
    """A copy of a scene without its log hash (as scenes before the hash were), and without ``drop``."""
    doc = json.loads(scene.read_text())
    for key in ("log_sha256", *drop):
        doc.pop(key, None)
    out = dst / "x_scene.json"
    out.write_text(json.dumps(doc))
    (dst / "x_gt.tum").write_bytes(scene.with_name(scene.name.replace("_scene.json", "_gt.tum")).read_bytes())
    return out


def test_a_scene_without_a_log_hash_of_another_log_is_refused(sample_store, other_scene, tmp_path):
    # The other log starts at rest, as the sample does: its 12 poses align with the sample's to 5 cm,
    # so the trajectories alone cannot tell; its scan count (12, the sample's store read 371) can, and
    # without one the store's trajectory reaching past the ground truth's end does.
    store = load_store(sample_store)
    with pytest.raises(InputError, match=r"records 12 scans, this store read 371: it belongs to another log"):
        load_truth(store, _without_hash(other_scene, tmp_path))
    with pytest.raises(InputError, match=r"covers 11 of the store's 371 poses: it belongs to another log"):
        load_truth(store, _without_hash(other_scene, tmp_path, "summary"))


def test_a_scene_without_a_log_hash_must_align_more_tightly_and_says_the_log_was_not_checked(sample_store, tmp_path):
    store = load_store(sample_store)
    truth = load_truth(store, _without_hash(SAMPLE_SCENE, tmp_path))
    assert not truth.log_checked and truth.residual_m < 0.1
    assert any("records no log hash" in w for w in truth.warnings), truth.warnings
    stamps, poses = read_tum(SAMPLE_SCENE.with_name("building_gt.tum"))
    bent = poses.copy()
    bent[:, 1, 3] += 0.15 * bent[:, 0, 3]  # 0.3 m off after alignment: within the bound for a checked log
    write_tum(tmp_path / "x_gt.tum", stamps, bent)
    with pytest.raises(InputError, match=r"more than 0.15 m, the bound for a scene without a log hash"):
        load_truth(store, tmp_path / "x_scene.json")
    (tmp_path / "x_scene.json").write_text(SAMPLE_SCENE.read_text())  # with its hash: the same truth is taken
    assert 0.15 < load_truth(store, tmp_path / "x_scene.json").residual_m < 0.5


def test_a_backend_that_fails_is_exit_3_in_one_line(sample_store_copy):
    url = f"http://127.0.0.1:{closed_port()}/v1"
    proc = _run(sample_store_copy, "--lmm-url", url, "--model", "m", "--lmm-retries", "0", "--payload-workers", "0")
    assert proc.returncode == 3 and proc.stdout == "", proc.stderr
    (line,) = [x for x in proc.stderr.splitlines() if x.startswith("error: ")]
    assert "Traceback" not in proc.stderr and "127.0.0.1" in line


def test_a_node_is_where_the_ground_truth_was_at_its_own_scan_whatever_the_drift(sample_store, tmp_path):
    store = load_store(sample_store)
    stamps, poses = read_tum(SAMPLE_SCENE.with_name("building_gt.tum"))
    drifted = poses.copy()
    drifted[:, 1, 3] += 0.1 * drifted[:, 0, 3]  # a truth that bends away from the odometry, 10 cm per metre
    (tmp_path / "x_scene.json").write_text(SAMPLE_SCENE.read_text())
    write_tum(tmp_path / "x_gt.tum", stamps, drifted)
    truth = load_truth(store, tmp_path / "x_scene.json")
    assert truth.residual_m > 0.1  # no rigid motion takes the odometry onto it
    est_stamps, est_poses = read_tum(store.root / "trajectory.tum")
    for node, rec in store.nodes.items():
        k = int(np.argmin(np.linalg.norm(est_poses[:, :3, 3] - np.asarray(rec.position), axis=1)))
        expected = interpolate_poses(stamps, drifted, est_stamps[k : k + 1])[0, :3, 3]
        assert np.allclose(truth.node_xyz[node], expected, atol=1e-3), node  # graph.json keeps 0.1 mm
        # a point of the node's cloud at the node's own position lands there too
        assert np.allclose(truth.to_truth_frame(rec.position, node), expected, atol=1e-3)


def test_rooms_without_a_node_and_the_closest_pair_are_by_space():
    truth = _truth()
    truth.node_space = {0: None, 1: 5, 2: None}
    truth.entered = {5: "N1", 7: "N3"}
    assert truth.rooms_without_node() == ["N3"]
    assert truth.closest_same_space() == (8.0, 0, 2)  # nodes 0 and 2 share the corridor; node 1 is alone in N1
    truth.node_space = {0: None, 1: 5, 2: 7}
    assert truth.rooms_without_node() == [] and truth.closest_same_space() is None


def _turned(src: Path, dst: Path, yaw_deg: float) -> None:
    """A copy of the store ``src`` whose odometry frame is turned by ``yaw_deg`` about its origin (a
    yaw drift before the first scan): its trajectory and its nodes' poses, nothing else."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("cache.sqlite*"))
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    stamps, poses = read_tum(dst / "trajectory.tum")
    write_tum(dst / "trajectory.tum", stamps, T @ poses)
    graph = json.loads((dst / "graph.json").read_text())
    for node in graph["nodes"]:
        for key in ("position", "anchor_position"):
            node[key] = [round(float(v), 6) for v in T[:3, :3] @ np.asarray(node[key])]
        x, y, z, w = node["orientation"]  # qz about z composed with the node's own rotation
        hc, hs = np.cos(np.radians(yaw_deg) / 2), np.sin(np.radians(yaw_deg) / 2)
        node["orientation"] = [hc * x - hs * y, hc * y + hs * x, hc * z + hs * w, hc * w - hs * z]
    (dst / "graph.json").write_text(json.dumps(graph))


def test_a_node_stays_in_its_room_however_the_odometry_frame_turned(sample_store, tmp_path):
    # The bench counted a room's node by its position in the odometry frame: on the 100-room testbed a
    # degree of yaw drift over 200 m put 7 rooms' nodes in the corridor ("7 rooms without a node").
    scene = json.loads(SAMPLE_SCENE.read_text())
    truth = load_truth(load_store(sample_store))
    assert sorted(truth.entered.values()) == ["N1", "N3", "S2"] and truth.rooms_without_node() == []
    _turned(sample_store, tmp_path / "turned.datagraph", -10.0)
    turned = load_store(tmp_path / "turned.datagraph")
    moved = load_truth(turned, SAMPLE_SCENE)
    assert moved.node_space == truth.node_space and moved.rooms_without_node() == []
    assert moved.closest_same_space() == pytest.approx(truth.closest_same_space(), abs=1e-3)

    def box_of(xy) -> str | None:
        inside = (r["name"] for r in scene["rooms"] if np.all(xy >= r["min"][:2]) and np.all(xy <= r["max"][:2]))
        return next(inside, None)

    # the test can fail: by the turned frame's positions a room the robot entered has no node
    held = {box_of(np.asarray(rec.position[:2])) for rec in turned.nodes.values()}
    assert set(truth.entered.values()) - held


def test_a_scene_file_that_is_not_one_is_refused_in_one_line(sample_store, tmp_path):
    store = load_store(sample_store)
    good = json.loads(SAMPLE_SCENE.read_text())
    nan_centre = json.dumps(good).replace(json.dumps(good["objects"][0]["center"]), "[NaN, 0, 0]", 1)
    no_rooms = json.dumps({k: v for k, v in good.items() if k != "rooms"})
    cases = {
        "not json {": "is not a simulator scene file",
        "[1, 2]": "is not a simulator scene file",
        no_rooms: "is not a simulator scene file (rooms: Field required)",
        nan_centre: "is not a simulator scene file (objects.0.center.0:",
    }
    for text, message in cases.items():
        scene = tmp_path / "x_scene.json"
        scene.write_text(text)
        with pytest.raises(InputError) as err:
            load_truth(store, scene)
        assert message in str(err.value) and "\n" not in str(err.value) and err.value.param == "scene"


def test_a_ground_truth_that_is_not_this_logs_trajectory_is_refused(sample_store, tmp_path):
    stamps, poses = read_tum(SAMPLE_SCENE.with_name("building_gt.tum"))
    bent = poses.copy()
    bent[:, 1, 3] += np.linspace(0, 30, len(bent))  # a drive that veers off: no rigid motion aligns it
    scene = tmp_path / "x_scene.json"
    scene.write_text(SAMPLE_SCENE.read_text())
    write_tum(tmp_path / "x_gt.tum", stamps, bent)
    with pytest.raises(InputError, match="does not align with x_gt.tum"):
        load_truth(load_store(sample_store), scene)
