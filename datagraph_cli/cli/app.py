"""The `datagraph` command line: a thin layer over the library API.

Data (tables, JSON lines) goes to stdout; progress, warnings and errors go to stderr (``output``).
Every expected failure is one line ``error: ...`` on stderr and a non-zero exit code: a command lets
the library's DatagraphError through and ``main`` prints it in the CLI's option names.
"""

# No `from __future__ import annotations` here: typer reads the options from real annotation objects.

import contextlib
import errno
import functools
import os
import shlex
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, cast

import typer

from datagraph_cli.ask.aggregate import MERGE_RADIUS
from datagraph_cli.cli.options import (
    AskOptions,
    Command,
    Group,
    NearAllOpt,
    NearOpt,
    QuestionArg,
    StoreArg,
    ask_options,
    backend_options,
    file_in_the_way,
)
from datagraph_cli.cli.output import (
    AnswerPrinter,
    ProgressBar,
    StdoutClosed,
    data,
    emit_json,
    error,
    note,
    print_aggregate,
    printable,
    table,
    tsv,
    warning,
)
from datagraph_cli.errors import DatagraphError, InputError, LMMError, StoreError

if TYPE_CHECKING:  # the formats import pydantic: only where a command runs
    from datagraph_cli.formats.graph import HealthSummary, LoopClosureSummary, StoreInfo

app = typer.Typer(
    name="datagraph",
    help="Post-mission review of robot lidar logs: build a datagraph of places with KISS-ICP, then ask an "
    "LMM about them node by node.\n\nExample: [bold]datagraph build sample_logs/building.mcap && "
    "datagraph query-near building.datagraph 'is there a person lying on the floor?' --node 0 --stop-on-found[/bold]",
    rich_markup_mode="rich",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    suggest_commands=False,  # click suggests a near command name itself: once is enough
    context_settings={"help_option_names": ["-h", "--help"]},  # the subcommands inherit it
    cls=Group,
)
cache_app = typer.Typer(
    help="Manage the answer cache of a store.\n\nExample: [bold]datagraph cache clear building.datagraph[/bold]",
    no_args_is_help=True,
    rich_markup_mode="rich",
    cls=Group,
)
app.add_typer(cache_app, name="cache")


def _version(value: bool) -> None:
    if value:
        from datagraph_cli import __version__

        data(f"datagraph {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="print the version and exit")
    ] = False,
) -> None:
    pass


LOG_HELP = "ROS 2 .mcap, ROS 1 .mcap, ROS 1 .bag, or ROS 2 bag folder"
LogArg = Annotated[Path, typer.Argument(help=LOG_HELP)]
BuildLogArg = Annotated[Path | None, typer.Argument(help=f"{LOG_HELP} (none with --print-config)", show_default=False)]


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C is: the work in progress is cleaned up on the way out (exit 143)."""


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """While inside: SIGTERM raises Terminated in the main thread, so cleanup runs as for Ctrl-C."""

    def raise_terminated(signum: int, frame: Any) -> None:
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _interrupted_code(exc: KeyboardInterrupt) -> int:
    """The shell's exit code for the signal: 143 for SIGTERM, 130 for Ctrl-C (SIGINT)."""
    return 128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)


def _write_error(exc: OSError, target: object, flag: str) -> InputError:
    """An OSError while writing ``target`` (a full disk, a read-only or unwritable folder, a file in the
    way) as one line naming the target, the reason and the option to change."""
    if exc.errno == errno.ENOSPC:
        return InputError(f"cannot write {target}: no space left on the device; free space or choose another {flag}")
    blocker = file_in_the_way(Path(str(target)))
    if isinstance(exc, (FileExistsError, NotADirectoryError)) and blocker is not None:
        reason = f"{blocker} is a file, not a folder"
    else:
        named = exc.filename and str(exc.filename) != str(target)
        reason = f"{exc.filename}: {exc.strerror or exc}" if named else str(exc.strerror or exc)
    return InputError(f"cannot write {target}: {reason}; choose another {flag}")


def _parse_ids(text: str, name: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"{name} {text!r} is not a comma-separated list of node ids, e.g. {name} 3,4,9") from None


def _parse_floats(text: str, name: str, n: tuple[int, ...]) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"{name} {text!r} is not a comma-separated list of numbers, e.g. {name} 3.5,-2") from None
    if len(vals) not in n:
        raise InputError(f"{name} takes {' or '.join(map(str, n))} numbers, got {len(vals)}: {text!r}")
    return vals


# ---------------------------------------------------------------------------------------------
# build / topics / info / simulate
# ---------------------------------------------------------------------------------------------
# Long only by its options (one typer declaration each); the work is the library's.
@app.command(cls=Command)
def build(
    ctx: typer.Context,
    log: BuildLogArg = None,
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="store folder (default: <log stem>.datagraph here)")
    ] = None,
    config_file: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="YAML file of the build's configuration (as --print-config prints it); options given beside "
            "it override its values",
        ),
    ] = None,
    print_config: Annotated[
        bool,
        typer.Option("--print-config", help="print the effective configuration as YAML (a --config file) and exit"),
    ] = False,
    topic: Annotated[str | None, typer.Option(help="PointCloud2 topic (default: the only one in the log)")] = None,
    voxel_size: Annotated[float, typer.Option(help="KISS-ICP voxel size, m (indoor default; cost ~1/voxel^2)")] = 0.3,
    max_range: Annotated[float, typer.Option(help="ignore points farther than this, m")] = 30.0,
    min_range: Annotated[float, typer.Option(help="ignore points nearer than this (robot body), m")] = 0.4,
    no_deskew: Annotated[
        bool, typer.Option("--no-deskew", help="do not motion-compensate with per-point times")
    ] = False,
    node_spacing: Annotated[
        float, typer.Option(help="new node when farther than this from every visible node, m")
    ] = 3.0,
    snapshot_radius: Annotated[
        float, typer.Option(help="a node keeps points within this horizontal radius of the robot while there, m")
    ] = 5.0,
    max_points_per_node: Annotated[int, typer.Option(help="point budget of one node's PLY (LMM context size)")] = 40000,
    no_loop_closure: Annotated[
        bool,
        typer.Option("--no-loop-closure", help="no loop closure: places cut from KISS-ICP's poses as registered"),
    ] = False,
    local_map_length: Annotated[
        float, typer.Option(help="loop closure compares local maps of this much path, m (buildings: 5-10)")
    ] = 10.0,
    strict: Annotated[
        bool,
        typer.Option(
            "--strict",
            help="exit 2 (no store) where the build would warn that loop closures were dropped as implausible",
        ),
    ] = False,
    camera: Annotated[
        list[str] | None,
        typer.Option(
            "--camera",
            help="Image/CompressedImage topic whose keyframes the nodes keep (repeatable; default: every image "
            "topic but a lidar's own range/intensity pictures)",
        ),
    ] = None,
    no_camera: Annotated[bool, typer.Option("--no-camera", help="read no camera image")] = False,
    camera_keyframes: Annotated[int, typer.Option(help="camera keyframes per node and camera")] = 4,
    camera_extrinsic: Annotated[
        list[str] | None,
        typer.Option(
            "--camera-extrinsic",
            metavar="TOPIC=x,y,z,qx,qy,qz,qw",
            help="the camera of image TOPIC in the lidar frame: its optical frame's position (m) and unit quaternion "
            "(z along the optical axis, x right, y down); wins over the log's /tf_static (repeatable)",
        ),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="replace an existing store")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as one JSON object")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")] = False,
) -> None:
    """Run KISS-ICP over a lidar log, close loops (map-closures + gtsam), and cut the optimised
    trajectory into a datagraph store.

    Example: [bold]datagraph build sample_logs/building.mcap -o building.datagraph[/bold]

    The configuration: [bold]datagraph build --print-config > build.yaml[/bold], edit it, then
    [bold]datagraph build sample_logs/building.mcap --config build.yaml[/bold]
    """
    from datagraph_cli.build.config_file import config_yaml
    from datagraph_cli.build.pipeline import build_datagraph
    from datagraph_cli.cli.options import build_config, given_build_options

    # Every option of the configuration is read from ctx (which says whether it was given): the
    # parameters above are what typer shows in --help.
    config = build_config(config_file, given_build_options(ctx))
    if print_config:
        for line in config_yaml(config).splitlines():
            data(line)
        return
    if log is None:
        raise InputError("no LOG to build; give one, e.g. datagraph build sample_logs/building.mcap")
    progress = None if quiet else ProgressBar()
    try:
        with _sigterm_as_interrupt():
            result = build_datagraph(
                log,
                output,
                config,
                force=force,
                on_progress=progress.update if progress else None,
                on_warning=warning,
            )
    except KeyboardInterrupt as exc:
        if progress:
            progress.close()  # before the note: the bar's last line is drawn on stop
        note("interrupted: the partial store was removed, nothing written")
        raise typer.Exit(_interrupted_code(exc)) from None
    except OSError as exc:
        # The log is read through LogError; an OSError left is the store's folder that cannot be written.
        raise _write_error(exc, output or "the store", "-o") from None
    finally:
        if progress:
            progress.close()
    summary = {
        "store": str(result.store),
        "nodes": result.nodes,
        "edges": result.edges,
        "scans_read": result.scans_read,
        "scans_registered": result.scans_registered,
        "path_length_m": round(result.path_length_m, 2),
        "truncated": result.truncated,
        "loop_closures": result.loop_closures,
        "keyframes": result.keyframes,
        "timings_s": {k: round(v, 3) for k, v in result.timings.items()},
    }
    if as_json:
        emit_json(summary)
    else:
        data(
            f"built {result.store}: {result.nodes} nodes, {result.edges} edges from "
            f"{result.scans_registered}/{result.scans_read} scans, path {result.path_length_m:.1f} m"
            + (f", {result.loop_closures} loop closures" if result.loop_closures is not None else "")
            + (f", {result.keyframes} camera keyframes" if result.keyframes is not None else "")
            + f" in {result.timings['total']:.1f} s"
        )


@app.command(cls=Command)
def topics(
    log: LogArg,
    as_json: Annotated[bool, typer.Option("--json", help="one JSON object per topic")] = False,
) -> None:
    """List a log's topics, message types and counts (like `ros2 bag info`).

    Example: [bold]datagraph topics sample_logs/building.mcap[/bold]
    """
    from datagraph_cli.io.backend import POINTCLOUD2
    from datagraph_cli.io.camera_info import CAMERA_INFO, TF_MESSAGE, TF_STATIC
    from datagraph_cli.io.images import IMAGE_TYPES
    from datagraph_cli.io.logs import open_log

    with open_log(log) as reader:
        infos = reader.topics()

    def role(name: str, msgtype: str) -> str | None:  # what `build` reads it as
        if msgtype == TF_MESSAGE and name == TF_STATIC:
            return "extrinsic"
        roles = {POINTCLOUD2: "lidar", CAMERA_INFO: "calibration"}
        return "camera" if msgtype in IMAGE_TYPES else roles.get(msgtype)

    if as_json:
        for t in infos:
            emit_json(
                {
                    "topic": t.name,
                    "type": t.msgtype,
                    "count": t.count,
                    "encoding": getattr(t, "encoding", None),
                    "role": role(t.name, t.msgtype),
                }
            )
        return
    rows = [
        [
            t.name,
            t.msgtype,
            "?" if t.count is None else str(t.count),
            getattr(t, "encoding", None) or "",
            role(t.name, t.msgtype) or "",
        ]
        for t in infos
    ]
    table("topic", "type", "count", "encoding", "role", rows=rows, title=str(log))


@app.command(cls=Command)
def info(
    store: StoreArg,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as one JSON object")] = False,
) -> None:
    """Summarise a store: nodes, edges, extent, path length, scans, log, topic.

    Example: [bold]datagraph info building.datagraph --json[/bold]
    """
    from datagraph_cli.graph.store import load_store

    summary = load_store(store).info()
    if as_json:
        emit_json(summary.to_json())
        return
    scans, log = summary.scans, summary.log
    skipped = scans.skipped()
    edges_by_kind = ", ".join(f"{v} {k}" for k, v in summary.edges_by_kind.items()) or "none"
    rows = [
        ("nodes", str(summary.nodes)),
        ("edges", f"{summary.edges} ({edges_by_kind})"),
        ("components", str(summary.components)),
        ("node extent", " x ".join(f"{v:.1f}" for v in summary.extent_m) + " m"),
        ("path length", f"{summary.path_length_m:.1f} m" if summary.path_length_m is not None else "?"),
        (
            "scans",
            f"{_or_unknown(scans.read)} read, {_or_unknown(scans.registered)} registered"
            + (f", skipped: {', '.join(f'{v} {k}' for k, v in skipped.items())}" if skipped else ""),
        ),
        ("time span", _time_span(summary.time_span, summary.duration_s)),
        ("log", f"{_or_unknown(log.path)} (sha256 {(log.sha256 or '')[:12]})"),
        ("topic", str(summary.topic)),
        ("points", f"{summary.points} in node snapshots"),
        ("truncated", "yes: built from the complete messages before the cut" if summary.truncated else "no"),
        ("loop closure", _loop_closure_line(summary.loop_closure)),
        ("odometry", _health_line(summary.odometry_health)),
        ("camera", _camera_line(summary)),
        ("format", f"store format {summary.format_version}, datagraph {summary.datagraph_version}"),
    ]
    table("field", "value", rows=[list(r) for r in rows], title=str(store), show_header=False)


def _camera_line(summary: "StoreInfo") -> str:
    """Each camera's keyframes, and whether what a model points at in them can be placed by the lidar."""
    if not summary.cameras:
        return "none (built without camera images)"
    extrinsic = {"tf_static": "extrinsic from /tf_static", "option": "extrinsic given", None: "no extrinsic"}
    choice = {"cover": ", chosen to show the lidar cloud", "spread": ", spread in heading and time", None: ""}
    return "; ".join(
        f"{c.topic}: {c.keyframes} keyframes{choice[c.choice]}, {'calibrated' if c.calibrated else 'no CameraInfo'}, "
        f"{extrinsic[c.extrinsic]}"
        + ("" if c.calibrated and c.extrinsic else " (what a model points at keeps the node's position)")
        for c in summary.cameras
    )


def _or_unknown(value: object) -> str:
    return "?" if value is None else str(value)


def _time_span(span: tuple[float, float] | None, duration_s: float | None) -> str:
    if span is None:
        return "?"
    return f"{span[0]:.3f} - {span[1]:.3f} s ({duration_s or 0:.1f} s)"


def _loop_closure_line(lc: "LoopClosureSummary | None") -> str:
    """None: a store built before loop closure was recorded."""
    if lc is None:
        return "not recorded (store built before loop closure)"
    if not lc.enabled:
        return "off"
    return (
        f"{lc.accepted or 0} closures of {lc.candidates or 0} candidates between "
        f"{lc.local_maps or 0} local maps; largest correction {lc.largest_correction_m or 0:.2f} m / "
        f"{lc.largest_correction_deg or 0:.1f} deg"
        + ("; closures dropped as implausible (loop_closure.fallbacks)" if lc.plausible is False else "")
        + (
            "; every closure agrees with the odometry within its precision: the odometry is kept"
            if lc.applied is False and lc.accepted
            else ""
        )
    )


def _health_line(health: "HealthSummary | None") -> str:
    """None: a store built before odometry health was recorded."""
    if health is None:
        return "not recorded (store built before odometry health)"
    repaired = (
        f"; repaired at {', '.join(f'{a:.1f}-{b:.1f} s' for a, b in health.repaired)} (re-registered: not degraded)"
        if health.repaired
        else ""
    )
    if not health.degraded:
        return ("no degraded span left" if health.repaired else "no degraded span found") + repaired
    spans = ", ".join(f"{a:.1f}-{b:.1f} s" for a, b in health.spans)
    nodes = health.degraded_nodes
    return (
        f"DEGRADED at {spans} into the log; {len(nodes)} node(s) marked degraded ({', '.join(map(str, nodes))})"
        + repaired
    )


@app.command(cls=Command)
def simulate(
    output: Annotated[Path, typer.Argument(help="the .mcap log to write (ground truth and scene JSON beside it)")],
    rooms: Annotated[int, typer.Option(help="rooms off the corridor (at least 6)")] = 8,
    seed: Annotated[int, typer.Option(help="random seed (same seed, same log)")] = 7,
    laps: Annotated[int, typer.Option(help="times the drive is repeated (revisits: loop closure's test)")] = 1,
    layout: Annotated[
        str,
        typer.Option(
            "--layout",
            help="offices (every room an office: the sample log), mixed (wards, storage, halls, junctions: "
            "the eval testbed) or ward (a hospital floor: every room a ward)",
        ),
    ] = "offices",
    designs: Annotated[
        int, typer.Option(help="rooms that look alike: each side's rooms take this many designs in turn (0: none)")
    ] = 0,
    sensor: Annotated[
        str,
        typer.Option(help="vlp16 (VLP-16-like, the sample) or os-32 / os-64 / os-128 (Ouster-like, 48-byte points)"),
    ] = "vlp16",
    columns: Annotated[
        int | None,
        typer.Option(help="firings per revolution (vlp16: 150 default, ~900 real density; Ouster-like: 512/1024/2048)"),
    ] = None,
    rate: Annotated[
        float | None, typer.Option(help="revolutions per second (default: vlp16 5, Ouster-like 10)")
    ] = None,
    max_range: Annotated[float, typer.Option(help="lidar range (m): farther surfaces give no return")] = 100.0,
    vibration: Annotated[
        float, typer.Option(help="platform pitch/roll oscillation at 3-9 Hz, degrees (0: a smooth chassis)")
    ] = 0.0,
    azimuth_jitter: Annotated[float, typer.Option(help="each column's azimuth error, degrees (1 sigma)")] = 0.0,
    range_noise: Annotated[
        float | None, typer.Option(help="range noise, m (1 sigma; default: vlp16 0.015, Ouster-like 0.02)")
    ] = None,
    dropout: Annotated[float, typer.Option(help="share of returns lost (0-0.9)")] = 0.0,
    speed: Annotated[float, typer.Option(help="the robot's top speed (m/s)")] = 1.0,
    max_scans: Annotated[int | None, typer.Option(help="stop after this many scans (default: the whole route)")] = None,
    camera: Annotated[
        bool,
        typer.Option(
            "--camera",
            help="also a forward RGB camera (320x240 JPEG CompressedImage on /camera/front/image/compressed)",
        ),
    ] = False,
    camera_rate: Annotated[float, typer.Option(help="the camera's frame rate with --camera, Hz (2-5)")] = 2.0,
    force: Annotated[bool, typer.Option("--force", help="replace existing output files")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")] = False,
) -> None:
    """Write a simulated building scan (ROS 2 MCAP, a spinning lidar) with its ground truth, for demos,
    eval and benchmarks; the summary as JSON on stdout, a progress bar on stderr.

    Example: [bold]datagraph simulate sim.mcap --rooms 6 --max-scans 50[/bold]

    With a camera: [bold]datagraph simulate cam.mcap --rooms 6 --max-scans 30 --camera[/bold]

    A hard testbed, cut short: [bold]datagraph simulate ward.mcap --layout ward --rooms 13 --laps 3 --sensor
    os-32 --columns 512 --vibration 2 --azimuth-jitter 0.05 --max-scans 20[/bold]
    """
    from datagraph_cli.sim.simulate import simulate_log

    progress = None if quiet else ProgressBar("simulating")
    try:
        res = simulate_log(
            output,
            rooms=rooms,
            seed=seed,
            laps=laps,
            columns=columns,
            rate_hz=rate,
            max_range=max_range,
            speed=speed,
            max_scans=max_scans,
            progress=progress.update if progress else None,
            force=force,
            layout=layout,
            sensor=sensor,
            designs=designs,
            vibration_deg=vibration,
            azimuth_jitter_deg=azimuth_jitter,
            range_noise=range_noise,
            dropout=dropout,
            camera=camera,
            camera_rate_hz=camera_rate,
        )
    finally:
        if progress:
            progress.close()
    emit_json(res.to_json())


# ---------------------------------------------------------------------------------------------
# query-near / query-path / query-all
# ---------------------------------------------------------------------------------------------
def _load_asked_store(command: str, store: Path, question: str) -> Any:
    """The store a query asks; a question that names the store while the store argument does not
    exist is the two arguments swapped, and said so."""
    from datagraph_cli.graph.store import GRAPH_FILE, load_store

    if not store.exists() and (Path(question) / GRAPH_FILE).is_file():
        raise InputError(
            f"no store at {store}, but the question {question} is a store: the arguments are swapped; "
            f"the store comes first: datagraph {command} {shlex.quote(question)} {shlex.quote(str(store))} ..."
        )
    return load_store(store)


def _node_spacing(store: Any) -> float | None:
    """The --node-spacing the store was built with (its provenance), or None when it does not say."""
    seg = store.provenance.segmentation
    return None if seg is None or seg.node_spacing is None or seg.node_spacing <= 0 else seg.node_spacing


def _print_answers(run: Any, printer: AnswerPrinter, what: str) -> int:
    """Drain a QueryRun through the printer, then the run's summary on stderr; the exit code.

    On an LMM failure what was printed stays (and is cached) and the code is the error's."""
    code = 0
    with run:  # however the loop ends (a closed stdout too), the pending work is cancelled
        try:
            for r in run:
                printer(r)
        except LMMError as exc:
            printer.close()
            error(exc, f" ({len(printer.rows)} answer(s) printed before the failure are kept and cached)")
            code = exc.exit_code
        except KeyboardInterrupt:
            printer.close()
            run.close()
            note(f"interrupted after {len(printer.rows)} answer(s)")
            code = 130
        finally:
            printer.close()
    s = run.stats
    asked = f"{s.nodes}/{s.total} nodes asked, {s.found} found"
    if s.repeats:  # routes share nodes: a node is asked once, its answer repeated along the other routes
        distinct = {r.node for r in printer.rows}
        found = {r.node for r in printer.rows if r.found}
        asked = f"{len(distinct)} distinct nodes asked in {s.nodes}/{s.total} steps along the routes"
        asked += f", {len(found)} found"
    note(
        f"{what}: {asked}, {s.calls} LMM calls, "
        f"{s.cache_hits} cache hits, {s.errors} node errors"
        + (f", stopped: {s.stopped}" if s.stopped else "")
        + f", {s.elapsed_s:.2f} s"
    )
    return code


@app.command("query-near", cls=Command)
@ask_options
def query_near_cmd(
    store: StoreArg,
    question: QuestionArg,
    node: Annotated[int | None, typer.Option("--node", help="start node id (the agent's place)")] = None,
    near: NearOpt = None,
    order: Annotated[
        str, typer.Option("--order", help="hops: breadth-first (ties by distance); metric: travel distance along edges")
    ] = "hops",
    max_nodes: Annotated[int | None, typer.Option("--max-nodes", help="ask at most N nodes")] = None,
    max_hops: Annotated[int | None, typer.Option("--max-hops", help="ask nodes at most H edges away")] = None,
    radius: Annotated[float | None, typer.Option("--radius", help="ask nodes within this travel distance, m")] = None,
    *,
    ask: AskOptions,
) -> None:
    """Algorithm 1: ask QUESTION of every node outward from a start node, nearest first.

    Example: [bold]datagraph query-near building.datagraph "is there a person lying on the floor?" --node 0 --stop-on-found --json[/bold]
    """  # noqa: E501 - the example is one command line
    from datagraph_cli.ask.queries import query_near
    from datagraph_cli.graph.traverse import nearest_node

    st = _load_asked_store("query-near", store, question)
    xyz = _parse_floats(near, "--near", (2, 3)) if near is not None else None
    with ask.asking(st) as asking:
        run, plan = query_near(
            st,
            question,
            asking,
            node=node,
            near=xyz,
            order=cast(Literal["hops", "metric"], order),  # query_near checks it
            max_nodes=max_nodes,
            max_hops=max_hops,
            radius=radius,
            stop_on_found=ask.stop_on_found,
        )
        start: dict[str, Any] = {"node": plan.start}
        what = f"query-near from node {plan.start}"
        if xyz is not None:
            start["distance_m"] = round(nearest_node(st.graph, xyz)[1], 3)
            what += f" ({start['distance_m']:.1f} m from --near {near})"
            spacing = _node_spacing(st)
            if spacing is not None and start["distance_m"] > 2 * spacing:
                warning(
                    f"the nearest node to --near {near} is node {plan.start}, {start['distance_m']:.1f} m away "
                    f"(nodes are about {spacing:g} m apart): the point is outside the mapped area; check its "
                    "coordinates (odometry frame, m; `datagraph info` gives the node extent)"
                )
        printer = AnswerPrinter(
            ask.as_json,
            f"{question}  (from node {plan.start})",
            path_mode=False,
            extra={"store_id": st.store_id, "start": start},
        )
        code = _print_answers(run, printer, what)
        # After the run: the plan's counts wait for the graph search, which the first call does not.
        if plan.unreachable:
            note(f"note: {plan.unreachable} node(s) are not connected to node {plan.start} and are not asked")
    if code:
        raise typer.Exit(code)


@app.command("query-path", cls=Command)
@ask_options
def query_path_cmd(
    store: StoreArg,
    question: QuestionArg,
    path: Annotated[
        str | None,
        typer.Option("--path", help="node ids along the route, e.g. 3,4,9,10 (each pair must be an edge)"),
    ] = None,
    source: Annotated[
        int | None, typer.Option("--from", help="route start node (shortest path by edge length)")
    ] = None,
    target: Annotated[int | None, typer.Option("--to", help="route end node")] = None,
    routes: Annotated[
        int | None,
        typer.Option(
            "--routes",
            help="answer along the K shortest distinct routes (K <= 20), then one route_summary (verdict) per route",
        ),
    ] = None,
    *,
    ask: AskOptions,
) -> None:
    """Algorithm 2: ask QUESTION of every node along a route, in order; compare K routes with --routes.

    Example: [bold]datagraph query-path building.datagraph "is the way blocked?" --from 0 --to 7 --routes 2[/bold]
    """
    from datagraph_cli.ask.queries import query_path, route_verdicts

    st = _load_asked_store("query-path", store, question)
    ids = _parse_ids(path, "--path") if path is not None else None
    with ask.asking(st) as asking:
        run, plan = query_path(
            st,
            question,
            asking,
            path=ids,
            source=source,
            target=target,
            routes=1 if routes is None else routes,
            stop_on_found=ask.stop_on_found,
        )
        if plan.exhausted:
            note(f"note: only {len(plan.routes)} distinct route(s) exist, fewer than the {plan.requested} asked for")
        printer = AnswerPrinter(ask.as_json, question, path_mode=True, extra={"store_id": st.store_id})
        code = _print_answers(run, printer, "query-path")
    # One route_summary per route exactly when --routes is given (whatever K, also after --stop-on-found
    # or a failure: routes not asked to the end are "unknown"), as JSON lines, TSV lines or a table.
    verdicts = route_verdicts(plan, printer.rows) if routes is not None else []
    if ask.as_json:
        from datagraph_cli.formats.answers import RouteSummaryLine

        for v in verdicts:
            emit_json(RouteSummaryLine.model_validate({"route_summary": v, "store_id": st.store_id}).to_json())
    elif verdicts and not sys.stdout.isatty():
        for v in verdicts:
            tsv(
                "route_summary",
                v["route"],
                f"{v['length_m']:.1f}",
                ",".join(map(str, v["nodes"])),
                v["asked"],
                ",".join(map(str, v["found_at"])) or "-",
                v["verdict"],
            )
    elif verdicts:
        rows = [
            [
                str(v["route"]),
                f"{v['length_m']:.1f}",
                ",".join(map(str, v["nodes"])),
                str(v["asked"]),
                ",".join(map(str, v["found_at"])) or "-",
                v["verdict"],
            ]
            for v in verdicts
        ]
        table("route", "length m", "nodes", "asked", "found at", "verdict", rows=rows, title="routes")
    if code:
        raise typer.Exit(code)


@app.command("query-all", cls=Command)
@ask_options
def query_all_cmd(
    store: StoreArg,
    question: QuestionArg,
    aggregate: Annotated[
        str | None,
        typer.Option(
            "--aggregate",
            help="count (default for how many / count / number of), list (every object with its position) "
            "or any (found anywhere: stop at the first yes)",
        ),
    ] = None,
    nodes: Annotated[str | None, typer.Option("--nodes", help="ask only these node ids, e.g. 1,2,5")] = None,
    near: NearAllOpt = None,
    radius: Annotated[
        float | None, typer.Option("--radius", help="ask only nodes within this straight distance of --near, m")
    ] = None,
    merge_radius: Annotated[
        float,
        typer.Option("--merge-radius", help="detections of one label without sizes nearer than this are one object, m"),
    ] = MERGE_RADIUS,
    *,
    ask: AskOptions,
) -> None:
    """Ask QUESTION of every node (or --nodes, or those within --radius of --near), then one aggregate:
    every detection merged in the odometry frame, so a thing seen from two places is counted once.

    Example: [bold]datagraph query-all building.datagraph "how many gas cylinders?"[/bold]
    """
    from datagraph_cli.ask.queries import all_aggregate, query_all_run

    st = _load_asked_store("query-all", store, question)
    ids = _parse_ids(nodes, "--nodes") if nodes is not None else None
    xyz = _parse_floats(near, "--near", (2, 3)) if near is not None else None
    mode = cast(Literal["count", "list", "any"] | None, aggregate)  # query_all_run checks it
    with ask.asking(st) as asking:
        select: dict[str, Any] = {"nodes": ids, "near": xyz, "radius": radius}
        run, plan = query_all_run(
            st, question, asking, aggregate=mode, merge_radius=merge_radius, stop_on_found=ask.stop_on_found, **select
        )
        if not plan.visits:
            warning(f"no node lies within --radius {radius:g} m of --near {near}: nothing is asked")
        extra = {"store_id": st.store_id}
        printer = AnswerPrinter(ask.as_json, question, path_mode=False, extra=extra, all_mode=True)
        code = _print_answers(run, printer, f"query-all ({plan.mode})")
        print_aggregate(all_aggregate(question, plan, run, printer.rows), ask.as_json, extra)
    if code:
        raise typer.Exit(code)


# ---------------------------------------------------------------------------------------------
# prepare / cache / render
# ---------------------------------------------------------------------------------------------
@app.command(cls=Command)
def prepare(
    store: StoreArg,
    image_size: Annotated[
        int, typer.Option("--lmm-image-size", help="pixel size of each view, as the queries will use it")
    ] = 512,
    workers: Annotated[
        int | None, typer.Option("--workers", help="processes rendering in parallel (default: one per CPU core)")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as one JSON object")] = False,
    quiet: Annotated[bool, typer.Option("-q", "--quiet", help="no progress on stderr")] = False,
) -> None:
    """Render every node's LMM payload (geometry summary + top and oblique PNG views) into the store's
    cache ahead of time, so the first question on the store waits only on the model (openai backend).

    Question- and model-independent; nodes already prepared are skipped; nothing is sent anywhere.

    Example: [bold]datagraph build sample_logs/building.mcap -o building.datagraph && datagraph prepare building.datagraph[/bold]
    """  # noqa: E501 - the example is one command line
    from datagraph_cli.ask.prepare import prepare_store
    from datagraph_cli.graph.store import load_store

    if workers is not None and workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    progress = ProgressBar("preparing", "nodes", transient=True) if not quiet and sys.stderr.isatty() else None
    try:
        st = load_store(store)
        try:
            res = prepare_store(
                st, image_size=image_size, workers=workers, on_progress=progress.update if progress else None
            )
        finally:
            if progress is not None:
                progress.close()
    except KeyboardInterrupt:
        note("interrupted: the payloads prepared so far stay in the cache")
        raise typer.Exit(130) from None
    if as_json:
        emit_json(res.to_json())
    else:
        data(
            f"{res.prepared} node payload(s) prepared, {res.cached} already cached, {len(res.failed)} failed "
            f"({res.bytes / 1e6:.1f} MB, {res.workers} worker(s), {res.elapsed_s:.1f} s)"
        )
    if res.failed:
        first = min(res.failed)
        error(
            DatagraphError(
                f"{len(res.failed)} node(s) could not be prepared (first: {res.failed[first]}); the others are cached"
            )
        )
        raise typer.Exit(1)


@cache_app.command("clear", cls=Command)
def cache_clear(store: StoreArg) -> None:
    """Remove every cached answer and prepared payload of a store (and say how many of each).

    Example: [bold]datagraph cache clear building.datagraph[/bold]
    """
    from datagraph_cli.ask.cache import open_cache
    from datagraph_cli.graph.store import load_store

    cache = open_cache(load_store(store))
    assert cache is not None  # open_cache returns None only when the cache is disabled
    with cache:
        try:
            payloads = cache.payload_count()
        except StoreError:
            payloads = 0  # not a datagraph cache: clear moves it aside, nothing of ours was in it
        removed = cache.clear()
    note(f"removed {removed} cached answer(s) and {payloads} prepared payload(s)")


@app.command(cls=Command)
def render(
    store: StoreArg,
    output: Annotated[Path, typer.Option("-o", "--output", help="PNG file to write")],
    answers: Annotated[
        Path | None,
        typer.Option(
            "--answers",
            help="the --json output of query-near/query-path: colour nodes by answer, mark start and routes",
        ),
    ] = None,
    node: Annotated[
        int | None,
        typer.Option("--node", help="render this node's views (and camera keyframes) exactly as the LMM receives them"),
    ] = None,
    size: Annotated[
        int | None,
        typer.Option("--size", help="pixels: long side of the map (1600; 256..8192) or each node view (512; 16..4096)"),
    ] = None,
) -> None:
    """Draw the datagraph as a top-down map (points, trajectory, nodes, edges, answers), or one node's views.

    Example: [bold]datagraph query-near building.datagraph "person lying?" --node 0 --json > answers.jsonl && datagraph render building.datagraph -o map.png --answers answers.jsonl[/bold]
    """  # noqa: E501 - the example is one command line
    from datagraph_cli.ask.answers import read_answers
    from datagraph_cli.graph.store import load_store
    from datagraph_cli.render.map import render_node_sheet, render_store_map

    if output.suffix.lower() != ".png":
        raise InputError(f"-o {output}: the picture is written as PNG; name it something.png")
    if output.is_dir():
        raise InputError(f"-o {output} is a folder; give the PNG file to write, e.g. -o {output / 'map.png'}")
    lo, hi, what = (16, 4096, "a node view") if node is not None else (256, 8192, "the map")
    if size is not None and not lo <= size <= hi:
        raise InputError(f"--size must be {lo}..{hi} px for {what}, got {size}")
    st = load_store(store)
    if not output.parent.is_dir() and file_in_the_way(output.parent) is None:  # said before the drawing
        raise InputError(f"-o {output}: the folder {output.parent} does not exist; create it or choose another -o")
    if node is not None:
        if answers is not None:
            raise InputError("--answers colours the map; it does not go with --node")
        from datagraph_cli.graph.ids import check_node

        check_node(st.nodes, node)
        img = render_node_sheet(st, node, size=size or 512)
    else:
        drawn = read_answers(answers, store_id=st.store_id) if answers else None
        img, _ = render_store_map(st, answers=drawn, size=size or 1600)
    try:
        img.save(output)
    except OSError as exc:
        if output.is_file():
            output.unlink()  # no half-written picture left behind
        raise _write_error(exc, output, "-o") from None
    note(f"wrote {output} ({img.width}x{img.height})")


# ---------------------------------------------------------------------------------------------
# eval
# ---------------------------------------------------------------------------------------------
@app.command("eval", cls=Command)
@backend_options
def eval_cmd(
    store: StoreArg,
    scene: Annotated[
        Path | None,
        typer.Option("--scene", help="the simulator's scene file (default: <log>_scene.json beside the store's log)"),
    ] = None,
    gt: Annotated[
        Path | None, typer.Option("--gt", help="the ground-truth trajectory (default: <log>_gt.tum beside the scene)")
    ] = None,
    questions: Annotated[
        Path | None,
        typer.Option("--questions", help="question set, YAML or JSON (default: made from the scene's labels)"),
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="one JSON object: every metric and the per-question rows")
    ] = False,
    markdown: Annotated[bool, typer.Option("--markdown", help="a Markdown report to paste")] = False,
    *,
    ask: AskOptions,
) -> None:
    """Measure how well a datagraph answers: put a question set to every node and score the answers
    against the simulator's ground truth (found node by node, stop-on-found hits, route verdicts, counts).
    Besides the mission backends, --lmm takes the reference backends oracle (perfect perception from the
    scene), always-yes and always-no.

    Example: [bold]datagraph eval building.datagraph --scene sample_logs/building_scene.json[/bold]
    """
    from datagraph_cli.eval.questions import default_questions, load_questions
    from datagraph_cli.eval.reference import REFERENCE_BACKENDS, reference_backend
    from datagraph_cli.eval.report import COLUMNS, rows
    from datagraph_cli.eval.report import markdown as as_markdown
    from datagraph_cli.eval.run import evaluate
    from datagraph_cli.eval.truth import load_truth
    from datagraph_cli.graph.store import load_store

    if as_json and markdown:
        raise InputError("--json and --markdown do not combine: choose one output")
    st = load_store(store)
    truth = load_truth(st, scene, gt)  # bad input is said before anything is asked
    for w in truth.warnings:
        warning(w)
    qs = load_questions(questions) if questions is not None else None
    reference = None
    name = (ask.lmm or "").strip().lower()
    if name in REFERENCE_BACKENDS:  # eval only: they answer from the ground truth
        if qs is None:
            qs = default_questions(truth.seen_labels)
        reference = reference_backend(name, truth, qs)

    def progress(row: Any) -> None:
        f1 = row.node.f1
        note(
            f"{row.question.id}: F1 {'-' if f1 is None else f'{f1:.2f}'}, {row.cost.calls} LMM calls, "
            f"{row.cost.cache_hits} cache hits, {row.cost.seconds:.1f} s"
        )

    with ask.asking(st, backend=reference) as asking:
        report = evaluate(st, asking, qs, truth=truth, on_question=progress)
    if as_json:
        emit_json(report.to_json())
    elif markdown:
        for line in as_markdown(report).splitlines():
            data(line)
    else:
        table(*COLUMNS, rows=rows(report), title=f"eval: {store} ({report.backend})")
        for s in report.shortfalls():
            note(f"short: {s['id']}: " + "; ".join(s["why"]))
    cov = report.image_coverage
    if cov is not None and not as_json and not markdown:
        share = "n/a" if cov.share is None else f"{cov.share:.2f}"
        note(
            f"image coverage: {share} ({cov.covered} of the {cov.seen} objects seen are in a keyframe of a node "
            "that sees them)"
        )
    c = report.cost
    note(f"eval: {len(report.questions)} questions, {c.calls} LMM calls, {c.cache_hits} cache hits, {c.seconds:.1f} s")


# ---------------------------------------------------------------------------------------------
# mcp
# ---------------------------------------------------------------------------------------------
@app.command("mcp", cls=Command)
@backend_options
def mcp_cmd(
    stores: Annotated[list[Path], typer.Argument(help="store folders to serve (each called by its folder name)")],
    http: Annotated[
        str | None,
        typer.Option(
            "--http",
            help="serve the streamable HTTP transport at [HOST:]PORT (host 127.0.0.1 unless given) instead of "
            "stdio; the endpoint is http://HOST:PORT/mcp",
        ),
    ] = None,
    *,
    ask: AskOptions,
) -> None:
    """Serve stores to an LLM agent as MCP tools (places, routes, views, and the three queries) over stdio.

    Answers come from the same backend and cache as the queries (--lmm, DATAGRAPH_LMM_URL, ...); with
    the builtin analyst nothing leaves the machine. Logs go to stderr. Tools and a client set-up: docs/mcp.md.

    Example: [bold]datagraph build sample_logs/building.mcap && datagraph mcp building.datagraph < /dev/null[/bold]
    """
    import logging

    import anyio

    from datagraph_cli.graph.store import load_store
    from datagraph_cli.serve.mcp import serve_http, serve_stdio
    from datagraph_cli.serve.tools import Served, Tools

    host, port = _parse_http(http) if http is not None else (None, None)
    settings = ask.check()  # bad options and settings are said now; each store's backend and cache are made
    # by the first call that asks it, so that the tool list waits only on the stores' graphs
    logging.basicConfig(stream=sys.stderr, level=logging.WARNING, format="datagraph mcp: %(levelname)s: %(message)s")
    with contextlib.ExitStack() as stack:
        served: list[Served] = []
        for path in stores:
            st = load_store(path)
            name, n = path.resolve().name, 2
            while name in {s.name for s in served}:
                name, n = f"{path.resolve().name}-{n}", n + 1
            served.append(Served(name, st, functools.partial(stack.enter_context, ask.asking(st))))
        tools = Tools(served)
        where = f"http://{host}:{port}/mcp" if host is not None else "stdio"
        backend = f"{settings.name} backend" + (f" {settings.model}" if settings.model else "")
        note(f"datagraph mcp: serving {', '.join(s.name for s in served)} on {where} ({backend})")
        if host is not None and host not in ("127.0.0.1", "localhost", "::1"):
            warning(f"--http {http}: the stores and their answers are served to every machine that reaches {host}")
        try:
            if host is not None and port is not None:
                anyio.run(serve_http, tools, host, port)  # uvicorn stops on SIGINT and SIGTERM itself
            else:
                with _sigterm_as_interrupt():  # the stores' caches are closed on the way out
                    anyio.run(serve_stdio, tools)
        except KeyboardInterrupt:
            note("datagraph mcp: stopped")


def _parse_http(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"--http {text!r} is not [HOST:]PORT with a port 1..65535, e.g. --http 127.0.0.1:8765")
    return host, int(port)


# ---------------------------------------------------------------------------------------------
# export
# ---------------------------------------------------------------------------------------------
@app.command(cls=Command)
def export(
    store: StoreArg,
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="the .mcap file to write, to open in Foxglove")
    ] = None,
    rerun: Annotated[
        Path | None,
        typer.Option(
            "--rerun",
            help="the .rrd file to write, for the Rerun viewer (needs: pip install 'datagraph\\[rerun]')",
        ),
    ] = None,
    answers: Annotated[
        list[Path] | None,
        typer.Option(
            "--answers",
            help="the --json output of query-near/query-path/query-all: colour nodes by answer, draw routes and "
            "the objects found (repeat for several files)",
        ),
    ] = None,
    no_clouds: Annotated[bool, typer.Option("--no-clouds", help="leave out the nodes' point clouds")] = False,
    no_images: Annotated[bool, typer.Option("--no-images", help="leave out the nodes' camera keyframes")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as one JSON object")] = False,
) -> None:
    """Write the store (places, edges, trajectories, point clouds, camera keyframes) and its answers as an MCAP of
    Foxglove's schemas (-o) and/or a Rerun recording (--rerun), stamped with the log's own times: open it beside the
    log.

    Example: [bold]datagraph query-all building.datagraph "how many gas cylinders?" --json > cylinders.jsonl && datagraph export building.datagraph -o review.mcap --answers cylinders.jsonl[/bold]
    """  # noqa: E501 - the example is one command line
    from datagraph_cli.review.foxglove import ExportResult, export_mcap

    if output is None and rerun is None:
        raise InputError("nothing to write: give -o review.mcap (Foxglove), --rerun review.rrd (Rerun), or both")
    if rerun is not None:
        # Everything that can be refused is refused before either file is written.
        from datagraph_cli.review.files import check_output
        from datagraph_cli.review.rerun import RerunResult, check_rerun_output, export_rerun, import_sdk

        import_sdk()
        check_rerun_output(rerun)
        if output is not None:
            check_output(output, ".mcap")
    res: ExportResult | None = None
    rrd: RerunResult | None = None
    writing = output
    try:
        with _sigterm_as_interrupt():
            if output is not None:
                res = export_mcap(store, output, answers or [], clouds=not no_clouds, images=not no_images)
            if rerun is not None:
                writing = rerun
                rrd = export_rerun(store, rerun, answers or [], clouds=not no_clouds, images=not no_images)
    except KeyboardInterrupt as exc:
        note(f"interrupted: {writing} was not written")
        raise typer.Exit(_interrupted_code(exc)) from None
    if as_json:
        emit_json(_export_summary(res, rrd))
        return
    for written in (res, rrd):
        if written is not None:
            data(written.summary())
    skipped = res.skipped if res is not None else rrd.skipped if rrd is not None else []
    for name in skipped:
        warning(f"the store has no {name} (built by an older datagraph): its trajectory is not in the export")


def _export_summary(res: Any, rrd: Any) -> dict[str, Any]:
    """The MCAP's summary (``output``, ``bytes``, ``messages`` null/empty when only --rerun was given),
    with ``rerun``: the .rrd's ``output``, ``bytes`` and ``entities`` (null without --rerun)."""
    if res is not None:
        out = res.to_json()
    else:
        out = {**rrd.to_json(), "output": None, "bytes": None, "messages": {}}
        out.pop("entities")
    out["rerun"] = None if rrd is None else {"output": str(rrd.output), "bytes": rrd.bytes, "entities": rrd.entities}
    return out


def main() -> None:
    """Console-script entry point: an expected error is one line and its exit code, a bug one line and
    exit 1 (the traceback with DATAGRAPH_DEBUG=1), a closed stdout (``| head``) a quiet exit 0. Typer
    itself exits 130 on Ctrl-C."""
    try:
        app()
    except StdoutClosed:
        # What is still buffered for the gone reader is dropped, so the interpreter's last flush is quiet.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        sys.exit(0)
    except DatagraphError as exc:
        error(exc)
        sys.exit(exc.exit_code)
    except Exception as exc:
        if os.environ.get("DATAGRAPH_DEBUG"):
            raise
        line = f"internal error: {type(exc).__name__}: {exc} (set DATAGRAPH_DEBUG=1 for the traceback)"
        try:
            note(line)
        except Exception:  # the fallback of the fallback: plain text, whatever the message holds
            sys.stderr.write(printable(line).encode("ascii", "backslashreplace").decode("ascii") + "\n")
        sys.exit(1)


if __name__ == "__main__":
    main()
