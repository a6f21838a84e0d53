"""Odometry health: where the registered trajectory cannot be trusted, said in time spans.

Two kinds of evidence, both from the build itself:

* **registration jumps**: a scan whose ICP result lies far from KISS-ICP's constant-velocity
  prediction (the model deviation its adaptive threshold is fed) by more than ``JUMP_M`` or
  ``JUMP_DEG``: a robot does not change its motion that much in one sweep, the registration slipped.
  Not after a gap in the scans (more than 1.5 x the usual period: dropped messages): the prediction
  assumed one period, so a large correction is expected there; nor on the log's first two scans:
  the model starts at rest, so a log that starts moving (a car's) departs from its first prediction
  by a whole period's motion. A jump's span is the second either side of it, within the log;
* **loop-closure corrections**: a local map whose optimised extent (anchor to next anchor) differs
  from what the odometry measured by more than ``CORRECTION_M`` or ``CORRECTION_DEG``. Over a 10 m
  map sound odometry drifts centimetres and a degree or two; a larger correction means the odometry
  failed inside that map (a wrong turn, a slide along a featureless corridor), even though the
  optimisation has pulled the map back.

Stretches without closures carry no correction evidence: there the report can only say what the
registration showed. Spans are merged where they touch, and a node is degraded when any of its
visits overlaps a span. A span that ``build.repair`` re-registered onto the trusted map around it is
no longer degraded (``repaired``): ``spans()`` leaves it out, the record keeps its outcome.
"""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from datagraph_cli.formats.graph import OdometryHealthRecord, SpanRepairRecord
from datagraph_cli.io.trajectory import rotation_angle_deg

JUMP_M, JUMP_DEG = 0.5, 10.0  # one scan's departure from the constant-velocity prediction
CORRECTION_M, CORRECTION_DEG = 0.5, 5.0  # one local map's correction by loop closure
_JUMP_MARGIN_NS = 1_000_000_000  # a jump taints the second around it


@dataclass
class Span:
    t0: int  # ns
    t1: int
    reasons: list[str] = field(default_factory=list)
    correction_m: float = 0.0
    correction_deg: float = 0.0


class OdometryHealth:
    """Collects the evidence during a build and reports the degraded spans."""

    def __init__(self) -> None:
        self._spans: list[Span] = []
        self.largest_jump_m = 0.0
        self.largest_jump_deg = 0.0
        self._first_stamp: int | None = None
        self._last_stamp: int | None = None
        self._scans = 0
        self._periods: deque[int] = deque(maxlen=21)  # the latest scan-to-scan intervals, ns
        self._repaired: set[tuple[int, int]] = set()  # (t0, t1) of the spans repaired

    def scan(self, stamp_ns: int, deviation: np.ndarray) -> None:
        """One registered scan and its model deviation (4x4: prediction^-1 x ICP result)."""
        last, self._last_stamp = self._last_stamp, stamp_ns
        self._first_stamp = stamp_ns if self._first_stamp is None else self._first_stamp
        self._scans += 1
        after_gap = False
        if last is not None:
            gap = stamp_ns - last
            usual = statistics.median(self._periods) if self._periods else gap
            self._periods.append(gap)
            after_gap = gap > 1.5 * usual
        if after_gap or self._scans <= 2:  # the first two: no map yet, then a prediction at rest
            return
        dm, dd = float(np.linalg.norm(deviation[:3, 3])), rotation_angle_deg(deviation)
        self.largest_jump_m, self.largest_jump_deg = max(self.largest_jump_m, dm), max(self.largest_jump_deg, dd)
        if dm > JUMP_M or dd > JUMP_DEG:
            self._spans.append(
                Span(
                    stamp_ns - _JUMP_MARGIN_NS,
                    stamp_ns + _JUMP_MARGIN_NS,
                    [f"registration jumped {dm:.2f} m / {dd:.1f} deg from the motion model"],
                )
            )

    def local_maps(self, stamps: list[int], odometry: list[np.ndarray], optimised: list[np.ndarray]) -> None:
        """The loop closer's anchors: their stamps, odometry poses and optimised poses."""
        for i in range(len(stamps) - 1):
            measured = np.linalg.inv(odometry[i]) @ odometry[i + 1]
            solved = np.linalg.inv(optimised[i]) @ optimised[i + 1]
            D = np.linalg.inv(measured) @ solved
            dm, dd = float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D)
            if dm > CORRECTION_M or dd > CORRECTION_DEG:
                self._spans.append(
                    Span(stamps[i], stamps[i + 1], [f"loop closure corrected {dm:.2f} m / {dd:.1f} deg"], dm, dd)
                )

    def repaired(self, span: Span) -> None:
        """``span`` (one of ``found()``) was repaired: it is no longer degraded."""
        self._repaired.add((span.t0, span.t1))

    def spans(self) -> list[Span]:
        """The degraded spans, in time order, without those repaired."""
        return [s for s in self.found() if (s.t0, s.t1) not in self._repaired]

    def found(self) -> list[Span]:
        """Every degraded span found, in time order, merged where they overlap, within the scans' time."""
        merged: list[Span] = []
        lo = self._first_stamp if self._first_stamp is not None else -(2**63)
        hi = self._last_stamp if self._last_stamp is not None else 2**63 - 1
        for s in sorted(self._spans, key=lambda s: s.t0):
            s = Span(max(s.t0, lo), min(s.t1, hi), s.reasons, s.correction_m, s.correction_deg)
            if merged and s.t0 <= merged[-1].t1:
                m = merged[-1]
                m.t1 = max(m.t1, s.t1)
                m.reasons += s.reasons
                m.correction_m, m.correction_deg = (
                    max(m.correction_m, s.correction_m),
                    max(m.correction_deg, s.correction_deg),
                )
            else:
                merged.append(Span(s.t0, s.t1, list(s.reasons), s.correction_m, s.correction_deg))
        return merged

    def inside(self, stamps_ns: np.ndarray) -> np.ndarray:
        """For each stamp, True when it falls in a degraded span."""
        out = np.zeros(len(stamps_ns), dtype=bool)
        for s in self.spans():
            out |= (stamps_ns >= s.t0) & (stamps_ns <= s.t1)
        return out

    @staticmethod
    def overlaps(spans: list[Span], visits: list[list[int]]) -> bool:
        """True when any visit [t0, t1] (ns) overlaps any span."""
        return any(v0 <= s.t1 and s.t0 <= v1 for v0, v1 in visits for s in spans)

    def record(
        self, start_ns: int, largest_m: float, largest_deg: float, repairs: list[SpanRepairRecord] | None = None
    ) -> OdometryHealthRecord:
        """``odometry_health`` in the store: the spans still degraded in log seconds and seconds from the
        first scan, and what the repair made of each span found (``repairs``)."""
        spans = self.spans()
        return OdometryHealthRecord.model_validate(
            {
                "degraded": bool(spans),
                "spans": [
                    {
                        "time": [s.t0 / 1e9, s.t1 / 1e9],
                        "from_start_s": [round((s.t0 - start_ns) / 1e9, 1), round((s.t1 - start_ns) / 1e9, 1)],
                        "reasons": s.reasons,
                        "correction_m": round(s.correction_m, 3),
                        "correction_deg": round(s.correction_deg, 2),
                    }
                    for s in spans
                ],
                "repairs": [r.model_dump(mode="json") for r in repairs or []],
                "largest_correction_m": round(largest_m, 3),
                "largest_correction_deg": round(largest_deg, 2),
                "largest_registration_jump_m": round(self.largest_jump_m, 3),
                "largest_registration_jump_deg": round(self.largest_jump_deg, 2),
                "thresholds": {
                    "registration_jump_m": JUMP_M,
                    "registration_jump_deg": JUMP_DEG,
                    "local_map_correction_m": CORRECTION_M,
                    "local_map_correction_deg": CORRECTION_DEG,
                },
            }
        )
