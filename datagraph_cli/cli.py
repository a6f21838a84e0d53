"""The `datagraph` command line: a thin layer over the library API.

Data (tables, JSON lines) goes to stdout; progress, warnings and errors go to stderr.
Every expected failure is one line ``error: ...`` on stderr and a non-zero exit code.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

from .errors import DatagraphError, InputError

app = typer.Typer(
    name="datagraph",
    help="Post-mission review of robot lidar logs: build a datagraph of places with KISS-ICP, then ask an "
         "LMM about them node by node.\n\nExample: [bold]datagraph build sample_logs/building.mcap && "
         "datagraph query-near building.datagraph 'is there a person lying on the floor?' --node 0 --stop-on-found[/bold]",
    rich_markup_mode="rich",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
cache_app = typer.Typer(help="Manage the answer cache of a store.", no_args_is_help=True)
app.add_typer(cache_app, name="cache")

err = Console(stderr=True, highlight=False)
out = Console(highlight=False, soft_wrap=True)


def _fail(exc: DatagraphError) -> typer.Exit:
    err.print(f"[red]error:[/red] {exc}", markup=True, highlight=False, soft_wrap=True)
    return typer.Exit(exc.exit_code)


def _emit_json(obj) -> None:
    sys.stdout.write(json.dumps(obj, default=_json_default) + "\n")
    sys.stdout.flush()


def _json_default(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _parse_floats(text: str, name: str, n: tuple[int, ...]) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"{name} {text!r} is not a comma-separated list of numbers, e.g. {name} 3.5,-2") from None
    if len(vals) not in n:
        raise InputError(f"{name} takes {' or '.join(map(str, n))} numbers, got {len(vals)}: {text!r}")
    return vals


# ---------------------------------------------------------------------------------------------
# build / topics / info
# ---------------------------------------------------------------------------------------------
@app.command()
def build(
    log: Annotated[Path, typer.Argument(help="ROS 2 .mcap, ROS 1 .mcap, ROS 1 .bag, or ROS 2 bag folder")],
    output: Annotated[Optional[Path], typer.Option("-o", "--output", help="store folder (default: <log stem>.datagraph here)")] = None,
    topic: Annotated[Optional[str], typer.Option(help="PointCloud2 topic (default: the only one in the log)")] = None,
    voxel_size: Annotated[float, typer.Option(help="KISS-ICP voxel size, m (indoor default; cost ~1/voxel^2)")] = 0.3,
    max_range: Annotated[float, typer.Option(help="ignore points farther than this, m")] = 30.0,
    min_range: Annotated[float, typer.Option(help="ignore points nearer than this (robot body), m")] = 0.4,
    no_deskew: Annotated[bool, typer.Option("--no-deskew", help="do not motion-compensate with per-point times")] = False,
    node_spacing: Annotated[float, typer.Option(help="new node when farther than this from every visible node, m")] = 3.0,
    snapshot_radius: Annotated[float, typer.Option(help="a node keeps points within this horizontal radius, m")] = 5.0,
    max_points_per_node: Annotated[int, typer.Option(help="point budget of one node's PLY (LMM context size)")] = 40000,
    force: Annotated[bool, typer.Option("--force", help="replace an existing store")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as one JSON object")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")] = False,
) -> None:
    """Run KISS-ICP over a lidar log and cut the trajectory into a datagraph store.

    Example: [bold]datagraph build sample_logs/building.mcap -o building.datagraph[/bold]
    """
    from .odometry import OdometryConfig
    from .pipeline import BuildConfig, build_datagraph
    from .segment import SegmentConfig

    try:
        config = BuildConfig(
            topic=topic,
            odometry=OdometryConfig(voxel_size=voxel_size, max_range=max_range, min_range=min_range, deskew=not no_deskew),
            segment=SegmentConfig(node_spacing=node_spacing, snapshot_radius=snapshot_radius,
                                  max_points_per_node=max_points_per_node),
        )
    except Exception as exc:  # pydantic ValidationError: a bad option value
        raise _fail(InputError(f"bad build option: {_first_validation_error(exc)}")) from None
    progress = None if quiet else _ScanProgress()
    try:
        result = build_datagraph(log, output, config, force=force,
                                 on_progress=progress.update if progress else None,
                                 on_warning=lambda m: err.print(f"[yellow]warning:[/yellow] {m}"))
    except DatagraphError as exc:
        raise _fail(exc) from None
    except KeyboardInterrupt:
        err.print("interrupted: the partial store was removed, nothing written")
        raise typer.Exit(130) from None
    finally:
        if progress:
            progress.close()
    summary = {
        "store": str(result.store), "nodes": result.nodes, "edges": result.edges,
        "scans_read": result.scans_read, "scans_registered": result.scans_registered,
        "path_length_m": round(result.path_length_m, 2), "truncated": result.truncated,
        "timings_s": {k: round(v, 3) for k, v in result.timings.items()},
    }
    if as_json:
        _emit_json(summary)
    else:
        out.print(f"built {result.store}: {result.nodes} nodes, {result.edges} edges from "
                  f"{result.scans_registered}/{result.scans_read} scans, path {result.path_length_m:.1f} m "
                  f"in {result.timings['total']:.1f} s")


def _first_validation_error(exc: Exception) -> str:
    errors = getattr(exc, "errors", None)
    if callable(errors):
        e = errors()[0]
        return f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
    return str(exc).splitlines()[0]


class _ScanProgress:
    """A rich progress bar on stderr: scans done, scans/s, ETA when the count is known."""

    def __init__(self) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self._p = Progress(TextColumn("registering"), BarColumn(), MofNCompleteColumn(),
                           TextColumn("{task.fields[rate]} scans/s"), TimeElapsedColumn(), TextColumn("ETA"),
                           TimeRemainingColumn(), console=err, transient=False)
        self._task = None

    def update(self, done: int, total: int | None) -> None:
        if self._task is None:
            self._p.start()
            self._task = self._p.add_task("build", total=total, rate="-")
        task = self._p.tasks[0]
        rate = f"{done / task.elapsed:.1f}" if task.elapsed else "-"
        self._p.update(self._task, completed=done, rate=rate)

    def close(self) -> None:
        self._p.stop()


@app.command()
def topics(
    log: Annotated[Path, typer.Argument(help="ROS 2 .mcap, ROS 1 .mcap, ROS 1 .bag, or ROS 2 bag folder")],
    as_json: Annotated[bool, typer.Option("--json", help="one JSON object per topic")] = False,
) -> None:
    """List a log's topics, message types and counts (like `ros2 bag info`).

    Example: [bold]datagraph topics sample_logs/building.mcap[/bold]
    """
    from .logs import open_log

    try:
        with open_log(log) as reader:
            infos = reader.topics()
    except DatagraphError as exc:
        raise _fail(exc) from None
    rows = [{"topic": t.name, "type": t.msgtype, "count": t.count, "encoding": getattr(t, "encoding", None)} for t in infos]
    if as_json:
        for r in rows:
            _emit_json(r)
        return
    table = Table("topic", "type", "count", "encoding", title=str(log))
    for r in rows:
        table.add_row(r["topic"], r["type"], "?" if r["count"] is None else str(r["count"]), r["encoding"] or "")
    out.print(table)


@app.command()
def info(
    store: Annotated[Path, typer.Argument(help="store folder written by `datagraph build`")],
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as one JSON object")] = False,
) -> None:
    """Summarise a store: nodes, edges, extent, path length, scans, log, topic.

    Example: [bold]datagraph info building.datagraph --json[/bold]
    """
    from .store import load_store

    try:
        summary = load_store(store).info()
    except DatagraphError as exc:
        raise _fail(exc) from None
    if as_json:
        _emit_json(summary)
        return
    table = Table("field", "value", title=str(store), show_header=False)
    for k, v in summary.items():
        table.add_row(k, v if isinstance(v, str) else json.dumps(v, default=_json_default))
    out.print(table)


@app.command()
def simulate(
    output: Annotated[Path, typer.Argument(help="the .mcap log to write (ground truth and scene JSON beside it)")],
    rooms: Annotated[int, typer.Option(help="rooms off the corridor")] = 6,
    seed: Annotated[int, typer.Option(help="random seed (same seed, same log)")] = 0,
) -> None:
    """Write a simulated building scan (ROS 2 MCAP, 16-beam lidar) for demos and benchmarks.

    Example: [bold]datagraph simulate big.mcap --rooms 100[/bold]
    """
    from .simulate import simulate_log

    try:
        res = simulate_log(output, rooms=rooms, seed=seed)
    except DatagraphError as exc:
        raise _fail(exc) from None
    _emit_json({k: (str(v) if isinstance(v, Path) else v) for k, v in vars(res).items()})


def main() -> None:
    """Console-script entry point: no tracebacks for expected errors, exit 130 on Ctrl-C."""
    try:
        app()
    except KeyboardInterrupt:
        err.print("interrupted")
        sys.exit(130)
    except DatagraphError as exc:  # raised outside a command's own handler
        err.print(f"error: {exc}")
        sys.exit(exc.exit_code)
    except Exception as exc:  # a bug: one line, the traceback only on request
        if os.environ.get("DATAGRAPH_DEBUG"):
            raise
        err.print(f"internal error: {type(exc).__name__}: {exc} (set DATAGRAPH_DEBUG=1 for the traceback)")
        sys.exit(1)


if __name__ == "__main__":
    main()
