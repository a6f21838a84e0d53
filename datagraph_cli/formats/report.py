"""The eval report: the JSON object ``datagraph eval --json`` prints (``eval.run.EvalReport.to_json``,
validated against ``EvalReportFile`` before it is printed), and that ``eval.report`` lays out as a
table or Markdown. Scores that cannot be computed (nothing to find, no route) are null.
"""

from __future__ import annotations

from pydantic import Field

from datagraph_cli.formats.base import Count, Flag, Num, Record, Text


class NodeScoreRecord(Record):
    """``found`` against ownership, node by node (``eval.score.NodeScore``)."""

    tp: Count
    fp: Count
    fn: Count
    tn: Count
    unknown: Count
    excused: Count
    asked: Count
    precision: Num | None = None
    recall: Num | None = None
    f1: Num | None = None
    unknown_rate: Num | None = None


class NearScoreRecord(Record):
    """One stop-on-found run (``eval.score.NearScore``)."""

    start: int
    stopped_at: int | None = None
    hit: Flag | None = None
    false_alarm: Flag
    asked: Count
    nodes_total: Count
    asked_fraction: Num | None = None
    calls: Count
    calls_fraction: Num | None = None
    travel_m: Num | None = None
    nearest_node: int | None = None
    nearest_m: Num | None = None
    travel_ratio: Num | None = None


class RouteScoreRecord(Record):
    route: Count
    nodes: list[int]
    verdict: Text
    truth: Text
    found_at: list[int]
    owners_on_route: list[int]


class PathScoreRecord(Record):
    routes: list[RouteScoreRecord]
    correct: Count
    accuracy: Num | None = None


class CountScoreRecord(Record):
    """A building-wide count against the objects the datagraph covers (``eval.score.CountScore``)."""

    counted: Count
    true_count: Count
    in_scene: Count
    at_least: Flag
    count_error: Count
    relative_error: Num | None = None
    matched: Count
    duplicates: Count
    duplicates_per_object: Num | None = None
    unmatched: Count
    position_error_m: Num | None = None
    calls: Count | None = None
    cached: Count | None = None


class CostRecord(Record):
    calls: Count
    cache_hits: Count
    estimated_tokens: Count
    seconds: Num


class QuestionRecord(Record):
    """One question's scores and cost."""

    id: Text
    topic: Text | None = None
    kind: Text
    wording: Text
    labels: list[Text]
    node: NodeScoreRecord
    node_seen_whole: NodeScoreRecord | None = None  # the nodes that see such objects only in part excused
    false_positive_nodes: list[int] = []
    missed_nodes: list[int] = []
    missed_in_part_nodes: list[int] = []
    near: NearScoreRecord | None = None
    path: PathScoreRecord | None = None
    count: CountScoreRecord | None = None
    cost: CostRecord


class NearSummary(Record):
    runs: Count
    hits: Count
    hit_rate: Num | None = None
    false_alarms: Count
    asked_fraction: Num | None = None
    calls_fraction: Num | None = None
    travel_ratio: Num | None = None


class PathSummary(Record):
    routes: Count
    correct: Count
    accuracy: Num | None = None


class CountSummary(Record):
    questions: Count
    relative_error: Num | None = None
    duplicates: Count
    position_error_m: Num | None = None


class Summary(Record):
    """Scores summed over some questions (micro average of the node scores)."""

    node: NodeScoreRecord
    node_seen_whole: NodeScoreRecord | None = None  # the nodes that see such objects only in part excused
    near: NearSummary
    path: PathSummary
    count: CountSummary


class TopicSummary(Record):
    """One topic's questions (its wordings together) summed up, as ``Summary``."""

    topic: Text | None = None
    labels: list[Text] = []
    questions: list[Text] = []
    node: NodeScoreRecord
    node_seen_whole: NodeScoreRecord | None = None  # the nodes that see such objects only in part excused
    near: NearSummary
    path: PathSummary
    count: CountSummary


class Shortfall(Record):
    id: Text
    f1: Num | None = None
    why: list[Text]


class Alignment(Record):
    residual_m: Num = Field(description="RMSE of the store's trajectory aligned to the ground truth, m")
    pairs: Count
    log_checked: Flag = Field(description="the scene's log hash matched the store's")


class LabelCoverage(Record):
    in_keyframes: Count
    seen: Count


class ImageCoverageRecord(Record):
    """Image coverage (``eval.coverage``): objects the lidar snapshots see that a keyframe of a node
    that sees them shows too."""

    keyframes: Count = Field(description="keyframes looked at (those within the ground truth's time)")
    objects_seen: Count = Field(description="labelled objects some node's snapshot sees")
    objects_in_keyframes: Count = Field(description="of them, in at least one keyframe of a node that sees them")
    coverage: Num | None = Field(description="objects_in_keyframes / objects_seen (null: none seen)")
    by_label: dict[str, LabelCoverage] = {}
    missed_objects: list[Count] = Field(default=[], description="indices (scene objects) seen but in no keyframe")


class EvalReportFile(Record):
    """The whole ``datagraph eval --json`` object."""

    store: Text
    store_id: Text | None = None
    scene: Text
    gt: Text
    alignment: Alignment
    backend: Text
    model: Text
    nodes: Count
    overall: Summary
    topics: list[TopicSummary]
    questions: list[QuestionRecord]
    shortfalls: list[Shortfall]
    cost: CostRecord
    warnings: list[Text] = []
    image_coverage: ImageCoverageRecord | None = Field(
        default=None, description="a store with camera keyframes of a simulate --camera log (else null)"
    )
