"""datagraph eval: the truth it scores against, its metrics, its output and its refusals.

The fast tests score hand-made answers against a hand-made truth (numbers known by construction);
the slow ones run the real queries on the sample store (8 nodes built by KISS-ICP from the sample
log, whose scene is known exactly: the person lying is owned by node 6, the gas cylinders by the node
in room N1), with a backend that answers from the ground truth (it must score 1.0), a backend that
always says yes (it must score its known precision) and the CLI against the fake LMM server over HTTP.
"""

from __future__ import annotations

import json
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
from datagraph_cli.eval.run import evaluate
from datagraph_cli.eval.score import score_count, score_near, score_nodes
from datagraph_cli.eval.truth import Truth, TruthObject, load_truth
from datagraph_cli.io.trajectory import interpolate_poses, read_tum, write_tum
from datagraph_cli.types import Answer, NodeSnapshot

ROOT = Path(__file__).resolve().parent.parent
SAMPLE_SCENE = ROOT / "sample_logs" / "building_scene.json"
CLI = [sys.executable, "-m", "datagraph_cli", "eval"]


# ------------------------------------------------------------------------------------------------
# a hand-made truth: three nodes along x, a crate owned by node 0, two barrels owned by node 2, and
# a barrel in a room nobody entered, 3.2 m from node 1 and 5.8 m from node 0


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
    )


def test_node_truth_follows_ownership_and_excuses_what_nobody_owns():
    t = _truth()
    assert [t.node_truth(n, ["crate"]) for n in (0, 1, 2)] == [True, False, False]
    # node 1 owns no barrel but the unowned one lies within its snapshot radius: neither answer is wrong
    assert [t.node_truth(n, ["barrel"]) for n in (0, 1, 2)] == [False, None, True]


def test_always_yes_scores_its_known_precision_and_the_oracle_scores_one():
    t = _truth()
    yes = score_nodes([(0, True), (1, True), (2, True)], t, ["crate"])
    assert (yes.tp, yes.fp, yes.fn) == (1, 2, 0)
    assert yes.precision == pytest.approx(1 / 3) and yes.recall == 1.0 and yes.f1 == pytest.approx(0.5)
    oracle = score_nodes([(0, False), (1, None), (2, True)], t, ["barrel"])
    assert (oracle.precision, oracle.recall, oracle.f1) == (1.0, 1.0, 1.0)
    assert oracle.excused == 1 and oracle.unknown_rate == pytest.approx(1 / 3)
    missed = score_nodes([(0, False), (1, False), (2, None)], t, ["barrel"])
    assert missed.recall == 0.0 and missed.precision is None and missed.f1 == 0.0
    nothing = score_nodes([(0, False), (1, False), (2, False)], t, ["unicorn"])
    assert nothing.f1 is None and nothing.tn == 3  # nothing to find, nothing said: no score


def test_near_hit_nearest_owner_and_false_alarm():
    t = _truth()
    distances = {0: 0.0, 1: 4.0, 2: 8.0}
    hit = score_near(0, (2, 8.0), distances, asked=3, nodes_total=3, calls=3, truth=t, labels=["barrel"])
    assert hit.hit is True and hit.nearest_node == 2 and hit.to_json()["travel_ratio"] == 1.0
    early = score_near(0, (0, 0.0), distances, asked=1, nodes_total=3, calls=1, truth=t, labels=["barrel"])
    assert early.hit is False  # node 0 owns no barrel and lies 7.7 m from the nearest
    beside = _truth()
    beside.node_xyz[1] = np.array([6.5, 0.0, 0.0])  # 1.2 m from the first barrel's box, which node 2 owns
    close = score_near(0, (1, 6.5), distances, asked=2, nodes_total=3, calls=2, truth=beside, labels=["barrel"])
    assert close.hit is True  # within HIT_RADIUS_M of one: a responder sent there finds it
    none = score_near(0, None, distances, asked=3, nodes_total=3, calls=3, truth=t, labels=["crate"])
    assert none.hit is False and not none.false_alarm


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
    # two barrels owned (the third stands where no node does), three counted: the 0.1 m detection is
    # the first barrel's match, the 0.4 m one a duplicate of it (1.03 m from the second barrel: too far
    # to be its match), the one at x = 20 near no barrel
    assert (c.true_count, c.in_scene, c.counted, c.count_error) == (2, 3, 3, 1)
    assert c.relative_error == 0.5 and c.at_least
    assert (c.matched, c.duplicates, c.unmatched) == (1, 1, 1)
    assert c.position_error_m == pytest.approx(0.1)
    two = [{"label": "x", "position": [8.0, 0.5, 0]}, {"label": "x", "position": [8.0, -0.5, 0]}]
    exact = score_count({"count": 2, "objects": two}, t, ["barrel"])
    assert (exact.count_error, exact.duplicates, exact.matched, exact.position_error_m) == (0, 0, 2, 0.0)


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


def test_a_label_the_scene_does_not_have_is_refused_with_the_labels_it_has():
    q = parse_questions([{"wording": "any unicorns?", "labels": ["unicorn"]}])
    with pytest.raises(InputError, match=r"'unicorn', which the scene does not have; its labels are: crate, person"):
        check_against(q, {"person", "crate"}, [0, 1])
    q = parse_questions([{"wording": "any crate?", "labels": ["crate"], "kind": "near", "start": 9}])
    with pytest.raises(InputError, match="names node.s. 9, which the store does not have"):
        check_against(q, {"crate"}, [0, 1])


# ------------------------------------------------------------------------------------------------
# the sample store, with real queries


class Oracle:
    """Answers from the ground truth: yes exactly at the nodes that own an object the question is about."""

    name, model, prompt_version = "oracle", "truth", "1"

    def __init__(self, truth: Truth, questions: list[Question]) -> None:
        self.labels = {q.wording: q.labels for q in questions}
        self.truth = truth

    def answer(self, snapshot: NodeSnapshot, question: str) -> Answer:
        found = self.truth.node_truth(snapshot.node_id, self.labels[question])
        return Answer("from the ground truth", found, self.name, self.model)


class AlwaysYes:
    name, model, prompt_version = "always-yes", "yes", "1"

    def answer(self, snapshot: NodeSnapshot, question: str) -> Answer:
        return Answer("yes", True, self.name, self.model)


SAMPLE_QUESTIONS = [
    {"wording": "is there a person lying on the floor?", "labels": ["person_lying"], "kind": "near", "start": 0},
    {"wording": "any gas cylinders?", "labels": ["gas_cylinder"], "kind": "node"},
    {"wording": "is a person lying on the way?", "labels": ["person_lying"], "kind": "path", "from": 0, "to": 7},
    {"wording": "any crate here?", "labels": ["crate"], "kind": "path", "route": [0, 1, 3]},
    {"wording": "anyone lying on the way?", "labels": ["person_lying"], "kind": "path"},  # to the dead ends
]


def test_sample_truth_aligns_and_gives_the_person_to_node_6(sample_store):
    truth = load_truth(load_store(sample_store), SAMPLE_SCENE)
    assert truth.residual_m < 0.2 and truth.pairs > 300 and not truth.log_checked  # the sample scene has no hash
    person = next(o for o in truth.objects if o.label == "person_lying")
    assert truth.owner[person.index] == 6
    assert len(truth.owners(["gas_cylinder"])) == 1


def test_the_ground_truth_scores_one_and_always_yes_its_known_precision(sample_store):
    store = load_store(sample_store)
    truth = load_truth(store, SAMPLE_SCENE)
    qs = parse_questions(SAMPLE_QUESTIONS)
    oracle = evaluate(store, Asking(Oracle(truth, qs), concurrency=2), qs, truth=truth).to_json()
    node = oracle["overall"]["node"]
    assert (node["precision"], node["recall"], node["f1"]) == (1.0, 1.0, 1.0)
    assert oracle["overall"]["near"]["hit_rate"] == 1.0 and oracle["overall"]["path"]["accuracy"] == 1.0
    ends = oracle["questions"][4]["path"]["routes"]  # the sample's dead ends: rooms S2 (node 5) and N3 (node 7)
    assert [(r["nodes"][0], r["nodes"][-1], r["truth"]) for r in ends] == [(0, 5, "not found"), (0, 7, "found")]
    near = oracle["questions"][0]["near"]
    assert near["stopped_at"] == 6 and near["nearest_node"] == 6 and near["travel_ratio"] == 1.0
    assert oracle["shortfalls"] == []

    yes = evaluate(store, Asking(AlwaysYes(), concurrency=2), qs, truth=truth).to_json()
    rows = {q["id"]: q for q in yes["questions"]}
    n = len(store.nodes)
    assert rows["person_lying-1"]["node"]["precision"] == pytest.approx(1 / n)  # one owner of the person among 8
    assert rows["gas_cylinder-1"]["node"]["precision"] == pytest.approx(1 / n)
    assert rows["person_lying-1"]["near"]["stopped_at"] == 0 and rows["person_lying-1"]["near"]["hit"] is False
    assert rows["person_lying-2"]["path"]["accuracy"] == 1.0  # yes everywhere: found, and the person is on it
    # the route 0, 1, 3 owns no crate: "found" is wrong
    assert rows["crate-1"]["path"]["routes"][0]["truth"] == "not found" and rows["crate-1"]["path"]["accuracy"] == 0.0
    assert {s["id"] for s in yes["shortfalls"]} >= {"person_lying-1", "gas_cylinder-1"}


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
    assert row["node"]["precision"] == pytest.approx(1 / 8) and row["near"]["stopped_at"] == 0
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
    (line,) = [x for x in proc.stdout.splitlines() if "missed at node(s) 6" in x]  # node 6 owns the person
    assert "\x1b" not in proc.stdout and "\u202e" not in proc.stdout
    assert "no\\x1b[2J one | two three\\u202e" in line


def test_markdown_report(sample_store_copy):
    proc = _run(sample_store_copy, "--scene", SAMPLE_SCENE, "--markdown")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("# datagraph eval: ")
    assert "| person lying-1 | near | 1.00 | 1.00 | 1.00 |" in proc.stdout


@pytest.fixture(scope="module")
def other_scene(tmp_path_factory) -> Path:
    """The scene of another simulated log (it records that log's hash)."""
    from datagraph_cli import simulate_log

    res = simulate_log(tmp_path_factory.mktemp("other") / "other.mcap", rooms=6, seed=3, columns=60, max_scans=12)
    return res.scene_path


def test_bad_inputs_exit_2_with_one_line(sample_store, other_scene, tmp_path):
    bad_label = tmp_path / "q.yaml"
    bad_label.write_text("- wording: any unicorns?\n  labels: [unicorn]\n")
    cases = [
        (["--scene", tmp_path / "none_scene.json"], "no scene file"),
        (["--scene", other_scene], "belongs to another log"),
        (["--scene", SAMPLE_SCENE, "--questions", bad_label], "'unicorn', which the scene does not have"),
        (["--scene", SAMPLE_SCENE, "--questions", tmp_path / "missing.yaml"], "no question set"),
        (["--json", "--markdown"], "--json and --markdown do not combine"),
    ]
    for args, message in cases:
        proc = _run(sample_store, *args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stdout == "" and len(proc.stderr.splitlines()) == 1, proc.stderr
        assert proc.stderr.startswith("error: ") and message in proc.stderr, proc.stderr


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
    drifted[:, 1, 3] += 0.05 * drifted[:, 0, 3]  # a truth that bends away from the odometry, 5 cm per metre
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
