"""yamlio: a user's YAML file (config, question set) that cannot be read or parsed is one line naming it."""

import pytest

from datagraph_cli.errors import InputError
from datagraph_cli.eval.questions import load_questions
from datagraph_cli.yamlio import read_yaml


def test_a_syntax_error_names_the_file_the_problem_and_where(tmp_path):
    bad = tmp_path / "q.yaml"
    bad.write_text("- wording: any fire?\n  labels: [fire\n")
    with pytest.raises(InputError) as err:
        load_questions(bad)
    message = str(err.value)
    assert message.startswith(f"question set {bad} is not YAML: ") and "(line 3, column 1)" in message
    assert "\n" not in message and err.value.param == "questions"


def test_an_unreadable_or_missing_file_is_one_line(tmp_path):
    (tmp_path / "latin1.yaml").write_bytes(b"a: \xe9\n")
    with pytest.raises(InputError, match=r"^cannot read the config file .*latin1\.yaml: "):
        read_yaml(tmp_path / "latin1.yaml", "config file")
    with pytest.raises(InputError, match=r"^no question set .*none\.yaml: give a YAML or JSON file"):
        load_questions(tmp_path / "none.yaml")
    assert read_yaml(_empty(tmp_path), "config file") is None


def _empty(folder):
    path = folder / "empty.yaml"
    path.write_text("")
    return path
