"""Reference backends for eval: what perfect perception, and what saying the same thing everywhere,
score on a store. They answer from the simulator's ground truth, so they exist for ``eval`` alone
(``datagraph eval --lmm oracle``) and are never offered to a mission query.

* ``oracle``: perfect perception. Yes at a node exactly when an object with the question's labels
  has at least ``SEEN_POINTS`` of the node's snapshot points in its box (``Truth.seen_by``), with a
  detection at each such object's true centre and size, carried into the store's frame by the
  whole trajectory's alignment: every node reports one object at one place, so a count merges
  exactly what was seen and counts it once. Its scores
  show what the datagraph itself allows (its places, snapshots, merging); a real model's, against
  it, what the model adds or loses.
* ``always-yes``, ``always-no``: the floor a score must beat. Always-yes has a known precision (the
  share of nodes that see such an object) and stops at the start node; always-no finds nothing.

The labels of a question come from the eval's question set: the oracle answers a wording it was not
given with ``found`` null.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

from datagraph_cli.eval.questions import Question
from datagraph_cli.eval.truth import Truth
from datagraph_cli.types import Answer, Detection, NodeSnapshot

REFERENCE_BACKENDS = ("oracle", "always-yes", "always-no")


class OracleBackend:
    """Perfect perception from the scene (see the module docstring)."""

    name = "oracle"
    prompt_version = "oracle-1"

    def __init__(self, truth: Truth, questions: Iterable[Question]) -> None:
        self.truth = truth
        self.labels = {q.wording: list(q.labels) for q in questions}
        scene = hashlib.sha256(truth.scene_path.read_bytes()).hexdigest()[:12] if truth.scene_path.is_file() else ""
        self.model = f"scene {scene}"  # another scene is another model: the answer cache keeps them apart

    def answer(self, snapshot: NodeSnapshot, question: str) -> Answer:
        labels = self.labels.get(question)
        if labels is None:
            return Answer("not a question of the eval's set: the oracle knows only those", None, self.name, self.model)
        node = snapshot.node_id
        seen = self.truth.seen_by(node, labels)
        counts = self.truth.points_in.get(node, {})
        detections = [
            Detection(
                o.label,
                [float(v) for v in self.truth.to_odometry_frame(o.center)],
                sorted(o.size[:2], reverse=True) + [o.size[2]],
                1.0,
                f"ground truth: {counts.get(o.index, 0)} of this node's points in its box",
            )
            for o in seen
        ]
        if not seen:
            return Answer(f"no {' or '.join(labels)} in this node's snapshot", False, self.name, self.model)
        names = ", ".join(f"{d.label} at ({d.position[0]:.2f}, {d.position[1]:.2f})" for d in detections)
        return Answer(f"yes: {names}", True, self.name, self.model, detections=detections)


class ConstantBackend:
    """The same answer at every node: ``always-yes`` or ``always-no``."""

    prompt_version = "1"
    model = "constant"

    def __init__(self, found: bool) -> None:
        self.found = found
        self.name = "always-yes" if found else "always-no"

    def answer(self, snapshot: NodeSnapshot, question: str) -> Answer:
        return Answer("yes" if self.found else "no", self.found, self.name, self.model)


def reference_backend(name: str, truth: Truth, questions: Iterable[Question]) -> OracleBackend | ConstantBackend:
    """One of ``REFERENCE_BACKENDS`` for this truth and question set."""
    if name == "oracle":
        return OracleBackend(truth, questions)
    if name in ("always-yes", "always-no"):
        return ConstantBackend(name == "always-yes")
    raise ValueError(f"not a reference backend: {name!r}")
