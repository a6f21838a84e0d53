"""An eval report as rows (the terminal table and the TSV lines) and as Markdown (a report to paste).

The ``--json`` object is ``EvalReport.to_json()``; this module only lays the same numbers out.
"""

from __future__ import annotations

from typing import Any

from datagraph_cli.eval.run import EvalReport

COLUMNS = ("question", "kind", "precision", "recall", "F1", "unknown", "near hit", "asked", "path", "count", "calls")


def _f(v: float | None, nd: int = 2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _count_cell(c: dict[str, Any] | None) -> str:
    if c is None:
        return "-"
    lead = "≥" if c["at_least"] else ""
    return f"{lead}{c['counted']}/{c['true_count']}" + (f" +{c['duplicates']}dup" if c["duplicates"] else "")


def rows(report: EvalReport) -> list[list[str]]:
    """One row per question, then one per topic and the overall row (question = ``topic: ...`` / ``all``)."""
    out = []
    for r in report.questions:
        d = r.to_json()
        n, near, path = d["node"], d["near"], d["path"]
        out.append(
            [
                str(d["id"]),
                d["kind"],
                _f(n["precision"]),
                _f(n["recall"]),
                _f(n["f1"]),
                _f(n["unknown_rate"]),
                "-" if near is None or near["hit"] is None else ("yes" if near["hit"] else "no"),
                "-" if near is None else f"{near['asked']}/{near['nodes_total']}",
                "-" if path is None else f"{path['correct']}/{len(path['routes'])}",
                _count_cell(d["count"]),
                str(d["cost"]["calls"]),
            ]
        )
    summaries = [(f"topic: {t['topic']}", t) for t in report.topics()] + [("all", report.overall())]
    for name, s in summaries:
        n, near, path = s["node"], s["near"], s["path"]
        out.append(
            [
                name,
                "",
                _f(n["precision"]),
                _f(n["recall"]),
                _f(n["f1"]),
                _f(n["unknown_rate"]),
                _f(near["hit_rate"]),
                _f(near["asked_fraction"]),
                _f(path["accuracy"]),
                _f(s["count"]["count_error"]),
                "",
            ]
        )
    return out


def _coverage_line(cov: dict[str, Any] | None) -> list[str]:
    """The image coverage line (none for a store without keyframes)."""
    if cov is None:
        return []
    share = "n/a" if cov["coverage"] is None else f"{cov['coverage']:.2f}"
    return [
        f"- image coverage: {share} ({cov['objects_in_keyframes']} of the {cov['objects_seen']} objects the lidar "
        f"snapshots see are in a keyframe of a node that sees them; {cov['keyframes']} keyframes)"
    ]


def markdown(report: EvalReport) -> str:
    """The report as Markdown: setup, the table, the shortfalls, the cost."""
    d = report.to_json()
    a, c = d["alignment"], d["cost"]
    lines = [
        f"# datagraph eval: {d['store']}",
        "",
        f"- backend: `{d['backend']}`" + (f", model `{d['model']}`" if d["model"] else ""),
        f"- nodes: {d['nodes']}; scene: `{d['scene']}`; alignment residual {a['residual_m']:.3f} m over "
        f"{a['pairs']} poses; log hash {'checked' if a['log_checked'] else 'not recorded in the scene'}",
        f"- cost: {c['calls']} LMM calls, {c['cache_hits']} cache hits, ~{c['estimated_tokens']} input tokens, "
        f"{c['seconds']:.1f} s",
        *_coverage_line(d.get("image_coverage")),
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
    ]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows(report)]
    lines += [
        "",
        "precision/recall/F1: `found` node by node against whether the node's snapshot shows a labelled "
        "object; unknown: share of answers with `found` null; near hit: the stop-on-found node sees the object "
        "(and a detection it gives lies within 1 m of it; topic and overall rows: the hit rate, over the runs "
        "with something to find); asked: nodes asked before it stopped (rows: the mean share); path: routes "
        "whose verdict was right; count: counted / true, each object seen once (rows: mean absolute error).",
        "",
    ]
    short = d["shortfalls"]
    if short:
        lines += ["## Where it falls short", ""]
        lines += [f"- **{s['id']}**: " + "; ".join(s["why"]) for s in short]
        lines.append("")
    for w in d["warnings"]:
        lines.append(f"> {w}")
    return "\n".join(lines).rstrip() + "\n"
