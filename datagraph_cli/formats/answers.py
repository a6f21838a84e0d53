"""The answers file: the JSON lines ``query-near`` / ``query-path`` / ``query-all --json`` print, one
object a line, which ``datagraph render --answers`` reads back (``ask.answers``).

Three kinds of line, told apart by their keys:

* a node row (``node``): one node's answer (``ask.engine.QueryResult``), with ``hop`` for a near
  query, ``step`` and ``route`` for a path, neither for a query over every node; fields that do not
  apply are left out (``to_json``), not written as null;
* a route summary (``route_summary``): one route's verdict (``query-path --routes K``);
* an aggregate (``aggregate``): a query over many nodes summed up (``ask.aggregate.Aggregate``).

Every line carries the ``store_id`` of the store it was asked of (null for stores built before ids).
A line is read leniently where that loses nothing: a detection that is not one (no label, no three
finite coordinates) is left out rather than refusing the file.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator

from datagraph_cli.formats.base import Count, Flag, Num, Record, Text, Vec2, Vec3


class DetectionRecord(Record):
    """One thing an answer found (``types.Detection``), odometry frame, metres."""

    label: Text = Field(min_length=1)
    position: Vec3
    size: Vec3 | None = Field(default=None, description="length, width, height, m")
    confidence: Num | None = Field(default=None, ge=0, le=1)
    evidence: Text = ""
    image: Text | None = Field(default=None, description="the camera keyframe it was pointed at in (store path)")
    pixel: Vec2 | None = Field(default=None, description="[u, v] px in that keyframe, from its top left")
    placed_by: Literal["lidar", "node"] | None = Field(
        default=None, description="lidar: at the node's lidar points the pixel shows; node: at the node's position"
    )
    placement: Text = Field(default="", description="how it was placed, or why not at the pixel")


def _valid(model: type[Record], value: Any) -> list[Any]:
    """The items of ``value`` that are ``model``s (the others are left out); not a list: none."""
    kept = []
    for item in value if isinstance(value, list) else []:
        try:
            kept.append(model.model_validate(item))
        except ValidationError:
            continue
    return kept


class StartRecord(Record):
    """Where a near query started: the node, and its distance from ``--near`` when given."""

    node: int
    distance_m: Num | None = None


class Line(Record):
    """A line of the file; each kind declares ``store_id``, the store it was asked of, after its own fields."""

    def to_json(self) -> dict[str, Any]:
        """The line as printed: the fields that were set, in order (absent ones are not null)."""
        return self.model_dump(mode="json", exclude_unset=True)


class NodeRow(Line):
    """One node's answer."""

    node: int
    step: int = Field(default=None, description="path queries: 0-based position on the route")
    route: int | None = Field(default=None, description="path queries: the route's index (null: one route)")
    hop: int | None = Field(default=None, description="near queries: edges from the start")
    distance_m: Num | None = None
    position: Vec3 | None = None
    answer: Text = ""
    found: Flag | None = None
    backend: Text | None = None
    model: Text | None = None
    cached: Flag = False
    elapsed_s: Num | None = None
    detections: list[DetectionRecord] = []
    repeat: Flag = False
    error: Text | None = None
    details: dict[str, Any] = {}
    store_id: Text | None = None
    start: StartRecord | None = None

    @field_validator("detections", mode="before")
    @classmethod
    def _keep_detections(cls, v: Any) -> list[Any]:
        return _valid(DetectionRecord, v)

    @property
    def status(self) -> Literal["found", "not_found", "unknown", "error"]:
        """``error`` when it carries one, else by ``found`` (``unknown`` when that is null)."""
        if self.error:
            return "error"
        return "found" if self.found is True else "not_found" if self.found is False else "unknown"


class RouteSummary(Record):
    """One route's verdict."""

    route: Count
    nodes: list[int]
    length_m: Num
    asked: Count
    found_at: list[int]
    verdict: Text


class RouteSummaryLine(Line):
    route_summary: RouteSummary
    store_id: Text | None = None


class MergedObjectRecord(Record):
    """One object of the building: detections of several nodes merged (``ask.aggregate``)."""

    label: Text
    position: Vec3
    size: Vec3 | None = None
    nodes: list[int] = []
    confidence: Num | None = None


class AggregateRecord(Record):
    question: Text | None = None
    mode: Literal["count", "list", "any"] | None = None
    count: Count | None = None
    objects: list[MergedObjectRecord] = []
    nodes_asked: Count | None = None
    nodes_total: Count | None = None
    unknown_nodes: list[int] = []
    calls: Count | None = None
    cached: Count | None = None
    stopped: Text | None = Field(default=None, description='why the run ended early: "found", "interrupted", "error"')
    count_unknown: Flag | None = Field(default=None, description="true when every node asked was unknown")

    @field_validator("objects", mode="before")
    @classmethod
    def _keep_objects(cls, v: Any) -> list[Any]:
        return _valid(MergedObjectRecord, v)


class AggregateLine(Line):
    aggregate: AggregateRecord
    store_id: Text | None = None
    count_text: Text | None = Field(default=None, description='"3", or "at least 3" when a lower bound')
