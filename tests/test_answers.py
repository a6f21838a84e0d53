"""The answers-file reader behind `datagraph render --answers`: each node's status, the start, the routes."""

from __future__ import annotations

import json

import pytest

from datagraph_cli.ask.answers import Answers, read_answers
from datagraph_cli.errors import InputError


def write(tmp_path, *rows, raw: str = ""):
    path = tmp_path / "answers.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + raw, encoding="utf-8")
    return path


def near_row(node, hop, found, error=None):
    return {"node": node, "hop": hop, "distance_m": 3.0 * hop, "found": found, "answer": "...", "error": error}


def path_row(node, route, step, found, error=None):
    return {"node": node, "route": route, "step": step, "hop": step, "found": found, "answer": "...", "error": error}


def test_near_answers_give_each_status_and_the_start(tmp_path):
    path = write(tmp_path, near_row(4, 0, False), near_row(5, 1, True), near_row(3, 1, None), near_row(6, 2, False))
    assert read_answers(path) == Answers({4: "not_found", 5: "found", 3: "unknown", 6: "not_found"}, 4, [])


def test_a_row_with_an_error_is_an_error_whatever_its_found(tmp_path):
    path = write(tmp_path, near_row(0, 0, None, error="timeout"), near_row(1, 1, True, error="bad reply"))
    assert read_answers(path).status == {0: "error", 1: "error"}


@pytest.mark.parametrize(
    "first, second, kept",
    [
        # A node asked on two routes keeps its most telling status, in either order:
        # found > error > not_found > unknown.
        ((True, None), (False, None), "found"),
        ((False, None), (True, None), "found"),
        ((None, "timeout"), (True, None), "found"),
        ((True, None), (None, "timeout"), "found"),
        ((False, None), (None, "timeout"), "error"),
        ((None, "timeout"), (False, None), "error"),
        ((None, None), (False, None), "not_found"),
        ((False, None), (None, None), "not_found"),
        ((None, None), (None, "timeout"), "error"),
    ],
)
def test_a_node_on_two_routes_keeps_its_most_telling_status(tmp_path, first, second, kept):
    path = write(
        tmp_path,
        path_row(0, 0, 0, False),
        path_row(7, 0, 1, first[0], error=first[1]),
        path_row(0, 1, 0, False),
        path_row(7, 1, 1, second[0], error=second[1]),
    )
    assert read_answers(path).status == {0: "not_found", 7: kept}


def test_routes_are_grouped_by_route_in_step_order_and_start_at_the_first(tmp_path):
    # Rows of two routes interleaved and out of step order; a row without "route" is route 0. Path rows
    # have a hop too, but the start is a near query's hop 0 only.
    rows = [path_row(9, 1, 2, True), {k: v for k, v in path_row(1, 0, 0, False).items() if k != "route"}]
    rows += [path_row(5, 0, 1, False), path_row(2, 1, 0, False), path_row(6, 1, 1, False)]
    summaries = [{"route_summary": {"route": r, "verdict": "found"}} for r in (0, 1)]
    answers = read_answers(write(tmp_path, *rows, *summaries))
    assert answers.routes == [[1, 5], [2, 6, 9]]
    assert answers.start == 1  # no hop-0 near row: the first route's first node
    assert answers.status == {1: "not_found", 2: "not_found", 5: "not_found", 6: "not_found", 9: "found"}


def test_route_summaries_and_blank_lines_are_skipped(tmp_path):
    path = write(
        tmp_path,
        {"route_summary": {"route": 0, "nodes": [0, 1], "verdict": "not found"}},
        near_row(0, 0, False),
        raw="\n   \n",
    )
    assert read_answers(path) == Answers({0: "not_found"}, 0, [])


@pytest.mark.parametrize("line", ["7", '["a", "list"]', '{"something": "else"}', '"node"', "null"])
def test_a_line_that_is_not_an_answer_is_refused(tmp_path, line):
    # A file of bare numbers (or any JSON that is not a node row or a route summary) is not answers.
    path = write(tmp_path, near_row(0, 0, True), raw=line + "\n")
    with pytest.raises(InputError) as err:
        read_answers(path)
    assert str(err.value) == (
        f"{path} line 2 is not a query answer (a JSON object with a node); give the JSON-lines answers of "
        "query-near/query-path"
    )


def test_a_file_without_answers_is_refused(tmp_path):
    for path in (write(tmp_path), write(tmp_path, {"route_summary": {"route": 0}}, raw="\n")):
        with pytest.raises(InputError) as err:
            read_answers(path)
        assert str(err.value) == (f"{path} holds no answers; give the JSON-lines answers of query-near/query-path")


def test_answers_of_another_store_are_refused(tmp_path):
    ours, theirs = "a" * 32, "b" * 32
    rows = [{**near_row(0, 0, True), "store_id": ours}, {**near_row(1, 1, False), "store_id": theirs}]
    path = write(tmp_path, *rows)
    with pytest.raises(InputError) as err:
        read_answers(path, store_id=ours)
    assert err.value.param == "answers"
    assert str(err.value) == (
        f"{path} line 2 is an answer about store {theirs}, not this store ({ours}): draw it on the store it "
        "was asked of"
    )
    # The store's own answers, and lines without an id (asked of a store built before ids), are drawn.
    same = write(tmp_path, rows[0], near_row(1, 1, False))
    assert read_answers(same, store_id=ours) == Answers({0: "found", 1: "not_found"}, 0, [])
    assert read_answers(path).status == {0: "found", 1: "not_found"}  # no store given: not checked


def test_a_line_that_is_not_json_names_the_file_and_line(tmp_path):
    path = write(tmp_path, near_row(0, 0, True), raw="node 1: found\n")
    with pytest.raises(InputError) as err:
        read_answers(path)
    assert str(err.value) == f"{path} line 2 is not JSON; give the JSON-lines answers of query-near/query-path"


@pytest.mark.parametrize(
    "row", [{"node": "seven", "found": True}, {"node": 1, "step": None}, {"node": 1, "step": 0, "route": "a"}]
)
def test_a_node_row_with_ids_that_are_not_integers(tmp_path, row):
    path = write(tmp_path, near_row(0, 0, True), row)
    with pytest.raises(InputError) as err:
        read_answers(path)
    assert str(err.value) == f"{path} line 2 is not a query answer: its node, step and route must be integers"


def test_a_missing_or_binary_file(tmp_path):
    with pytest.raises(InputError) as err:
        read_answers(tmp_path / "none.jsonl")
    assert str(err.value) == (
        f"cannot read answers file {tmp_path / 'none.jsonl'}: No such file or directory; "
        "give the JSON-lines answers of query-near/query-path"
    )
    binary = tmp_path / "map.png"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(InputError) as err:
        read_answers(binary)
    assert str(err.value) == (
        f"cannot read answers file {binary}: not UTF-8 text; give the JSON-lines answers of query-near/query-path"
    )


def found_row(node, hop, *detections):
    return {**near_row(node, hop, True), "detections": [{"label": "gas cylinder", "position": d} for d in detections]}


def test_the_things_found_are_the_yes_rows_detections_merged(tmp_path):
    # Nodes 1 and 2 see the same cylinder (0.2 m apart: one object); a no-row's detection is not drawn;
    # a detection without a position is left out.
    bad = {"label": "gas cylinder", "position": [1.0, "x", 0.0]}
    no = {**near_row(3, 2, False), "detections": [{"label": "gas cylinder", "position": [9.0, 9.0, 0.0]}]}
    path = write(tmp_path, found_row(1, 0, [5.0, 5.6, 0.2]), found_row(2, 1, [5.2, 5.6, 0.2]), no)
    (obj,) = read_answers(path).found
    assert (obj.label, obj.x, obj.y, obj.nodes) == ("gas cylinder", 5.0, 5.6, (1, 2))
    path = write(tmp_path, {**found_row(1, 0, [5.0, 5.6, 0.2]), "detections": [bad]})
    assert read_answers(path).found == ()


def test_an_aggregate_line_gives_the_things_found_as_merged(tmp_path):
    # query-all's last line: its objects are drawn as they are (no hop: no start).
    obj = {"label": "person", "position": [11.7, -1.0, -0.3], "size": None, "nodes": [3, 6], "confidence": None}
    rows = [{"node": 6, "found": True, "answer": "..."}, {"aggregate": {"count": 1, "objects": [obj]}}]
    answers = read_answers(write(tmp_path, *rows))
    assert answers.status == {6: "found"} and answers.start is None
    assert [(f.label, f.x, f.y, f.nodes) for f in answers.found] == [("person", 11.7, -1.0, (3, 6))]
