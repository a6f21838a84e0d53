"""The query API: the paper's Algorithm 1 (query-near) and Algorithm 2 (query-path) over a store, and
``query_all``: one question to every node (or a selection), the answers aggregated (``ask.aggregate``).

``query_near`` plans the visits outward from a start node (``graph.traverse.plan_near``) and
``query_path`` along a path or the K shortest routes between two nodes; both hand the visits to the
query engine (``ask.engine``: concurrency, traversal order, early stop) with the store's snapshot
loader, its answer cache (``ask.cache``) and, for a backend that prepares its payloads, the store's
payloads (``ask.prepare``). ``Asking`` says how to ask; ``route_verdicts`` sums a path query up per
route. The CLI prints what these return::

    from datagraph_cli import load_store
    from datagraph_cli.ask.queries import Asking, query_near
    from datagraph_cli.backends.builtin import BuiltinBackend
    store = load_store("building.datagraph")
    run, plan = query_near(store, "is there a person lying on the floor?", Asking(BuiltinBackend()), node=0)
    for result in run:
        print(result.node, result.found, result.answer)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from datagraph_cli.ask.aggregate import (
    MERGE_RADIUS,
    Aggregate,
    AggregateMode,
    aggregate_answers,
    check_merge_radius,
    check_mode,
)
from datagraph_cli.ask.cache import AnswerCache, open_cache
from datagraph_cli.ask.engine import QueryResult, QueryRun, QueryStats, run_query
from datagraph_cli.ask.prepare import PayloadWorkers, StorePayloads, default_payload_workers, view_write_error
from datagraph_cli.backends.base import Backend, Prepared, PreparingBackend
from datagraph_cli.errors import InputError
from datagraph_cli.graph.store import Store
from datagraph_cli.graph.traverse import (
    NearPlan,
    check_near_options,
    check_node,
    check_path,
    k_routes,
    nearest_node,
    plan_all,
    plan_near,
    route_visits,
    shortest_path,
)
from datagraph_cli.types import NodeSnapshot, Visit

__all__ = [
    "AllPlan",
    "AllResult",
    "Asking",
    "all_aggregate",
    "PathPlan",
    "open_cache",
    "query_all",
    "query_all_run",
    "query_near",
    "query_path",
    "route_verdicts",
    "start_node",
]


@dataclass
class PathPlan:
    """The routes a path query asks along (one for --path / --from --to, K for --routes)."""

    routes: list[list[int]]
    lengths_m: list[float]
    requested: int = 1
    exhausted: bool = False


@dataclass
class Asking:
    """How to ask: the backend, the cache, parallel calls, and where to keep the images sent.

    ``save_views``: a folder for the views of each node asked (a preparing backend's: exactly the PNG
    bytes sent; otherwise rendered at ``image_size``). ``payload_workers``: processes that make a
    preparing backend's payloads beside the query's own threads while the store's payloads are not
    cached (``ask.prepare.PayloadWorkers``); None: one per CPU core but one, and none at concurrency 1.
    They need the cache. ``close()`` stops them (they also stop when the process exits)."""

    backend: Backend
    cache: AnswerCache | None = None
    concurrency: int = 4
    save_views: Path | None = None
    image_size: int = 512
    on_result: Callable[[QueryResult], None] | None = None
    payload_workers: int | None = None
    _workers: dict[str, PayloadWorkers] = field(default_factory=dict, init=False, repr=False)

    def start_payload_workers(self, store: Store, wait: float | None = None) -> PayloadWorkers | None:
        """Start the store's payload workers now instead of on the second payload the cache lacks
        (``wait``: seconds for one to be up). None when this asking uses none: a backend that does
        not prepare, no cache, or no workers asked for."""
        workers = self._workers_for(store)
        if workers is not None:
            workers.start(wait)
        return workers

    def _workers_for(self, store: Store) -> PayloadWorkers | None:
        """The store's payload workers (one set per store, started on demand), or None."""
        backend = self.backend
        count = default_payload_workers(self.concurrency) if self.payload_workers is None else self.payload_workers
        if count <= 0 or self.cache is None or not isinstance(backend, PreparingBackend):
            return None
        root = str(store.root)
        if root not in self._workers:
            self._workers[root] = PayloadWorkers(root, count, backend)
        return self._workers[root]

    def close(self) -> None:
        """Stop the payload worker processes (if any were started)."""
        for workers in self._workers.values():
            workers.close()
        self._workers.clear()


def _loader(store: Store, asking: Asking) -> Callable[[int], NodeSnapshot]:
    """Snapshot loading; with ``save_views`` and a backend that sends no images of its own (builtin),
    the views are rendered here (a preparing backend's are saved by ``StorePayloads``)."""
    if asking.save_views is None or isinstance(asking.backend, PreparingBackend):
        return store.snapshot
    folder = Path(asking.save_views)
    folder.mkdir(exist_ok=True)

    def load(node_id: int) -> NodeSnapshot:
        from datagraph_cli.render.views import render_node_views

        snap = store.snapshot(node_id)
        for name, img in render_node_views(snap.points, snap.position, snap.orientation, size=asking.image_size):
            path = folder / f"node{node_id:05d}_{name}.png"
            try:
                img.save(path)
            except OSError as exc:
                raise view_write_error(exc, path) from None
        return snap

    return load


def _payloads(store: Store, asking: Asking) -> Callable[[NodeSnapshot], Prepared] | None:
    """A preparing backend's payloads on this store (cache, worker processes, saved views)."""
    backend = asking.backend
    if not isinstance(backend, PreparingBackend):
        return None
    return StorePayloads(backend, asking.cache, asking._workers_for(store), asking.save_views).get


def _run(store: Store, question: str, asking: Asking, visits: Sequence[Visit], stop_on_found: bool) -> QueryRun:
    if asking.cache is not None:
        asking.cache.check()  # a file that is not an answer cache: said before anything is asked
    return run_query(
        visits,
        _loader(store, asking),
        asking.backend,
        question,
        cache=asking.cache,
        concurrency=asking.concurrency,
        stop_on_found=stop_on_found,
        on_result=asking.on_result,
        payloads=_payloads(store, asking),
        node_details={n: {"degraded": True} for n in store.degraded_nodes()},
    )


def start_node(store: Store, node: int | None, near: Sequence[float] | None) -> int:
    """--node ID, or the node nearest to --near X,Y[,Z]; exactly one must be given."""
    if (node is None) == (near is None):
        raise InputError("give exactly one of `node` (an id) or `near` (x, y[, z]) as the starting place")
    if near is None:
        return check_node(store.graph, node)  # the error names the ids that exist
    return nearest_node(store.graph, near)[0]


def query_near(
    store: Store,
    question: str,
    asking: Asking,
    *,
    node: int | None = None,
    near: Sequence[float] | None = None,
    order: Literal["hops", "metric"] = "hops",
    max_nodes: int | None = None,
    max_hops: int | None = None,
    radius: float | None = None,
    stop_on_found: bool = False,
) -> tuple[QueryRun, NearPlan]:
    """Algorithm 1: ask every node outward from the start, nearest first (see ``traverse.plan_near``)."""
    _check_question(question)
    check_near_options(order, max_nodes, max_hops, radius)
    start = start_node(store, node, near)
    plan = plan_near(store.graph, start, order=order, max_nodes=max_nodes, max_hops=max_hops, radius=radius)
    return _run(store, question, asking, plan.visits, stop_on_found), plan


MAX_ROUTES = 20
"""Most routes a path query compares: finding K routes on a dense graph grows fast with K, and each
route asks every node along it."""


def query_path(
    store: Store,
    question: str,
    asking: Asking,
    *,
    path: list[int] | None = None,
    source: int | None = None,
    target: int | None = None,
    routes: int = 1,
    stop_on_found: bool = False,
) -> tuple[QueryRun, PathPlan]:
    """Algorithm 2: ask every node along a path in order; with ``routes`` > 1, along the K shortest routes."""
    _check_question(question)
    g = store.graph
    if path is not None:
        if source is not None or target is not None or routes != 1:
            raise InputError(
                "`path` lists the route itself: do not combine it with `source`, `target` or `routes`", param="path"
            )
        visits = check_path(g, path)
        plan = PathPlan([list(path)], [visits[-1].distance_m])
    else:
        if source is None or target is None:
            raise InputError("give the route as `path` (node ids, e.g. 3, 4, 9) or as `source` and `target`")
        if routes > MAX_ROUTES:
            raise InputError(f"`routes` is at most {MAX_ROUTES}, got {routes}", param="routes")
        if routes > 1:
            found = k_routes(g, source, target, routes)
            plan = PathPlan([list(r) for r in found], list(found.lengths_m), routes, found.exhausted)
        else:
            r = shortest_path(g, source, target)
            plan = PathPlan([r], [check_path(g, r)[-1].distance_m])
        # K routes asked for: every visit names its route, also when only one exists
        visits = route_visits(g, plan.routes) if routes > 1 else check_path(g, plan.routes[0])
    return _run(store, question, asking, visits, stop_on_found), plan


@dataclass
class AllPlan:
    """What a query over many nodes asks (``traverse.plan_all``) and how it sums up."""

    visits: list[Visit]
    mode: AggregateMode
    merge_radius: float


@dataclass
class AllResult:
    """What ``query_all`` returns: every node's answer in the order asked (``answers``, each with its
    ``detections``), the aggregate over them (``aggregate``), the run's counts (``stats``) and the
    plan (``plan``)."""

    answers: list[QueryResult]
    aggregate: Aggregate
    stats: QueryStats
    plan: AllPlan


def query_all_run(
    store: Store,
    question: str,
    asking: Asking,
    *,
    aggregate: AggregateMode | None = None,
    merge_radius: float = MERGE_RADIUS,
    stop_on_found: bool = False,
    **select: Any,
) -> tuple[QueryRun, AllPlan]:
    """``query_all`` as a run to iterate (as ``query_near`` returns one) and its plan; sum the results
    up with ``all_aggregate``. ``select``: which nodes, as ``traverse.plan_all`` takes them (``nodes``,
    ``near``, ``radius``). The CLI prints each answer as it comes this way."""
    _check_question(question)
    mode = check_mode(aggregate, question)
    plan = AllPlan(plan_all(store.graph, **select), mode, check_merge_radius(merge_radius))
    return _run(store, question, asking, plan.visits, stop_on_found or mode == "any"), plan


def all_aggregate(question: str, plan: AllPlan, run: QueryRun, answers: Sequence[QueryResult]) -> Aggregate:
    """The aggregate of a ``query_all_run``'s answers (those it gave: all of them, or those before an
    early stop or a failure)."""
    s = run.stats
    return aggregate_answers(
        question,
        plan.mode,
        answers,
        nodes_total=s.total,
        calls=s.calls,
        cached=s.cache_hits,
        merge_radius=plan.merge_radius,
        stopped=s.stopped,
    )


def query_all(
    store: Store,
    question: str,
    asking: Asking,
    *,
    nodes: Sequence[int] | None = None,
    near: Sequence[float] | None = None,
    radius: float | None = None,
    aggregate: AggregateMode | None = None,
    merge_radius: float = MERGE_RADIUS,
    on_answer: Callable[[QueryResult], None] | None = None,
    stop_on_found: bool = False,
) -> AllResult:
    """Ask every node (or ``nodes``, or those within ``radius`` m of ``near``: ``traverse.plan_all``)
    and aggregate the answers (``ask.aggregate``): ``aggregate`` "count", "list" or "any" (None: count
    when the question asks how many, else list); "any", like ``stop_on_found``, stops at the first
    node whose answer is yes. ``merge_radius``: metres within which two detections of one label
    without sizes are one object. ``on_answer(result)`` is called with each node's answer as it
    comes, in order. A backend failure raises its LMMError once the answers before it were passed to
    ``on_answer`` (they are cached: a re-run asks only the rest)."""
    select = {"nodes": nodes, "near": near, "radius": radius}
    run, plan = query_all_run(
        store, question, asking, aggregate=aggregate, merge_radius=merge_radius, stop_on_found=stop_on_found, **select
    )
    answers: list[QueryResult] = []
    with run:
        for result in run:
            answers.append(result)
            if on_answer is not None:
                on_answer(result)
    return AllResult(answers, all_aggregate(question, plan, run, answers), run.stats, plan)


def route_verdicts(plan: PathPlan, results: list[QueryResult]) -> list[dict[str, Any]]:
    """Per route: the nodes where the answer was yes, and a verdict (found / not found / unknown)."""
    out = []
    for i, (route, length) in enumerate(zip(plan.routes, plan.lengths_m)):
        rows = [r for r in results if (r.route if r.route is not None else 0) == i]
        yes = sorted({r.node for r in rows if r.found is True})
        asked = len(rows)
        if yes:
            verdict = "found"
        elif asked == len(route) and all(r.found is False for r in rows):
            verdict = "not found"
        else:
            verdict = "unknown"
        out.append(
            {
                "route": i,
                "nodes": route,
                "length_m": round(length, 2),
                "asked": asked,
                "found_at": yes,
                "verdict": verdict,
            }
        )
    return out


def _check_question(question: str) -> None:
    if not question or not question.strip():
        raise InputError("the question is empty; ask something, e.g. 'is there a person lying on the floor?'")
    try:
        question.encode("utf-8")
    except UnicodeEncodeError:
        # Bytes that are not UTF-8 (a shell's $'\xff', arriving as surrogate escapes) or a lone
        # surrogate: no model, cache key or terminal can take them. Shown with the bytes escaped.
        try:
            raw = question.encode("utf-8", "surrogateescape")  # the bytes the shell passed
        except UnicodeEncodeError:
            raw = question.encode("utf-8", "backslashreplace")
        raise InputError(
            f"the question {repr(raw)[1:]} is not valid UTF-8 text: type it again in a UTF-8 terminal",
            param="question",
        ) from None
