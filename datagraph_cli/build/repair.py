"""Degraded odometry repaired where it can be: a degraded span's scans re-registered onto the trusted
map around it.

After loop closure, the poses inside a degraded span (``build.health``: the registration jumped from
the motion model, or a local map needed a large correction) are what the odometry measured there,
moved by the local maps' corrections. Where the registration slipped, those scans sit decimetres off
and their points smear the node clouds. The scans just before and just after the span are trusted,
and loop closure has placed them in the final frame, so each span is checked against them:

1. the local map: every kept keyframe (``build.spool``) of a trusted scan (outside every degraded span)
   within ``WINDOW_S`` before or after the span, at its final pose, in one cloud;
2. each kept scan of the span is registered onto that map from its final pose, with KISS-ICP's
   point-to-map ICP, and judged as a revisit is (``build.align.fit``: most of its points on the map
   after the move), with a correction of at most ``MAX_SHIFT_M`` / ``MAX_TURN_DEG`` (a larger one is
   no slip of a few scans but a wrong match);
3. the span is repaired only when every one of its kept scans fits: one that does not means the map
   around the span cannot vouch for its neighbours either (the robot saw something there the trusted
   scans did not, or the odometry is off by more than a slip), so the scans are tried in time order
   and the first that does not fit ends the span's repair. A scan without kept points (the robot
   had not moved enough since the last keyframe) takes the correction interpolated in time between
   its neighbours', and the span's borders none, so the trajectory stays continuous.

A repaired span's scans are trusted again: their points join the node clouds and the free-space map,
and no node is degraded because of it. A span that does not fit keeps its poses and stays degraded:
an error is never hidden by a registration that did not hold. ``graph.json`` records every span's
outcome (``odometry_health.repairs``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagraph_cli.build import align
from datagraph_cli.build.health import Span
from datagraph_cli.build.spool import KeyframeSpool
from datagraph_cli.formats.graph import SpanRepairRecord
from datagraph_cli.io.trajectory import interpolate_poses

WINDOW_S = 3.0  # trusted scans this long before and after a span make its local map (s)
MIN_MAP_SCANS = 3  # fewer trusted keyframes around a span cannot vouch for it
# A slip of a few scans: KISS-ICP's jumps are flagged from 0.5 m / 10 deg (build.health), and a
# repaired pose may move at most about twice that. The ICP lets points up to this far pull.
MAX_SHIFT_M, MAX_TURN_DEG = 1.0, 10.0
MAX_DISTANCE = 1.0  # m


@dataclass
class SpanRepair:
    """What became of one degraded span."""

    span: Span
    repaired: bool
    why: str  # "repaired", or why not
    scans: int = 0  # kept scans of the span
    fitted: int = 0  # those that fit, in time order, before the first that did not (all: repaired)
    map_scans: int = 0  # trusted keyframes in the local map
    worst_fitness: float | None = None
    largest_correction_m: float = 0.0
    largest_correction_deg: float = 0.0

    def record(self, start_ns: int) -> SpanRepairRecord:
        s = self.span
        return SpanRepairRecord.model_validate(
            {
                "time": [s.t0 / 1e9, s.t1 / 1e9],
                "from_start_s": [round((s.t0 - start_ns) / 1e9, 1), round((s.t1 - start_ns) / 1e9, 1)],
                "reasons": s.reasons,
                "repaired": self.repaired,
                "why": self.why,
                "scans": self.scans,
                "fitted": self.fitted,
                "map_scans": self.map_scans,
                "worst_fitness": None if self.worst_fitness is None else round(self.worst_fitness, 3),
                "largest_correction_m": round(self.largest_correction_m, 3),
                "largest_correction_deg": round(self.largest_correction_deg, 2),
            }
        )


def repair_spans(
    spans: list[Span], stamps: np.ndarray, poses: np.ndarray, spool: KeyframeSpool
) -> tuple[np.ndarray, list[SpanRepair]]:
    """The final ``poses`` (N,4,4, at ``stamps`` ns) with every repairable span's poses re-registered,
    and each span's outcome (in the order of ``spans``)."""
    out = poses.copy()
    degraded = np.zeros(len(stamps), dtype=bool)
    for s in spans:
        degraded |= (stamps >= s.t0) & (stamps <= s.t1)
    outcomes = []
    for s in spans:
        outcome, moves = _repair(s, stamps, poses, degraded, spool)
        outcomes.append(outcome)
        if outcome.repaired:
            _apply(s, stamps, out, moves)
    return out, outcomes


def _repair(
    span: Span, stamps: np.ndarray, poses: np.ndarray, degraded: np.ndarray, spool: KeyframeSpool
) -> tuple[SpanRepair, dict[int, np.ndarray]]:
    """One span's outcome, and the move (4x4, final frame) of each of its kept scans when repaired."""
    inside = np.nonzero((stamps >= span.t0) & (stamps <= span.t1))[0]
    around = np.nonzero(
        ~degraded & (stamps >= span.t0 - int(WINDOW_S * 1e9)) & (stamps <= span.t1 + int(WINDOW_S * 1e9))
    )[0]
    local = [c for i in around if (c := _world(spool, int(i), poses[i])) is not None]
    scans = [(int(i), c) for i in inside if (c := _world(spool, int(i), poses[i])) is not None]
    outcome = SpanRepair(span, False, "", scans=len(scans), map_scans=len(local))
    if not scans:
        outcome.why = "no kept scan in the span (the robot stood still)"
        return outcome, {}
    if len(local) < MIN_MAP_SCANS:
        outcome.why = f"{len(local)} trusted keyframe(s) around it: too few for a map"
        return outcome, {}
    target = np.concatenate(local)
    moves: dict[int, np.ndarray] = {}
    for i, cloud in scans:
        result = align.fit(target, cloud, max_distance=MAX_DISTANCE)
        fitness = result.fitness if result is not None else 0.0
        outcome.worst_fitness = fitness if outcome.worst_fitness is None else min(outcome.worst_fitness, fitness)
        if result is None or not result.good(MAX_SHIFT_M, MAX_TURN_DEG):
            # The span is repaired whole or not at all: the scans after this one need not be tried.
            at = (int(stamps[i]) - span.t0) / 1e9
            outcome.why = f"its scan {at:.1f} s into it does not fit the trusted map around it (" + (
                f"{fitness:.0%} of its points on the map after a move of {result.shift_m:.2f} m / "
                f"{result.turn_deg:.1f} deg)"
                if result is not None
                else "too few points to tell)"
            )
            return outcome, {}
        moves[i] = result.move
        outcome.fitted += 1
        outcome.largest_correction_m = max(outcome.largest_correction_m, result.shift_m)
        outcome.largest_correction_deg = max(outcome.largest_correction_deg, result.turn_deg)
    outcome.repaired, outcome.why = True, "repaired"
    return outcome, moves


def _world(spool: KeyframeSpool, index: int, pose: np.ndarray) -> np.ndarray | None:
    """Scan ``index``'s kept points in the final frame (None: not kept)."""
    points = spool.read(index)
    return None if points is None or not len(points) else align.moved(points, pose)


def _apply(span: Span, stamps: np.ndarray, poses: np.ndarray, moves: dict[int, np.ndarray]) -> None:
    """Move the span's poses in place: the kept scans by their own moves, the others by the moves
    interpolated in time, none at the span's borders (the trusted scans either side)."""
    inside = np.nonzero((stamps >= span.t0) & (stamps <= span.t1))[0]
    keys = sorted(moves)
    anchor_stamps = [int(stamps[i]) for i in keys]
    anchor_moves = [moves[i] for i in keys]
    first, last = int(inside[0]), int(inside[-1])
    if first > 0 and first not in moves:
        anchor_stamps.insert(0, int(stamps[first - 1]))
        anchor_moves.insert(0, np.eye(4))
    if last + 1 < len(stamps) and last not in moves:
        anchor_stamps.append(int(stamps[last + 1]))
        anchor_moves.append(np.eye(4))
    correction = interpolate_poses(np.array(anchor_stamps), np.stack(anchor_moves), stamps[inside])
    for k, i in enumerate(inside):
        poses[i] = moves[int(i)] @ poses[i] if int(i) in moves else correction[k] @ poses[i]
