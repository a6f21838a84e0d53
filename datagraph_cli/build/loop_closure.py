"""Loop closure and pose-graph optimisation over the odometry: KISS-SLAM's design on maintained libraries,
tuned for buildings, with the gates a building needs (its rooms look alike: one false closure bends the
whole map).

The odometry is cut into *local maps* every ``local_map_length`` metres of path (the scan that ends one
map anchors the next). When a map closes, map-closures (PRBonn) compares its ground-aligned density
image with every earlier map's (ORB features, a Hamming tree, 2D RANSAC) and proposes the ``top_k`` best
matches. A candidate becomes a closure only when

1. it agrees with the current graph (the *drift gate*): the closure may move the older map by at most
   ``gate_m`` + ``gate_fraction`` x the path between the two maps, and never more than ``gate_max_m``;
   it may turn it by ``gate_deg`` + ``gate_deg_per_m`` x that path, at most ``gate_max_deg``. A bound
   that grew with the path would gate nothing on a long mission (200 degrees at 1 km); the cap is what
   the odometry's slips need (KISS-ICP turns the heading by up to 10 degrees in one scan, and the
   lever arm of a turn adds metres), not what a look-alike room far away gets;
2. KISS-ICP's own registration, started from the RANSAC pose, aligns the two maps and they then share
   more than ``overlap_threshold`` of their voxels (KISS-SLAM's test);
3. it corrects the graph by no more than ``confirm_m`` / ``confirm_deg``, or a second closure from
   another map pair, within ``confirm_window`` maps, is consistent with it (pairwise consistency: the
   loop closure A, graph, closure B^-1, graph^-1 returns to where it started, within the drift gate of
   its path through the pose graph, where accepted closures are shortcuts). A large correction on one
   piece of evidence is how a look-alike room (the next one along a corridor is 4 m away) wrecks a map;
4. the solution holds: after optimising with it, no closure is left more than ``max_residual_m`` /
   ``max_residual_deg`` from what it measured and no odometry edge (one local map) is stretched more
   than ``max_stretch_m`` / ``max_stretch_deg``. Otherwise the new closures are dropped, the stretch
   keeps the trajectory it had (the odometry's, where no other closure holds it), and the event is
   recorded (``fallbacks``): the build warns, and ``--strict`` makes it an error.

The gate is checked first (on the RANSAC pose, with slack, and again after ICP) because it costs nothing
and ICP is the expensive step. The pose graph holds the map anchors: odometry edges between consecutive
anchors with a noise that grows with their path, closure edges stiffer (ICP on two 10 m maps is good to
centimetres), solved with gtsam's Levenberg-Marquardt. At the end every scan pose is corrected by its
anchors' corrections, interpolated in time between consecutive anchors (``corrected``).

A closed map's points wait for verification on disk (``build.spool``), not in memory: a map of dense
scans holds about a megabyte at ``local_map_voxel``, and a mission makes one every ``local_map_length``.

The correction is applied only when the closures show drift (``applied``). When every accepted closure
agrees with the odometry alone to within a closure's own precision (its noise in the pose graph), the
closures confirm the odometry rather than correct it: optimising would only spread their measurement
noise over a trajectory already right to that precision, so the odometry is kept as registered.

Upstream defaults are for cars (100 m local maps, 0.5 m density pixels); indoors ORB finds no feature in
a density image that coarse (its patch is 31 px), so pixels are 0.1 m. map-closures never compares a map
with its three predecessors, so closures come from real revisits, not from the last few metres. Its
RANSAC is seeded from ``std::random_device``: the same log can give slightly different closures.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from datagraph_cli.build import kiss
from datagraph_cli.build.spool import PointRecords
from datagraph_cli.errors import ImplausibleMapError
from datagraph_cli.formats.graph import LoopClosureRecord
from datagraph_cli.io.trajectory import interpolate_poses, rotation_angle_deg


class LoopClosureConfig(BaseModel):
    """How loop closures are found and accepted. Defaults suit buildings (rooms and corridors)."""

    model_config = ConfigDict(allow_inf_nan=False)

    enabled: bool = Field(default=True, description="look for loop closures and optimise the trajectory")
    local_map_length: float = Field(default=10.0, gt=0, description="a local map spans this much path (m)")
    local_map_voxel: float = Field(default=0.1, gt=0, description="voxel (m) of the local maps' points")
    density_map_resolution: float = Field(default=0.1, gt=0, description="pixel (m) of map-closures' density image")
    density_threshold: float = Field(default=0.05, ge=0, le=1, description="density image cells below this are 0")
    hamming_distance_threshold: int = Field(default=50, ge=1, description="ORB descriptor match distance")
    inliers_threshold: int = Field(default=5, ge=2, description="RANSAC inliers a candidate needs")
    top_k: int = Field(default=3, ge=1, description="candidates asked of map-closures per local map")
    max_verified: int = Field(default=2, ge=1, description="gate-passing candidates verified by ICP per local map")
    ground_voxel: float = Field(default=0.5, gt=0, description="voxel (m) of the means/normals for ground alignment")
    icp_voxel: float = Field(default=0.4, gt=0, description="voxel (m) of the verification ICP's source points")
    icp_distance: float = Field(default=0.6, gt=0, description="correspondence distance (m) of the ICP")
    overlap_voxel: float = Field(default=0.2, gt=0, description="voxel (m) of the overlap test")
    overlap_threshold: float = Field(default=0.4, gt=0, le=1, description="shared voxels a closure needs")
    gate_m: float = Field(default=1.0, ge=0, description="drift gate: metres a closure may move a map, plus ...")
    gate_fraction: float = Field(default=0.05, ge=0, description="... this fraction of the path between the maps")
    gate_deg: float = Field(default=5.0, ge=0, description="drift gate: degrees a closure may turn a map, plus ...")
    gate_deg_per_m: float = Field(default=0.2, ge=0, description="... this many per metre of path between them")
    gate_max_m: float = Field(
        default=5.0, gt=0, description="drift gate: never more than this (m), however long the path"
    )
    gate_max_deg: float = Field(default=30.0, gt=0, description="drift gate: never more than this (degrees)")
    confirm_m: float = Field(
        default=0.5, ge=0, description="a closure correcting more than this (m) needs a second one consistent with it"
    )
    confirm_deg: float = Field(default=3.0, ge=0, description="... or more than this (degrees)")
    confirm_window: int = Field(default=6, ge=1, description="local maps within which the second closure must come")
    max_residual_m: float = Field(
        default=0.5, gt=0, description="after optimising, no closure farther than this (m) from its measurement ..."
    )
    max_residual_deg: float = Field(default=3.0, gt=0, description="... or this (degrees)")
    max_stretch_m: float = Field(
        default=1.0, gt=0, description="... and no local map's odometry stretched more than this (m) ..."
    )
    max_stretch_deg: float = Field(default=25.0, gt=0, description="... or this (degrees)")


# The gate is first checked on the RANSAC pose, which lies within about 0.2 m / 2 deg of the ICP result.
_RANSAC_SLACK_M, _RANSAC_SLACK_DEG = 0.5, 3.0
_ICP_ITERATIONS = 10  # the RANSAC pose is close (about 0.2 m): ICP converges in a few steps
# The pose graph's noise. An odometry edge: KISS-ICP indoors drifts about 1% of the path, but its heading
# slips by degrees in a turn, so rotation is soft (a slip's correction lands in the map where it
# happened; stiffer, it bent the whole loop: 4-lap log ATE 0.35 m against 0.27 m). Sigmas grow with the
# edge's path. A closure: ICP between two local maps, good to centimetres, so the optimiser bends the
# odometry rather than the closures.
_ODOMETRY_SIGMA_M, _ODOMETRY_SIGMA_M_PER_M = 0.05, 0.02
_ODOMETRY_SIGMA_DEG, _ODOMETRY_SIGMA_DEG_PER_M = 1.0, 0.5
_CLOSURE_SIGMA_M, _CLOSURE_SIGMA_DEG = 0.1, 1.0


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _noise(gtsam: Any, sigma_m: float, sigma_deg: float) -> Any:
    """A diagonal gtsam noise for a Pose3 edge (its tangent is rotation first, then translation)."""
    r = np.radians(sigma_deg)
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([r, r, r, sigma_m, sigma_m, sigma_m]))


_KEY_BLOCK = 100_000  # points keyed at a time: a local map of dense scans holds a million


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per voxel (21 bits an axis: |coordinate| < 2**20 voxels), sorted. Block by block, so
    that the temporaries (several times the points' size) stay small beside the points."""
    blocks = [np.zeros(0, np.int64)]
    for i in range(0, len(points), _KEY_BLOCK):
        k = np.floor(points[i : i + _KEY_BLOCK] / voxel).astype(np.int64) + (1 << 20)
        blocks.append(np.unique((k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]))
    return np.unique(np.concatenate(blocks))


@dataclass
class LocalMap:
    id: int
    anchor: np.ndarray  # odometry pose of the scan that opened it
    anchor_stamp: int
    path_at_anchor: float  # path length (m) from the start to the anchor
    t1: int = 0  # stamp of its last scan
    closed: bool = False  # its points (anchor frame, local_map_voxel) are in the closer's file


@dataclass
class Closure:
    """One candidate and what became of it. ``correction_m``/``_deg``: how far the closure moves the
    older map against the graph at the time (what drift it corrects)."""

    ref: int
    query: int
    inliers: int
    correction_m: float
    correction_deg: float
    overlap: float | None
    accepted: bool
    reason: str  # "accepted", "drift gate", "overlap", "unconfirmed", "inconsistent"
    pose: np.ndarray = field(repr=False)


@dataclass
class Fallback:
    """Closures dropped because the trajectory optimised with them was implausible: the worst thing the
    solution did (``what``: "closure residual" or "odometry stretch", between maps ``maps``)."""

    closures: list[Closure]
    what: str
    maps: tuple[int, int]
    m: float
    deg: float


class LoopCloser:
    """Collects local maps from the registered scans, closes loops, and corrects the trajectory.

    ``tmp``: the folder where the closed maps' points wait for verification (``local_maps.spool``,
    deleted by ``finish`` or ``close``); None: a temporary folder of the closer's own."""

    def __init__(self, config: LoopClosureConfig, max_threads: int = 0, tmp: Path | None = None) -> None:
        # Imported with the loop closer, not at the first accepted closure, so that a build's memory
        # does not depend on whether a closure was found.
        import gtsam
        from map_closures.config import MapClosuresConfig
        from map_closures.map_closures import MapClosures
        from map_closures.voxel_map import VoxelMap

        self.config = config
        self._gtsam = gtsam
        self._VoxelMap = VoxelMap
        self._detector = MapClosures(
            MapClosuresConfig(
                density_map_resolution=config.density_map_resolution,
                density_threshold=config.density_threshold,
                hamming_distance_threshold=config.hamming_distance_threshold,
            )
        )
        self._voxels = VoxelMap(config.local_map_voxel, 1e4)
        self._own_tmp: tempfile.TemporaryDirectory[str] | None = None
        if tmp is None:
            self._own_tmp = tempfile.TemporaryDirectory(prefix="datagraph-loop-closure-")
            tmp = Path(self._own_tmp.name)
        self._points = PointRecords(tmp / "local_maps.spool")
        self._registration = kiss.Aligner(_ICP_ITERATIONS, 1e-4, max_threads)
        # The pose graph: odometry edges (i, i + 1, X_i^-1 X_i+1) between consecutive anchors, and the
        # accepted closures. It is optimised only when a closure is tried: most short logs have none.
        self._edges: list[tuple[int, int, np.ndarray]] = []
        self._accepted: list[Closure] = []
        self._pending: list[Closure] = []  # passed gate and overlap, waiting for a consistent second closure
        self.fallbacks: list[Fallback] = []
        self.maps: list[LocalMap] = []
        self.estimates: list[np.ndarray] = []  # optimised anchor poses, one per map
        self.candidates: list[Closure] = []
        self.path = 0.0
        self._last_pos: np.ndarray | None = None
        self.applied = False  # the optimised anchors replaced the odometry's (``finish``)
        self.busy = {"integrate": 0.0, "detect": 0.0, "verify": 0.0, "optimise": 0.0}  # seconds

    # -- per scan
    def add(self, stamp_ns: int, pose: np.ndarray, points: np.ndarray) -> None:
        """One registered scan: its odometry pose and deskewed points in the sensor frame."""
        pos = pose[:3, 3]
        if self._last_pos is not None:
            self.path += float(np.linalg.norm(pos - self._last_pos))
        self._last_pos = pos.copy()
        if not self.maps:
            self._open(stamp_ns, pose)
        current = self.maps[-1]
        current.t1 = stamp_ns
        t = time.perf_counter()
        self._voxels.integrate_frame(points, _inv(current.anchor) @ pose)
        self.busy["integrate"] += time.perf_counter() - t
        if self.path - current.path_at_anchor >= self.config.local_map_length:
            self._close(current)
            self._open(stamp_ns, pose)  # this scan ends one map and anchors the next
            self._voxels.integrate_frame(points, np.eye(4))

    def _open(self, stamp_ns: int, pose: np.ndarray) -> None:
        i = len(self.maps)
        self.maps.append(LocalMap(i, pose.copy(), stamp_ns, self.path, stamp_ns))
        if i == 0:
            estimate = pose.copy()
        else:
            step = _inv(self.maps[i - 1].anchor) @ pose
            estimate = self.estimates[i - 1] @ step
            self._edges.append((i - 1, i, step))
        self.estimates.append(estimate)

    # -- per local map
    def _close(self, lm: LocalMap) -> None:
        points = self._voxels.point_cloud()
        self._voxels.clear()
        # Kept for verification: one point per voxel (the map holds up to 20), float32.
        self._points.write(lm.id, kiss.voxel_downsample(points, self.config.local_map_voxel))
        lm.closed = True
        if len(points) < 10:
            return
        # Ground alignment from coarse voxels: map-closures' own estimate runs on voxels of the density
        # pixel and needs 10 points in one, which 0.1 m voxels rarely hold: it would quietly give up.
        t = time.perf_counter()
        coarse = self._VoxelMap(self.config.ground_voxel, 1e4)
        coarse.add_points(points)
        means, normals = coarse.per_voxel_mean_and_normal()
        if len(means) >= 3:
            found = self._detector.get_top_k_closures(lm.id, points, self.config.top_k, means, normals)
        else:
            found = self._detector.get_top_k_closures(lm.id, points, self.config.top_k)
        self.busy["detect"] += time.perf_counter() - t
        candidates = sorted(
            (c for c in found if c.number_of_inliers >= self.config.inliers_threshold),
            key=lambda c: -c.number_of_inliers,
        )
        target = None
        passed: list[Closure] = []
        verified = 0
        for c in candidates:
            ref = int(c.source_id)
            T0 = np.asarray(c.pose, dtype=np.float64)
            if not self._within_gate(ref, lm.id, T0, _RANSAC_SLACK_M, _RANSAC_SLACK_DEG):
                dm, dd = self._against_graph(ref, lm.id, T0)
                self.candidates.append(
                    Closure(ref, lm.id, int(c.number_of_inliers), dm, dd, None, False, "drift gate", T0)
                )
                continue
            if verified >= self.config.max_verified:
                break
            verified += 1
            if target is None:  # one target map per query, shared by its candidates
                target = kiss.PointMap(points, voxel=2 * self.config.icp_voxel, max_points_per_voxel=10)
                target_keys = _voxel_keys(points, self.config.overlap_voxel)
            t = time.perf_counter()
            T, overlap = self._verify(self.maps[ref], T0, target, target_keys)
            self.busy["verify"] += time.perf_counter() - t
            dm, dd = self._against_graph(ref, lm.id, T)
            gate_ok = self._within_gate(ref, lm.id, T)
            ok = gate_ok and overlap > self.config.overlap_threshold
            reason = "unconfirmed" if ok else ("drift gate" if not gate_ok else "overlap")
            closure = Closure(ref, lm.id, int(c.number_of_inliers), dm, dd, round(overlap, 3), False, reason, T)
            self.candidates.append(closure)
            if ok:
                passed.append(closure)
        self._accept(lm.id, passed)

    # -- accepting closures: confirmation, then the solution's check
    def _accept(self, query: int, passed: list[Closure]) -> None:
        """Closures of map ``query`` that passed the gate and the overlap: those with a small correction,
        or confirmed by a consistent second closure, are tried in the graph; kept when the solution holds."""
        c = self.config
        self._pending = [p for p in self._pending if query - p.query <= c.confirm_window]
        new: list[Closure] = []
        for closure in passed:
            if closure.correction_m <= c.confirm_m and closure.correction_deg <= c.confirm_deg:
                new.append(closure)
                continue
            partner = next((p for p in self._pending if p.ref != closure.ref and self._consistent(p, closure)), None)
            if partner is None:
                self._pending.append(closure)  # stays "unconfirmed" unless a later closure agrees
                continue
            self._pending.remove(partner)
            new += [partner, closure]
        if not new:
            return
        tried = self._accepted + new
        t = time.perf_counter()
        solution = self._optimise(tried)
        self.busy["optimise"] += time.perf_counter() - t
        worst = self._worst(solution, tried)
        if worst is None:
            self.estimates = solution
            self._accepted = tried
            for closure in new:
                closure.accepted, closure.reason = True, "accepted"
            return
        for closure in new:
            closure.reason = "inconsistent"
        self.fallbacks.append(Fallback(new, *worst))

    def _graph_path(self, source: int) -> np.ndarray:
        """Metres of path from map ``source`` to every map through the pose graph: an odometry edge weighs
        the path between its anchors, an accepted closure nothing (it ties the two maps together)."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        n = len(self.maps)
        if n < 2:
            return np.zeros(n)
        path = np.array([m.path_at_anchor for m in self.maps])
        rows = list(range(n - 1)) + [x.ref for x in self._accepted]
        cols = list(range(1, n)) + [x.query for x in self._accepted]
        # csgraph drops explicit zeros: a closure weighs a millimetre
        weights = list(np.maximum(np.diff(path), 1e-3)) + [1e-3] * len(self._accepted)
        graph = coo_matrix((weights, (rows, cols)), shape=(n, n)).tocsr()
        return dijkstra(graph, directed=False, indices=source)

    def _bounds(self, between: float) -> tuple[float, float]:
        """The drift gate (m, deg) for ``between`` metres of path: it grows with the path, up to a cap."""
        c = self.config
        return (
            min(c.gate_m + c.gate_fraction * between, c.gate_max_m),
            min(c.gate_deg + c.gate_deg_per_m * between, c.gate_max_deg),
        )

    def _consistent(self, a: Closure, b: Closure) -> bool:
        """Pairwise consistency: closure a, the graph from a's older map to b's, closure b backwards and
        the graph back to a's newer map make a loop; it must close within the drift gate of its path."""
        X = self.estimates
        cycle = a.pose @ _inv(X[a.ref]) @ X[b.ref] @ _inv(b.pose) @ _inv(_inv(X[a.query]) @ X[b.query])
        between = float(self._graph_path(a.ref)[b.ref] + self._graph_path(a.query)[b.query])
        bound_m, bound_deg = self._bounds(between)
        return float(np.linalg.norm(cycle[:3, 3])) <= bound_m and rotation_angle_deg(cycle) <= bound_deg

    def _verify(
        self, ref: LocalMap, T0: np.ndarray, target: kiss.PointMap, target_keys: np.ndarray
    ) -> tuple[np.ndarray, float]:
        """KISS-ICP's registration of the older map onto the query map from the RANSAC pose, then the
        share of voxels they have in common (of the smaller map)."""
        src = self._points.read(ref.id)
        assert src is not None  # every closed map's points are kept
        dist = self.config.icp_distance
        T = self._registration.align(src, self.config.icp_voxel, target, T0, max_distance=dist, kernel=dist / 3)
        keys = _voxel_keys(src @ T[:3, :3].T + T[:3, 3], self.config.overlap_voxel)
        shared = np.intersect1d(keys, target_keys, assume_unique=True).size
        return T, shared / max(1, min(keys.size, target_keys.size))

    def _against_graph(self, ref: int, query: int, T: np.ndarray) -> tuple[float, float]:
        """How far (m, deg) closure pose ``T`` (older map into the query map) is from the graph's."""
        predicted = _inv(self.estimates[query]) @ self.estimates[ref]
        D = _inv(predicted) @ T
        return round(float(np.linalg.norm(D[:3, 3])), 4), round(rotation_angle_deg(D), 3)

    def _within_gate(self, ref: int, query: int, T: np.ndarray, slack_m: float = 0.0, slack_deg: float = 0.0) -> bool:
        # The odometry's path between the maps, not the graph's: a slip (a heading turned by 10 degrees
        # in one scan) is no drift, and the closures after it must still be able to correct it.
        bound_m, bound_deg = self._bounds(self.maps[query].path_at_anchor - self.maps[ref].path_at_anchor)
        dm, dd = self._against_graph(ref, query, T)
        return dm <= bound_m + slack_m and dd <= bound_deg + slack_deg

    def _optimise(self, closures: list[Closure]) -> list[np.ndarray]:
        """The anchors' poses optimised over the odometry edges and ``closures`` (from the current estimates)."""
        g = self._gtsam
        graph, values = g.NonlinearFactorGraph(), g.Values()
        graph.add(g.PriorFactorPose3(0, g.Pose3(self.estimates[0]), g.noiseModel.Constrained.All(6)))
        for i, j, T in self._edges:  # gtsam's factor measures X_i^-1 X_j
            length = self.maps[j].path_at_anchor - self.maps[i].path_at_anchor
            sigma_m = _ODOMETRY_SIGMA_M + _ODOMETRY_SIGMA_M_PER_M * length
            sigma_deg = _ODOMETRY_SIGMA_DEG + _ODOMETRY_SIGMA_DEG_PER_M * length
            graph.add(g.BetweenFactorPose3(i, j, g.Pose3(T), _noise(g, sigma_m, sigma_deg)))
        closure_noise = _noise(g, _CLOSURE_SIGMA_M, _CLOSURE_SIGMA_DEG)
        for c in closures:  # the closure pose is X_query^-1 X_ref
            graph.add(g.BetweenFactorPose3(c.query, c.ref, g.Pose3(c.pose), closure_noise))
        for i, X in enumerate(self.estimates):
            values.insert(i, g.Pose3(X))
        result = g.LevenbergMarquardtOptimizer(graph, values, g.LevenbergMarquardtParams()).optimize()
        return [result.atPose3(i).matrix() for i in range(len(self.maps))]

    def _worst(self, X: list[np.ndarray], closures: list[Closure]) -> tuple[str, tuple[int, int], float, float] | None:
        """The check of a solution: the closure left farthest from its measurement beyond
        ``max_residual_*``, else the local map whose odometry is stretched most beyond ``max_stretch_*``:
        (what, (map, map), m, deg); None when the solution holds."""
        c = self.config
        found: list[tuple[float, str, tuple[int, int], float, float]] = []
        for closure in closures:
            D = _inv(closure.pose) @ _inv(X[closure.query]) @ X[closure.ref]
            dm, dd = float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D)
            found.append(
                (
                    max(dm / c.max_residual_m, dd / c.max_residual_deg),
                    "closure residual",
                    (closure.ref, closure.query),
                    dm,
                    dd,
                )
            )
        for i, j, T in self._edges:
            D = _inv(T) @ _inv(X[i]) @ X[j]
            dm, dd = float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D)
            found.append((max(dm / c.max_stretch_m, dd / c.max_stretch_deg), "odometry stretch", (i, j), dm, dd))
        score, what, maps, dm, dd = max(found, key=lambda f: f[0], default=(0.0, "", (0, 0), 0.0, 0.0))
        return None if score <= 1 else (what, maps, round(dm, 3), round(dd, 2))

    # -- the end
    def finish(self) -> None:
        """Close the last local map (it is compared like the others); no map is verified after it, so
        their points are deleted. Then keep the odometry unless a closure shows drift (module docstring:
        the correction is applied only when the closures show drift)."""
        if self.maps and not self.maps[-1].closed:
            self._close(self.maps[-1])
        self.close()
        self.applied = any(self._shows_drift(c) for c in self._accepted)
        if not self.applied:
            self.estimates = [m.anchor.copy() for m in self.maps]

    def close(self) -> None:
        """Delete the closed maps' points (idempotent)."""
        self._points.close()
        if self._own_tmp is not None:
            self._own_tmp.cleanup()

    def _shows_drift(self, closure: Closure) -> bool:
        """Whether ``closure`` disagrees with the odometry alone by more than a closure's noise."""
        odometry = _inv(self.maps[closure.query].anchor) @ self.maps[closure.ref].anchor
        error = _inv(closure.pose) @ odometry
        return float(np.linalg.norm(error[:3, 3])) > _CLOSURE_SIGMA_M or rotation_angle_deg(error) > _CLOSURE_SIGMA_DEG

    def fallback_warning(self) -> str | None:
        """One line on the closures dropped because the trajectory optimised with them was implausible
        (None: none was). Seconds count from the first registered scan."""
        if not self.fallbacks:
            return None
        start = self.maps[0].anchor_stamp
        worst = max(self.fallbacks, key=lambda f: (f.m / self.config.max_stretch_m, f.deg))
        a, b = self.maps[worst.maps[0]], self.maps[worst.maps[1]]
        dropped = sum(len(f.closures) for f in self.fallbacks)
        return (
            f"loop closure: {dropped} closure(s) dropped in {len(self.fallbacks)} place(s), the trajectory optimised "
            f"with them was implausible (worst: {worst.what} {worst.m:.2f} m / {worst.deg:.1f} deg between "
            f"{(min(a.anchor_stamp, b.anchor_stamp) - start) / 1e9:.1f} s and "
            f"{(max(a.t1, b.t1) - start) / 1e9:.1f} s into the log); those stretches follow the odometry "
            "(graph.json: loop_closure.fallbacks)"
        )

    def report(self, warn: Callable[[str], None], strict: bool = False) -> None:
        """Say when closures were dropped (``fallback_warning``); ``strict``: refuse the map instead."""
        message = self.fallback_warning()
        if message is None:
            return
        if strict:
            raise ImplausibleMapError(f"{message}; --strict: no store written (build without --strict to keep it)")
        warn(message)

    def corrections(self) -> np.ndarray:
        """Per map, the correction of its anchor: optimised pose x odometry pose^-1 (4x4 each)."""
        return np.stack([X @ _inv(m.anchor) for X, m in zip(self.estimates, self.maps)])

    def corrected(self, stamps_ns: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """Every scan's odometry pose corrected: its anchors' corrections interpolated in time (linear
        in translation, slerp in rotation), so the trajectory stays continuous across map boundaries."""
        if not self.maps:
            return poses.copy()
        C = self.corrections()
        anchors = np.array([m.anchor_stamp for m in self.maps], dtype=np.int64)
        return np.einsum("nij,njk->nik", interpolate_poses(anchors, C, stamps_ns), poses)

    def record(self) -> LoopClosureRecord:
        """What the store records: settings, libraries, local maps, every candidate and the corrections."""
        C = self.corrections() if self.maps else np.zeros((0, 4, 4))
        shifts = [float(np.linalg.norm(c[:3, 3])) for c in C]
        turns = [rotation_angle_deg(c) for c in C]

        def span(m: LocalMap) -> list[float]:
            return [m.anchor_stamp / 1e9, m.t1 / 1e9]

        record = {
            "enabled": True,
            "libraries": {"map_closures": version("map-closures"), "gtsam": version("gtsam")},
            "settings": self.config.model_dump(exclude={"enabled"}),
            "local_maps": len(self.maps),
            "candidates": len(self.candidates),
            "closures": [
                {
                    "times": [
                        round((self.maps[c.ref].anchor_stamp + self.maps[c.ref].t1) / 2e9, 3),
                        round((self.maps[c.query].anchor_stamp + self.maps[c.query].t1) / 2e9, 3),
                    ],
                    "spans": [span(self.maps[c.ref]), span(self.maps[c.query])],
                    "maps": [c.ref, c.query],
                    "correction_m": c.correction_m,
                    "correction_deg": c.correction_deg,
                    "inliers": c.inliers,
                    "overlap": c.overlap,
                    "accepted": c.accepted,
                    "reason": c.reason,
                }
                for c in self.candidates
            ],
            "accepted": sum(c.accepted for c in self.candidates),
            # Closures dropped because the solution with them failed its check (class docstring, rule 4).
            "fallbacks": [
                {
                    "maps": sorted({m for c in f.closures for m in (c.ref, c.query)}),
                    "spans": [span(self.maps[m]) for m in sorted({m for c in f.closures for m in (c.ref, c.query)})],
                    "closures": [[c.ref, c.query] for c in f.closures],
                    "worst": {"what": f.what, "maps": list(f.maps), "m": f.m, "deg": f.deg},
                }
                for f in self.fallbacks
            ],
            "plausible": not self.fallbacks,
            "applied": self.applied,
            "final_correction_m": round(shifts[-1], 4) if shifts else 0.0,
            "final_correction_deg": round(turns[-1], 3) if turns else 0.0,
            "largest_correction_m": round(max(shifts), 4) if shifts else 0.0,
            "largest_correction_deg": round(max(turns), 3) if turns else 0.0,
        }
        return LoopClosureRecord.model_validate(record)
