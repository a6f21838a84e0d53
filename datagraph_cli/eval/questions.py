"""Question sets for eval: a YAML or JSON file, or the default set made from a scene's labels.

A question set is a list of questions (or ``{"questions": [...]}``), each::

    - wording: "is there a person lying on the floor?"   # what is asked, word for word
      labels: [person_lying]       # the scene labels it is about: a node's truth is whether it sees one
      kind: near                   # near | path | count | node
      start: 0                     # near: the start node (default: the lowest id)
      route: [0, 1, 3]             # path: the route itself, or
      from: 0                      #       from/to: the K shortest routes (K = routes, default 1);
      to: 7                        #       neither: from the lowest id to up to 8 dead ends
      routes: 1
      topic: person lying          # optional: questions of one topic are summed up together
      id: person-1                 # optional: a name for the row (default: topic-number)

Every question is scored node by node (found against what each node sees); ``near`` adds the stop-on-found
run from ``start``, ``path`` the verdict per route, ``count`` the building-wide count (query-all).

The default set asks what a responder asks about, for the labels the scene has, each in a few
wordings (``TOPICS``).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from datagraph_cli.errors import InputError
from datagraph_cli.yamlio import read_yaml

Kind = Literal["near", "path", "count", "node"]


class Question(BaseModel):
    """One question of a set (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    wording: str = Field(min_length=1, max_length=2000)
    labels: list[str] = Field(min_length=1)
    kind: Kind = "node"
    start: int | None = Field(default=None, ge=0)
    route: list[int] | None = Field(default=None, min_length=2)
    source: int | None = Field(default=None, alias="from", ge=0)
    target: int | None = Field(default=None, alias="to", ge=0)
    routes: int = Field(default=1, ge=1, le=20)
    topic: str | None = None
    id: str | None = None

    @field_validator("wording")
    @classmethod
    def _not_blank(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("the wording is blank")
        return v


TOPICS: list[tuple[str, list[str], Kind, list[str]]] = [
    (
        "person lying",
        ["person_lying"],
        "near",
        ["is there a person lying on the floor?", "is someone lying on the ground?", "any casualties lying down?"],
    ),
    (
        "person standing",
        ["person_standing"],
        "near",
        ["is there a person standing here?", "is someone standing upright?"],
    ),
    (
        "gas cylinders",
        ["gas_cylinder"],
        "count",
        ["how many gas cylinders are there?", "count the gas cylinders"],
    ),
    ("barrels", ["barrel"], "count", ["how many barrels are there?", "what is the number of barrels?"]),
    ("crates", ["crate"], "count", ["how many crates are there?", "count the crates"]),
    ("blocked passage", ["blockage"], "path", ["is the way blocked?", "is the passage obstructed?"]),
]
"""(topic, labels, kind, wordings) of the default set: the things a responder asks about. A count
question is worded as one (how many, count, number of: what query-all counts by)."""


def default_questions(labels: Iterable[str]) -> list[Question]:
    """The default set for these labels (eval gives the labels some node sees: a question about a
    thing the datagraph never saw measures nothing): every topic whose labels it has, every wording."""
    have = set(labels)
    out = []
    for topic, topic_labels, kind, wordings in TOPICS:
        if have.intersection(topic_labels):
            for k, wording in enumerate(wordings, start=1):
                out.append(Question(wording=wording, labels=topic_labels, kind=kind, topic=topic, id=f"{topic}-{k}"))
    return out


def parse_questions(doc: Any, source: str = "the question set") -> list[Question]:
    """Questions from a parsed YAML/JSON document: a list, or an object with a ``questions`` list."""
    items = doc.get("questions") if isinstance(doc, dict) else doc
    if not isinstance(items, list) or not items:
        raise InputError(
            f"{source} holds no questions: give a list of questions (or {{questions: [...]}}), "
            "each with a wording, labels and a kind",
            param="questions",
        )
    out = []
    for i, item in enumerate(items):
        try:
            q = Question.model_validate(item)
        except ValidationError as exc:
            e = exc.errors()[0]
            where = ".".join(map(str, e["loc"])) or "question"
            raise InputError(f"{source}: question {i + 1}: {where}: {e['msg']}", param="questions") from None
        out.append(q)
    return named(out)


def load_questions(path: str | Path) -> list[Question]:
    """A question set from a YAML or JSON file (YAML reads both)."""
    path = Path(path)
    missing = f"no question set {path}: give a YAML or JSON file of questions"
    doc = read_yaml(path, "question set", param="questions", missing=missing)
    return parse_questions(doc, str(path))


def named(questions: list[Question]) -> list[Question]:
    """Give every question a topic (its labels) and a unique id (topic-number) where it has none."""
    counts: dict[str, int] = {}
    out = []
    seen: set[str] = set()
    for q in questions:
        topic = q.topic or ", ".join(q.labels)
        counts[topic] = counts.get(topic, 0) + 1
        qid = q.id or f"{topic}-{counts[topic]}"
        if qid in seen:
            raise InputError(f"two questions have the id {qid!r}: give each its own id", param="questions")
        seen.add(qid)
        out.append(q.model_copy(update={"topic": topic, "id": qid}))
    return out


def check_against(questions: list[Question], labels: set[str], nodes: Iterable[int]) -> None:
    """Every label a question is about is in the scene; every node it names is in the store."""
    ids = set(nodes)
    for q in questions:
        unknown = [lab for lab in q.labels if lab not in labels]
        if unknown:
            raise InputError(
                f"question {q.id!r} is about {', '.join(map(repr, unknown))}, which the scene does not have; "
                f"its labels are: {', '.join(sorted(labels))}",
                param="questions",
            )
        named_nodes = [n for n in [q.start, q.source, q.target, *(q.route or [])] if n is not None]
        missing = sorted({n for n in named_nodes if n not in ids})
        if missing:
            raise InputError(
                f"question {q.id!r} names node(s) {', '.join(map(str, missing))}, which the store does not have",
                param="questions",
            )
        if q.kind == "path" and q.route is None and (q.source is None) != (q.target is None):
            raise InputError(f"question {q.id!r}: give both `from` and `to`, or a `route`", param="questions")
