"""What a review shows of a store and its answers, whatever the viewer draws it with: marks, their
colours, and the log time each appears at.

Rules:

* **Time.** Every mark carries a stamp of the log's own clock (integer ns, the scans' stamps, as in
  trajectory.tum), so the review lines up with the original log opened beside it: a node appears at the
  start of its first visit, an edge when the later of its two nodes appears, a route when the last of
  its nodes appears, a found object when the first node that saw it appears; the trajectories at the
  first scan. At the log's end everything is shown; scrubbing back shows the map as it was recorded.
  Stamps are kept inside the log's span (graph.json keeps visits as float seconds, a few hundred ns
  off the scans' integer stamps).
* **Node colour** is its answer, in the PNG map's colours (``render.style``): found, not found,
  unknown, error; ``not asked`` where no answers file asks the node. With several answers files a node
  takes its most telling status (``ask.answers.RANK``, as a node asked on several routes does), and its
  label lists the status under each file. A node built from scans where the odometry was degraded is
  ``degraded``: the viewer marks it and its label says so.
* **Routes**: every route of every answers file (path queries), in the map's route colours.
* **Objects**: the merged things each answers file found (query-all's aggregate line, else its node
  rows' detections merged as query-all merges them), each with its label, its place in the count
  (``2/5``) and the nodes that saw it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagraph_cli.ask.answers import RANK, Answers, read_answers
from datagraph_cli.errors import InputError, StoreError
from datagraph_cli.graph.store import Store, load_store
from datagraph_cli.render.style import ANSWER_COLOURS, EDGE_COLOUR, MARKER_FILL, ROUTE_COLOURS
from datagraph_cli.types import KeyframeImage

Vec3 = tuple[float, float, float]
RGBA = tuple[float, float, float, float]
NOT_ASKED = "not_asked"
TRAJECTORIES = {"trajectory": "trajectory.tum", "trajectory_odometry": "trajectory_odometry.tum"}


def _rgba(rgb: tuple[int, int, int], alpha: float = 1.0) -> RGBA:
    return (rgb[0] / 255, rgb[1] / 255, rgb[2] / 255, alpha)


STATUS_COLOURS: dict[str, RGBA] = {**{k: _rgba(v) for k, v in ANSWER_COLOURS.items()}, NOT_ASKED: _rgba(MARKER_FILL)}
EDGE_COLOURS: dict[str, RGBA] = {"traversed": _rgba(EDGE_COLOUR), "proximity": _rgba((150, 190, 255), 0.6)}
ROUTE_RGBA: list[RGBA] = [_rgba(c) for c in ROUTE_COLOURS]
DEGRADED_COLOUR: RGBA = (0.0, 0.0, 0.0, 1.0)
OBJECT_COLOUR: RGBA = (1.0, 1.0, 1.0, 0.55)  # a thing found: translucent white, unlike any node or route colour


@dataclass(frozen=True, slots=True)
class NodeMark:
    id: int
    position: Vec3
    stamp_ns: int
    status: str  # found / not_found / unknown / error / not_asked
    statuses: tuple[str, ...]  # the status under each answers file
    degraded: bool
    visits: int

    @property
    def colour(self) -> RGBA:
        return STATUS_COLOURS[self.status]

    @property
    def label(self) -> str:
        words = [f"node {self.id}"]
        if len(self.statuses) == 1:
            words.append(self.statuses[0].replace("_", " "))
        elif self.statuses:  # under each answers file, in the order given
            words += [f"{k}: {s.replace('_', ' ')}" for k, s in enumerate(self.statuses, 1)]
        if self.degraded:
            words.append("DEGRADED odometry")
        return " · ".join(words)


@dataclass(frozen=True, slots=True)
class EdgeMark:
    source: int
    target: int
    kind: str  # traversed / proximity
    distance_m: float
    points: tuple[Vec3, Vec3]
    stamp_ns: int

    @property
    def colour(self) -> RGBA:
        return EDGE_COLOURS[self.kind]


@dataclass(frozen=True, slots=True)
class RouteMark:
    answers: int  # index of the answers file
    route: int
    nodes: tuple[int, ...]
    points: tuple[Vec3, ...]
    stamp_ns: int

    @property
    def colour(self) -> RGBA:
        return ROUTE_RGBA[self.route % len(ROUTE_RGBA)]


@dataclass(frozen=True, slots=True)
class ObjectMark:
    answers: int  # index of the answers file
    index: int  # 1-based place in the count
    count: int
    label: str
    position: Vec3
    size: Vec3 | None
    nodes: tuple[int, ...]
    stamp_ns: int

    @property
    def text(self) -> str:
        seen = f" · seen from node{'s' if len(self.nodes) > 1 else ''} {', '.join(map(str, self.nodes))}"
        return f"{self.label} ({self.index}/{self.count})" + (seen if self.nodes else "")


@dataclass(frozen=True, slots=True)
class AnswersFile:
    path: Path
    answers: Answers

    @property
    def title(self) -> str:
        return self.answers.question or self.path.name


@dataclass
class ReviewScene:
    """The marks of one review, each list in stamp order (see the module's rules)."""

    store: Store
    answers: list[AnswersFile]
    nodes: list[NodeMark]
    edges: list[EdgeMark]
    routes: list[RouteMark]
    objects: list[ObjectMark]
    start_ns: int
    end_ns: int


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def _log_span(store: Store) -> tuple[int, int]:
    """The log's span in ns: the registered scans' first and last stamps."""
    span = store.data.graph.time_span
    if span is not None:
        return _ns(span[0]), _ns(span[1])
    stamps = [_ns(v) for n in store.data.nodes for visit in (n.visits or [n.time_range]) for v in visit]
    return (min(stamps), max(stamps)) if stamps else (0, 0)


def build_scene(store: str | os.PathLike | Store, answers: Sequence[str | os.PathLike] = ()) -> ReviewScene:
    """The review scene of ``store`` with the answers files ``answers`` (the ``--json`` output of the
    queries); an answers file that is not one, or is about another store, is an InputError."""
    st = store if isinstance(store, Store) else load_store(store)
    files = [AnswersFile(Path(p), read_answers(Path(p), store_id=st.store_id)) for p in answers]
    start, end = _log_span(st)

    def clamp(ns: int) -> int:
        return min(max(ns, start), end)

    first = {n.id: clamp(_ns((n.visits[0] if n.visits else n.time_range)[0])) for n in st.data.nodes}
    pos = {n.id: (float(n.position[0]), float(n.position[1]), float(n.position[2])) for n in st.data.nodes}
    nodes = []
    for n in st.data.nodes:
        statuses = tuple(f.answers.status.get(n.id, NOT_ASKED) for f in files)
        asked = [s for s in statuses if s != NOT_ASKED]
        status = max(asked, key=lambda s: RANK[s]) if asked else NOT_ASKED
        nodes.append(NodeMark(n.id, pos[n.id], first[n.id], status, statuses, n.degraded, len(n.visits)))
    edges = [
        EdgeMark(
            e.source,
            e.target,
            e.kind,
            e.distance_m,
            (pos[e.source], pos[e.target]),
            max(first[e.source], first[e.target]),
        )
        for e in st.data.edges
    ]
    routes, objects = [], []
    for k, f in enumerate(files):
        for r, route in enumerate(f.answers.routes):
            known = [n for n in route if n in pos]
            if len(known) >= 2:
                routes.append(RouteMark(k, r, tuple(known), tuple(pos[n] for n in known), max(first[n] for n in known)))
        count = len(f.answers.found)
        for i, o in enumerate(f.answers.found, 1):
            seen = tuple(n for n in o.nodes if n in first)
            stamp = min((first[n] for n in seen), default=start)
            objects.append(ObjectMark(k, i, count, o.label, (o.x, o.y, o.z), o.size, seen, stamp))
    return ReviewScene(
        store=st,
        answers=files,
        nodes=sorted(nodes, key=lambda m: (m.stamp_ns, m.id)),
        edges=sorted(edges, key=lambda m: m.stamp_ns),
        routes=sorted(routes, key=lambda m: m.stamp_ns),
        objects=sorted(objects, key=lambda m: m.stamp_ns),
        start_ns=start,
        end_ns=end,
    )


@dataclass(frozen=True)
class Trajectory:
    """A trajectory file's poses: the scans' stamps and the sensor's pose at each."""

    stamps: np.ndarray  # int64 ns (M,)
    xyz: np.ndarray  # (M, 3)
    quat: np.ndarray  # (M, 4) qx qy qz qw


def read_trajectories(st: Store) -> tuple[dict[str, Trajectory], list[str]]:
    """The store's trajectories that exist (``TRAJECTORIES``: the optimised poses the nodes use, and
    KISS-ICP's as registered), and the file names of those it lacks (an older store)."""
    from datagraph_cli.io.trajectory import read_tum_values

    out, skipped = {}, []
    for name, file in TRAJECTORIES.items():
        path = st.own_file(file)
        if not path.is_file():
            skipped.append(file)
            continue
        try:
            stamps, values = read_tum_values(path)
        except InputError as exc:
            raise StoreError(f"{path}: {exc}; rebuild the store") from None
        out[name] = Trajectory(stamps, values[:, :3], values[:, 3:])
    return out, skipped


def keyframes_in_time(st: Store) -> list[tuple[int, KeyframeImage]]:
    """Every node's camera keyframes as (stamp ns, keyframe), in time order: a keyframe is shown at
    its image's own header stamp. Their JPEGs are read (``KeyframeImage.read``) by the writer, one at
    a time."""
    frames = ((round(k.stamp * 1e9), k) for node_id in st.nodes for k in st.keyframes(node_id))
    return sorted(frames, key=lambda fk: fk[0])
