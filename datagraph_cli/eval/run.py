"""``evaluate``: put a question set to a store with a backend and score every answer against the truth.

For each question, in the set's order:

1. ``near``: the stop-on-found query from its start (first, so that its calls are those a cold run
   makes; the answers it gets are cached and reused below);
2. every node is asked: ``count`` questions through query-all (its answers are also the node-level
   ones, and its aggregate is the count, scored against the objects the datagraph covers), the others
   by query-near from the lowest id of each connected component, no early stop; found is scored node
   by node against what each node sees;
3. ``path``: the route, or the K shortest routes ``from`` -> ``to``, or (neither given) the routes
   from the lowest id to up to ``DEFAULT_ROUTES`` dead ends; the verdict per route.

Everything is asked through the library's queries with the caller's ``Asking`` (backend, cache,
concurrency), so eval measures exactly what ``query-near`` / ``query-path`` / ``query-all`` answer.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import networkx as nx

from datagraph_cli.ask.engine import QueryResult, QueryRun, QueryStats
from datagraph_cli.ask.queries import Asking, query_all, query_near, query_path, route_verdicts
from datagraph_cli.errors import InputError
from datagraph_cli.eval.coverage import ImageCoverage, image_coverage
from datagraph_cli.eval.questions import Question, check_against, default_questions
from datagraph_cli.eval.score import (
    CountScore,
    NearScore,
    NodeScore,
    PathScore,
    score_count,
    score_near,
    score_nodes,
    score_path,
)
from datagraph_cli.eval.truth import Truth, load_truth, read_scene
from datagraph_cli.formats.report import EvalReportFile
from datagraph_cli.graph.ids import format_ids
from datagraph_cli.graph.store import Store
from datagraph_cli.graph.traverse import plan_near

UNKNOWN_TEXT = 160  # characters of an unknown answer quoted as the reason in a shortfall


@dataclass
class Cost:
    calls: int = 0
    cache_hits: int = 0
    estimated_tokens: int = 0
    seconds: float = 0.0

    def add(self, stats: QueryStats, results: list[QueryResult]) -> None:
        """A run's calls and cache hits, and the estimated tokens of the answers it did not have cached."""
        self.calls += stats.calls
        self.cache_hits += stats.cache_hits
        for r in results:
            tokens = r.details.get("estimated_input_tokens") if not r.cached else None
            if isinstance(tokens, (int, float)) and not isinstance(tokens, bool):
                self.estimated_tokens += int(tokens)

    def to_json(self) -> dict[str, Any]:
        return {
            "calls": self.calls,
            "cache_hits": self.cache_hits,
            "estimated_tokens": self.estimated_tokens,
            "seconds": round(self.seconds, 3),
        }


@dataclass
class QuestionResult:
    """One question's scores, its cost, and the nodes where it went wrong."""

    question: Question
    node: NodeScore
    node_seen_whole: NodeScore = field(default_factory=NodeScore)  # the nodes that see it only in part excused
    near: NearScore | None = None
    path: PathScore | None = None
    count: CountScore | None = None
    cost: Cost = field(default_factory=Cost)
    false_positive_nodes: list[int] = field(default_factory=list)
    missed_nodes: list[int] = field(default_factory=list)
    missed_in_part_nodes: list[int] = field(default_factory=list)  # of those, the nodes that see it only in part
    unknown_example: str | None = None
    false_positive_example: str | None = None  # the first yes at a node that sees none, as answered
    missed_example: str | None = None  # the answer of the first node that sees one and did not say yes

    def to_json(self) -> dict[str, Any]:
        q = self.question
        return {
            "id": q.id,
            "topic": q.topic,
            "kind": q.kind,
            "wording": q.wording,
            "labels": q.labels,
            "node": self.node.to_json(),
            "node_seen_whole": self.node_seen_whole.to_json(),
            "false_positive_nodes": self.false_positive_nodes,
            "missed_nodes": self.missed_nodes,
            "missed_in_part_nodes": self.missed_in_part_nodes,
            "near": None if self.near is None else self.near.to_json(),
            "path": None if self.path is None else self.path.to_json(),
            "count": None if self.count is None else self.count.to_json(),
            "cost": self.cost.to_json(),
        }


@dataclass
class EvalReport:
    """Everything eval measured; ``to_json`` is the ``--json`` object."""

    store: Store
    truth: Truth
    backend: str
    model: str
    questions: list[QuestionResult]
    cost: Cost
    image_coverage: ImageCoverage | None = None  # a store with keyframes of a simulate --camera log

    def topics(self) -> list[dict[str, Any]]:
        """The questions summed up per topic (its wordings together)."""
        out: dict[str, dict[str, Any]] = {}
        for r in self.questions:
            t = out.setdefault(
                r.question.topic or "",
                {"topic": r.question.topic, "labels": r.question.labels, "questions": [], "rows": []},
            )
            t["questions"].append(r.question.id)
            t["rows"].append(r)
        return [{k: v for k, v in t.items() if k != "rows"} | _summary(t["rows"]) for t in out.values()]

    def overall(self) -> dict[str, Any]:
        return _summary(self.questions)

    def shortfalls(self, target: float = 0.9) -> list[dict[str, Any]]:
        """The questions whose F1, hit or verdicts fell short, each with what went wrong."""
        out = []
        for r in self.questions:
            why = []
            f1, precision = r.node.f1, r.node.precision
            if (f1 is not None and f1 < target) or (precision is not None and precision < target):
                if r.missed_nodes:
                    said = f" (node {r.missed_nodes[0]}: {r.missed_example!r})" if r.missed_example else ""
                    part = len(r.missed_in_part_nodes)
                    part_said = f", {part} of them see it only in part" if part else ""
                    why.append(f"missed at node(s) {format_ids(r.missed_nodes, 8)} that see one{part_said}{said}")
                if r.false_positive_nodes:
                    said = f", e.g. {r.false_positive_example!r}" if r.false_positive_example else ""
                    why.append(f"said yes at node(s) {format_ids(r.false_positive_nodes, 8)} that see none{said}")
            if r.node.unknown and r.unknown_example:
                why.append(f"{r.node.unknown} unknown answer(s), e.g. {r.unknown_example!r}")
            if r.near is not None and r.near.hit is False:
                where = f"node {r.near.stopped_at}" if r.near.stopped_at is not None else "no node"
                why.append(
                    f"stop-on-found stopped at {where}, the first node that sees one is node {r.near.nearest_node}"
                )
            if r.path is not None and r.path.accuracy is not None and r.path.accuracy < 1.0:
                wrong = [x for x in r.path.routes if x["verdict"] != x["truth"]]
                why.append("; ".join(f"route {x['route']}: {x['verdict']} (truth {x['truth']})" for x in wrong))
            if r.count is not None and (r.count.relative_error or 0) > 0.1:
                why.append(f"counted {r.count.counted} of {r.count.true_count}")
            if r.count is not None and r.count.duplicates:
                why.append(f"{r.count.duplicates} duplicate detection(s)")
            if why:
                out.append({"id": r.question.id, "f1": None if f1 is None else round(f1, 4), "why": why})
        return out

    def to_json(self) -> dict[str, Any]:
        """The ``--json`` object, checked against its format (``formats.report``)."""
        t = self.truth
        return EvalReportFile.model_validate(
            {
                "store": str(self.store.root),
                "store_id": self.store.store_id,
                "scene": str(t.scene_path),
                "gt": str(t.gt_path),
                "alignment": {"residual_m": round(t.residual_m, 4), "pairs": t.pairs, "log_checked": t.log_checked},
                "backend": self.backend,
                "model": self.model,
                "nodes": len(self.store.nodes),
                "overall": self.overall(),
                "topics": self.topics(),
                "questions": [r.to_json() for r in self.questions],
                "shortfalls": self.shortfalls(),
                "cost": self.cost.to_json(),
                "warnings": list(t.warnings),
                "image_coverage": None if self.image_coverage is None else self.image_coverage.to_json(),
            }
        ).to_json()


def _mean(values: list[float]) -> float | None:
    return round(sum(values) / len(values), 4) if values else None


def _summary(rows: list[QuestionResult]) -> dict[str, Any]:
    """Node scores summed over the rows (micro average), near hit rate, path accuracy, count errors."""
    node = sum((r.node for r in rows), NodeScore())
    whole = sum((r.node_seen_whole for r in rows), NodeScore())
    near = [r.near for r in rows if r.near is not None]
    with_target = [n for n in near if n.hit is not None]
    routes = [x for r in rows if r.path is not None for x in r.path.routes]
    counts = [r.count for r in rows if r.count is not None]
    return {
        "node": node.to_json(),
        "node_seen_whole": whole.to_json(),
        "near": {
            "runs": len(near),
            "hits": sum(1 for n in with_target if n.hit),
            "hit_rate": _mean([1.0 if n.hit else 0.0 for n in with_target]),
            "false_alarms": sum(1 for n in near if n.false_alarm),
            "asked_fraction": _mean([n.asked / n.nodes_total for n in near if n.nodes_total]),
            "calls_fraction": _mean([n.calls / n.nodes_total for n in near if n.nodes_total]),
            "travel_ratio": _mean(
                [n.travel_m / n.nearest_m for n in near if n.hit and n.travel_m is not None and n.nearest_m]
            ),
        },
        "path": {
            "routes": len(routes),
            "correct": sum(1 for x in routes if x["verdict"] == x["truth"]),
            "accuracy": _mean([1.0 if x["verdict"] == x["truth"] else 0.0 for x in routes]),
        },
        "count": {
            "questions": len(counts),
            "count_error": _mean([float(c.count_error) for c in counts]),
            "relative_error": _mean([c.relative_error for c in counts if c.relative_error is not None]),
            "duplicates": sum(c.duplicates for c in counts),
            "position_error_m": _mean([c.position_error_m for c in counts if c.position_error_m is not None]),
        },
    }


def _drain(run: QueryRun) -> list[QueryResult]:
    with run:
        return list(run)


def _first_node(store: Store) -> int:
    return min(store.nodes)


def _components(store: Store) -> list[int]:
    """The lowest node id of every connected component, in id order."""
    return sorted(min(c) for c in nx.connected_components(store.graph))


DEFAULT_ROUTES = 8
"""Routes a path question without one asks along: from the first node to this many dead ends."""


def _default_targets(store: Store, start: int) -> list[int]:
    """The dead ends (nodes of one edge) reachable from ``start``, at most ``DEFAULT_ROUTES`` spread
    over them in id order; a graph without dead ends: the node farthest from ``start``."""
    plan = plan_near(store.graph, start, order="metric")
    reach = {v.node for v in plan.visits} - {start}
    ends = sorted(n for n in reach if store.graph.degree(n) == 1)
    if not ends:
        return [max(plan.visits, key=lambda v: (v.distance_m, -v.node)).node] if reach else []
    step = max(1, -(-len(ends) // DEFAULT_ROUTES))
    return ends[::step][:DEFAULT_ROUTES]


def _ask_near(store: Store, q: Question, asking: Asking, truth: Truth, cost: Cost) -> NearScore:
    """The stop-on-found run from the question's start, scored."""
    start = q.start if q.start is not None else _first_node(store)
    run, plan = query_near(store, q.wording, asking, node=start, stop_on_found=True)
    results = _drain(run)
    cost.add(run.stats, results)
    yes = results[-1] if results and results[-1].found is True else None
    return score_near(
        start,
        None if yes is None else (yes.node, yes.distance_m),
        {v.node: v.distance_m for v in plan.visits},
        asked=len(results),
        nodes_total=len(store.nodes),
        calls=run.stats.calls,
        truth=truth,
        labels=q.labels,
        detections=[] if yes is None else [d.position for d in yes.detections],
    )


def _ask_every_node(store: Store, q: Question, asking: Asking, cost: Cost) -> list[QueryResult]:
    """Every node's answer: query-near from the lowest id of each component, no early stop."""
    out = []
    for root in _components(store):
        run, _ = query_near(store, q.wording, asking, node=root)
        results = _drain(run)
        cost.add(run.stats, results)
        out += results
    return out


def _ask_count(
    store: Store, q: Question, asking: Asking, truth: Truth, cost: Cost
) -> tuple[list[QueryResult], CountScore]:
    """query-all over every node: its answers (the node-level ones too) and the count, scored."""
    result = query_all(store, q.wording, asking, aggregate="count")
    cost.add(result.stats, result.answers)
    return result.answers, score_count(result.aggregate.to_json(), truth, q.labels)


def _ask_path(store: Store, q: Question, asking: Asking, truth: Truth, cost: Cost) -> PathScore:
    """The question's route, or its K routes from -> to, or routes to the dead ends; verdicts scored."""
    if q.route is not None:
        asks: list[dict[str, Any]] = [{"path": q.route}]
    elif q.source is not None and q.target is not None:
        asks = [{"source": q.source, "target": q.target, "routes": q.routes}]
    else:
        source = q.source if q.source is not None else _first_node(store)
        asks = [{"source": source, "target": t} for t in _default_targets(store, source)]
    verdicts: list[dict[str, Any]] = []
    for how in asks:
        run, plan = query_path(store, q.wording, asking, **how)
        results = _drain(run)
        cost.add(run.stats, results)
        verdicts += [v | {"route": len(verdicts) + k} for k, v in enumerate(route_verdicts(plan, results))]
    return score_path(verdicts, truth, q.labels)


def _score_answers(results: list[QueryResult], truth: Truth, q: Question) -> dict[str, Any]:
    """The node-level score of every node's answer, the nodes where it went wrong, and an example
    answer of each kind of mistake (the backend's own words)."""
    answers = {r.node: r.found for r in results}
    texts = {r.node: " ".join((r.error or r.answer).split())[:UNKNOWN_TEXT] for r in results}  # one line each
    fp = sorted(n for n, f in answers.items() if f is True and truth.node_truth(n, q.labels) is False)
    missed = sorted(n for n, f in answers.items() if f is not True and truth.node_truth(n, q.labels) is True)
    unknown = sorted(n for n, f in answers.items() if f is None)
    return {
        "node": score_nodes(sorted(answers.items()), truth, q.labels),
        "node_seen_whole": score_nodes(sorted(answers.items()), truth, q.labels, whole=True),
        "false_positive_nodes": fp,
        "missed_nodes": missed,
        "missed_in_part_nodes": [n for n in missed if truth.seen_in_part(n, q.labels)],
        "unknown_example": texts[unknown[0]] if unknown else None,
        "false_positive_example": texts[fp[0]] if fp else None,
        "missed_example": texts[missed[0]] if missed else None,
    }


def evaluate(
    store: Store,
    asking: Asking,
    questions: list[Question] | None = None,
    *,
    scene: Any = None,
    gt: Any = None,
    truth: Truth | None = None,
    on_question: Callable[[QuestionResult], None] | None = None,
) -> EvalReport:
    """Ask every question of the set (default: ``default_questions`` of the labels some node sees) and
    score it against the store's ground truth (``scene``/``gt`` files, see ``eval.truth.load_truth``).

    Bad input (no scene, another log's scene, a label the scene lacks, an unknown node) raises
    InputError before anything is asked; a backend failure raises LMMError."""
    truth = truth if truth is not None else load_truth(store, scene, gt)
    qs = questions if questions is not None else default_questions(truth.seen_labels)
    if not qs:
        raise InputError(
            "no node sees any of the things the default question set asks about: give `questions`",
            param="questions",
        )
    check_against(qs, truth.labels, store.nodes)
    total = Cost()
    out = []
    started = time.perf_counter()
    for q in qs:
        t0 = time.perf_counter()
        cost = Cost()
        near = _ask_near(store, q, asking, truth, cost) if q.kind == "near" else None
        count = None
        if q.kind == "count":
            results, count = _ask_count(store, q, asking, truth, cost)
        else:
            results = _ask_every_node(store, q, asking, cost)
        path = _ask_path(store, q, asking, truth, cost) if q.kind == "path" else None
        cost.seconds = time.perf_counter() - t0
        scored = _score_answers(results, truth, q)
        row = QuestionResult(q, near=near, path=path, count=count, cost=cost, **scored)
        total.calls += cost.calls
        total.cache_hits += cost.cache_hits
        total.estimated_tokens += cost.estimated_tokens
        out.append(row)
        if on_question is not None:
            on_question(row)
    total.seconds = time.perf_counter() - started
    coverage = image_coverage(store, truth, read_scene(truth.scene_path))
    return EvalReport(store, truth, asking.backend.name, asking.backend.model, out, total, coverage)
