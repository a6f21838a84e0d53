"""The query API: the paper's Algorithm 1 (query-near) and Algorithm 2 (query-path) over a store.

Glue only: traversal order comes from ``traverse``, asking from ``query`` (concurrency, order, early
stop), answers from an ``lmm`` backend, caching from ``cache``. The CLI prints what these return::

    from datagraph_cli import load_store
    from datagraph_cli.ask import query_near
    store = load_store("building.datagraph")
    run, plan = query_near(store, "is there a person lying on the floor?", node=0, stop_on_found=True)
    for result in run:
        print(result.node, result.found, result.answer)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

from .cache import AnswerCache
from .errors import InputError
from .query import QueryResult, QueryRun, run_query
from .store import Store
from .traverse import NearPlan, check_node, check_path, k_routes, nearest_node, plan_near, route_visits, shortest_path
from .types import NodeSnapshot

CACHE_FILE = "cache.sqlite"


@dataclass
class PathPlan:
    """The routes a path query asks along (one for --path / --from --to, K for --routes)."""

    routes: list[list[int]]
    lengths_m: list[float]
    requested: int = 1
    exhausted: bool = False


@dataclass
class Asking:
    """How to ask: the backend, the cache, parallel calls, and where to keep the images sent."""

    backend: Any
    cache: AnswerCache | None = None
    concurrency: int = 4
    save_views: Path | None = None
    image_size: int = 512
    on_result: Callable[[QueryResult], None] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def open_cache(store: Store, enabled: bool = True) -> AnswerCache | None:
    """The store's answer cache (``STORE/cache.sqlite``), or None when disabled."""
    return AnswerCache(store.root / CACHE_FILE) if enabled else None


def _loader(store: Store, asking: Asking) -> Callable[[int], NodeSnapshot]:
    """Snapshot loading; with --save-views and a backend that sends no images of its own (builtin),
    the views are rendered here. A backend that prepares images saves those (``_SavingViews``)."""
    if asking.save_views is None or _prepares(asking.backend):
        return store.snapshot
    folder = _views_folder(asking)

    def load(node_id: int) -> NodeSnapshot:
        from .render import render_node_views

        snap = store.snapshot(node_id)
        for name, img in render_node_views(snap.points, snap.position, snap.orientation, size=asking.image_size):
            img.save(folder / f"node{node_id:05d}_{name}.png")
        return snap

    return load


def _prepares(backend: Any) -> bool:
    return callable(getattr(backend, "prepare", None))


def _views_folder(asking: Asking) -> Path:
    folder = Path(asking.save_views)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


class _SavingViews:
    """A preparing backend whose prepared PNGs are also written to --save-views: exactly the bytes sent."""

    def __init__(self, backend: Any, folder: Path) -> None:
        self._backend, self._folder = backend, folder

    def __getattr__(self, name: str) -> Any:
        return getattr(self._backend, name)

    def prepare(self, snapshot: NodeSnapshot) -> Any:
        prepared = self._backend.prepare(snapshot)
        for name, _w, _h, png in prepared.views:
            (self._folder / f"node{snapshot.node_id:05d}_{name}.png").write_bytes(png)
        return prepared


def _backend(asking: Asking) -> Any:
    _share_payload_cache(asking)
    if asking.save_views is not None and _prepares(asking.backend):
        return _SavingViews(asking.backend, _views_folder(asking))
    return asking.backend


def _share_payload_cache(asking: Asking) -> None:
    """Let a backend that prepares payloads (OpenAIBackend) keep them in the store's cache file."""
    if asking.cache is not None and hasattr(asking.backend, "payload_cache") and asking.backend.payload_cache is None \
            and hasattr(asking.cache, "get_payload"):
        asking.backend.payload_cache = asking.cache


def start_node(store: Store, node: int | None, near: list[float] | None) -> int:
    """--node ID, or the node nearest to --near X,Y[,Z]; exactly one must be given."""
    if (node is None) == (near is None):
        raise InputError("give exactly one of --node ID or --near X,Y[,Z] as the starting place")
    if node is not None:
        return check_node(store.graph, node)
    return nearest_node(store.graph, near)[0]


def query_near(
    store: Store,
    question: str,
    asking: Asking,
    *,
    node: int | None = None,
    near: list[float] | None = None,
    order: Literal["hops", "metric"] = "hops",
    max_nodes: int | None = None,
    max_hops: int | None = None,
    radius: float | None = None,
    stop_on_found: bool = False,
) -> tuple[QueryRun, NearPlan]:
    """Algorithm 1: ask every node outward from the start, nearest first (see ``traverse.plan_near``)."""
    _check_question(question)
    start = start_node(store, node, near)
    plan = plan_near(store.graph, start, order=order, max_nodes=max_nodes, max_hops=max_hops, radius=radius)
    run = run_query(plan.visits, _loader(store, asking), _backend(asking), question, cache=asking.cache,
                    concurrency=asking.concurrency, stop_on_found=stop_on_found, on_result=asking.on_result)
    return run, plan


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
            raise InputError("--path lists the route itself: do not combine it with --from/--to/--routes")
        visits = check_path(g, path)
        plan = PathPlan([list(path)], [visits[-1].distance_m])
    else:
        if source is None or target is None:
            raise InputError("give the route as --path 3,4,9 or as --from A --to B")
        if routes > 1:
            found = k_routes(g, source, target, routes)
            plan = PathPlan([list(r) for r in found], list(found.lengths_m), routes, found.exhausted)
        else:
            r = shortest_path(g, source, target)
            plan = PathPlan([r], [check_path(g, r)[-1].distance_m])
        visits = route_visits(g, plan.routes) if len(plan.routes) > 1 else check_path(g, plan.routes[0])
    run = run_query(visits, _loader(store, asking), _backend(asking), question, cache=asking.cache,
                    concurrency=asking.concurrency, stop_on_found=stop_on_found, on_result=asking.on_result)
    return run, plan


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
        out.append({"route": i, "nodes": route, "length_m": round(length, 2), "asked": asked,
                    "found_at": yes, "verdict": verdict})
    return out


def _check_question(question: str) -> None:
    if not question or not question.strip():
        raise InputError("the question is empty; ask something, e.g. 'is there a person lying on the floor?'")
