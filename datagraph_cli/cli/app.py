"""The `datagraph` command line: a thin layer over the library API.

Data (tables, JSON lines) goes to stdout; progress, warnings and errors go to stderr.
Every expected failure is one line ``error: ...`` on stderr and a non-zero exit code.
"""

# No `from __future__ import annotations` here: typer would eval every option's string annotation at
# each start (~10 ms for the nine commands); real annotation objects it reads directly.

import json
import os
import sys
from pathlib import Path
from typing import Annotated

# numpy's BLAS is held to one thread while any build or query runs (blas.single_thread), so start it
# that way: OpenBLAS otherwise starts a thread per core when numpy is imported, ~50 ms of CPU on the
# other core before the first answer (and in every payload worker). A user's own setting is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import typer  # noqa: E402

from datagraph_cli.errors import DatagraphError, InputError  # noqa: E402

# httpx imports its own command line (click, pygments and rich: ~50 ms, paid before the first LMM
# request) unless that import fails, when it installs a stub. This process never runs httpx's CLI.
sys.modules.setdefault("httpx._main", None)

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
cache_app = typer.Typer(
    help="Manage the answer cache of a store.\n\nExample: [bold]datagraph cache clear building.datagraph[/bold]",
    no_args_is_help=True,
    rich_markup_mode="rich",
)
app.add_typer(cache_app, name="cache")


class _LazyConsole:
    """A rich Console made on first use: a `--json` query prints its first answer without importing rich."""

    def __init__(self, **options) -> None:
        self._options, self._console = options, None

    @property
    def real(self):
        if self._console is None:
            from rich.console import Console

            self._console = Console(**self._options)
        return self._console

    def __getattr__(self, name: str):
        return getattr(self.real, name)

    def print(self, *objects, **kwargs) -> None:
        """Plain text straight to a stream that is not a terminal (what rich would write there too);
        anything with markup, styling or non-text objects goes through rich."""
        stream = sys.stderr if self._options.get("stderr") else sys.stdout
        if (
            self._console is None
            and not stream.isatty()
            and "FORCE_COLOR" not in os.environ
            and set(kwargs) <= {"markup", "highlight", "soft_wrap"}
            and all(isinstance(o, str) and "[" not in o for o in objects)
        ):
            stream.write(" ".join(objects) + "\n")
            stream.flush()
            return
        self.real.print(*objects, **kwargs)


err = _LazyConsole(stderr=True, highlight=False, soft_wrap=True)
out = _LazyConsole(highlight=False, soft_wrap=True)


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
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="store folder (default: <log stem>.datagraph here)")
    ] = None,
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
    force: Annotated[bool, typer.Option("--force", help="replace an existing store")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as one JSON object")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")] = False,
) -> None:
    """Run KISS-ICP over a lidar log and cut the trajectory into a datagraph store.

    Example: [bold]datagraph build sample_logs/building.mcap -o building.datagraph[/bold]
    """
    from datagraph_cli.build.odometry import OdometryConfig
    from datagraph_cli.build.pipeline import BuildConfig, build_datagraph
    from datagraph_cli.build.places import SegmentConfig

    try:
        config = BuildConfig(
            topic=topic,
            odometry=OdometryConfig(
                voxel_size=voxel_size, max_range=max_range, min_range=min_range, deskew=not no_deskew
            ),
            segment=SegmentConfig(
                node_spacing=node_spacing, snapshot_radius=snapshot_radius, max_points_per_node=max_points_per_node
            ),
        )
    except Exception as exc:  # pydantic ValidationError: a bad option value
        raise _fail(InputError(f"bad build option: {_first_validation_error(exc)}")) from None
    progress = None if quiet else _ScanProgress()
    try:
        result = build_datagraph(
            log,
            output,
            config,
            force=force,
            on_progress=progress.update if progress else None,
            on_warning=lambda m: err.print(f"[yellow]warning:[/yellow] {m}"),
        )
    except DatagraphError as exc:
        raise _fail(exc) from None
    except KeyboardInterrupt:
        err.print("interrupted: the partial store was removed, nothing written")
        raise typer.Exit(130) from None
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
        "timings_s": {k: round(v, 3) for k, v in result.timings.items()},
    }
    if as_json:
        _emit_json(summary)
    else:
        out.print(
            f"built {result.store}: {result.nodes} nodes, {result.edges} edges from "
            f"{result.scans_registered}/{result.scans_read} scans, path {result.path_length_m:.1f} m "
            f"in {result.timings['total']:.1f} s"
        )


def _first_validation_error(exc: Exception) -> str:
    errors = getattr(exc, "errors", None)
    if callable(errors):
        e = errors()[0]
        return f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
    return str(exc).splitlines()[0]


class _ScanProgress:
    """A rich progress bar on stderr: items done, items/s, ETA when the count is known."""

    def __init__(self, label: str = "registering", unit: str = "scans", transient: bool = False) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._p = Progress(
            TextColumn(label),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]} " + unit + "/s"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=err.real,
            transient=transient,
        )
        self._task, self._label = None, label

    def update(self, done: int, total: int | None) -> None:
        if self._task is None:
            self._p.start()
            self._task = self._p.add_task(self._label, total=total, rate="-")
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
    from datagraph_cli.io.logs import open_log

    try:
        with open_log(log) as reader:
            infos = reader.topics()
    except DatagraphError as exc:
        raise _fail(exc) from None
    rows = [
        {"topic": t.name, "type": t.msgtype, "count": t.count, "encoding": getattr(t, "encoding", None)} for t in infos
    ]
    if as_json:
        for r in rows:
            _emit_json(r)
        return
    from rich.table import Table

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
    from datagraph_cli.graph.store import load_store

    try:
        summary = load_store(store).info()
    except DatagraphError as exc:
        raise _fail(exc) from None
    if as_json:
        _emit_json(summary)
        return
    scans = summary.get("scans") or {}
    skipped = {k[len("skipped_") :]: v for k, v in scans.items() if k.startswith("skipped_") and v}
    log = summary.get("log") or {}
    t0, t1 = summary.get("time_span") or (None, None)
    rows = [
        ("nodes", str(summary["nodes"])),
        (
            "edges",
            f"{summary['edges']} ({', '.join(f'{v} {k}' for k, v in summary['edges_by_kind'].items()) or 'none'})",
        ),
        ("components", str(summary["components"])),
        ("node extent", " x ".join(f"{v:.1f}" for v in summary["extent_m"]) + " m"),
        ("path length", f"{summary['path_length_m']:.1f} m" if summary.get("path_length_m") is not None else "?"),
        (
            "scans",
            f"{scans.get('read', '?')} read, {scans.get('registered', '?')} registered"
            + (f", skipped: {', '.join(f'{v} {k}' for k, v in skipped.items())}" if skipped else ""),
        ),
        ("time span", f"{t0:.3f} - {t1:.3f} s ({summary.get('duration_s') or 0:.1f} s)" if t0 is not None else "?"),
        ("log", f"{log.get('path', '?')} (sha256 {str(log.get('sha256', ''))[:12]})"),
        ("topic", str(summary.get("topic"))),
        ("points", f"{summary['points']} in node snapshots"),
        ("truncated", "yes: built from the complete messages before the cut" if summary.get("truncated") else "no"),
        ("format", f"store format {summary.get('format_version')}, datagraph {summary.get('datagraph_version')}"),
    ]
    from rich.table import Table

    table = Table("field", "value", title=str(store), show_header=False)
    for k, v in rows:
        table.add_row(k, v)
    out.print(table)


@app.command()
def simulate(
    output: Annotated[Path, typer.Argument(help="the .mcap log to write (ground truth and scene JSON beside it)")],
    rooms: Annotated[int, typer.Option(help="rooms off the corridor (at least 6)")] = 8,
    seed: Annotated[int, typer.Option(help="random seed (same seed, same log)")] = 7,
    laps: Annotated[int, typer.Option(help="times the drive is repeated (longer logs, same building)")] = 1,
    columns: Annotated[
        int, typer.Option(help="lidar firings per revolution (150: the sample; ~900: VLP-16 density)")
    ] = 150,
    rate: Annotated[float, typer.Option(help="lidar revolutions per second")] = 5.0,
    max_range: Annotated[float, typer.Option(help="lidar range (m): farther surfaces give no return")] = 100.0,
    speed: Annotated[float, typer.Option(help="the robot's top speed (m/s)")] = 1.0,
    max_scans: Annotated[int | None, typer.Option(help="stop after this many scans (default: the whole route)")] = None,
) -> None:
    """Write a simulated building scan (ROS 2 MCAP, 16-beam lidar) for demos and benchmarks.

    Example: [bold]datagraph simulate big.mcap --rooms 100 --laps 2[/bold]
    """
    from datagraph_cli.sim.simulate import simulate_log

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
        )
    except DatagraphError as exc:
        raise _fail(exc) from None
    _emit_json({k: (str(v) if isinstance(v, Path) else v) for k, v in vars(res).items()})


# ---------------------------------------------------------------------------------------------
# query-near / query-path
# ---------------------------------------------------------------------------------------------
QuestionArg = Annotated[str, typer.Argument(help="the question put to every node, e.g. 'any gas cylinder?'")]
StoreArg = Annotated[Path, typer.Argument(help="store folder written by `datagraph build`")]
LmmOpt = Annotated[
    str | None, typer.Option("--lmm", help="backend: builtin (offline, default) or openai (env DATAGRAPH_LMM)")
]
UrlOpt = Annotated[
    str | None,
    typer.Option(
        "--lmm-url", help="OpenAI-compatible endpoint, e.g. http://127.0.0.1:11434/v1 (env DATAGRAPH_LMM_URL)"
    ),
]
ModelOpt = Annotated[str | None, typer.Option("--model", help="model name at the endpoint (env DATAGRAPH_MODEL)")]
ConcOpt = Annotated[int, typer.Option("--concurrency", help="parallel LMM requests (output keeps traversal order)")]
TimeoutOpt = Annotated[float, typer.Option("--lmm-timeout", help="seconds per HTTP attempt")]
RetryOpt = Annotated[int, typer.Option("--lmm-retries", help="retries on 429/5xx/connection reset, with backoff")]
ImgOpt = Annotated[int, typer.Option("--lmm-image-size", help="pixel size of each rendered view sent to the LMM")]
NoCacheOpt = Annotated[bool, typer.Option("--no-cache", help="bypass the store's answer cache")]
JsonOpt = Annotated[bool, typer.Option("--json", help="one JSON object per node, as soon as it is answered")]
ViewsOpt = Annotated[
    Path | None,
    typer.Option("--save-views", help="keep the images of each node (as the LMM sees them) in this folder"),
]
StopOpt = Annotated[
    bool, typer.Option("--stop-on-found", help="stop at the first node whose answer satisfies the question")
]
WorkersOpt = Annotated[
    int | None,
    typer.Option(
        "--payload-workers",
        help="processes that make LMM payloads beside the query's threads while the store's are not cached (default: CPU cores - 1, none at --concurrency 1; 0: none)",
    ),
]


def _asking(
    store, lmm, lmm_url, model, concurrency, timeout, retries, image_size, no_cache, save_views, payload_workers=None
):
    from datagraph_cli.ask.queries import Asking, open_cache
    from datagraph_cli.backends.registry import make_backend, resolve_backend_settings

    if concurrency < 1:
        raise InputError(f"--concurrency must be at least 1, got {concurrency}")
    if payload_workers is not None and payload_workers < 0:
        raise InputError(f"--payload-workers must be 0 or more, got {payload_workers}")
    settings = resolve_backend_settings(lmm, lmm_url, model)
    opts = {"timeout": timeout, "max_retries": retries, "image_size": image_size} if settings.name == "openai" else {}
    backend = make_backend(settings.name, url=settings.url, model=settings.model, api_key=settings.api_key, **opts)
    cache = open_cache(store, not no_cache)
    # The CLI leaves through os._exit (see _exit_now): close the cache (WAL checkpointed, no -wal file
    # left behind) and the HTTP client on the way out, whatever the exit.
    import atexit

    if cache is not None:
        atexit.register(cache.close)
    if callable(getattr(backend, "close", None)):
        atexit.register(backend.close)
    return Asking(
        backend=backend,
        cache=cache,
        concurrency=concurrency,
        save_views=save_views,
        image_size=image_size,
        payload_workers=payload_workers,
    )


class _Printer:
    """Prints results as they arrive: JSON lines, a live rich table on a terminal, or tab-separated lines."""

    def __init__(self, as_json: bool, title: str, path_mode: bool) -> None:
        self.as_json = as_json
        self.path_mode = path_mode
        self.rows: list = []
        self.live = None
        self.tty = sys.stdout.isatty()
        if not as_json and self.tty:
            from rich.live import Live
            from rich.table import Table

            cols = ["route", "step"] if path_mode else ["hop"]
            self.table = Table(*cols, "node", "dist m", "found", "answer", title=title, expand=True)
            self.live = Live(self.table, console=out.real, refresh_per_second=8)
            self.live.start()

    def __call__(self, r) -> None:
        self.rows.append(r)
        if self.as_json:
            _emit_json(r.to_json())
            return
        found = {True: "yes", False: "no", None: "?"}[r.found]
        text = (f"[{r.error}] " if r.error else "") + r.answer.replace("\n", " ")
        where = [str(r.route if r.route is not None else 0), str(r.step)] if self.path_mode else [str(r.hop)]
        if self.live is not None:
            style = {"yes": "bold green", "no": "", "?": "yellow"}[found]
            self.table.add_row(
                *where,
                str(r.node),
                f"{r.distance_m:.1f}",
                found,
                text + (" (cached)" if r.cached else ""),
                style="red" if r.error else style,
            )
        else:
            sys.stdout.write("\t".join([*where, str(r.node), f"{r.distance_m:.1f}", found, text]) + "\n")
            sys.stdout.flush()

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()
            self.live = None


def _run_and_print(run, printer: _Printer, what: str) -> int:
    """Drain a QueryRun through the printer; on an LMM failure keep what was printed and exit non-zero."""
    from datagraph_cli.errors import LMMError

    code = 0
    try:
        for r in run:
            printer(r)
    except LMMError as exc:
        printer.close()
        err.print(
            f"[red]error:[/red] {exc} ({len(printer.rows)} answer(s) printed before the failure are kept and cached)"
        )
        code = exc.exit_code
    except KeyboardInterrupt:
        printer.close()
        run.close()
        err.print(f"interrupted after {len(printer.rows)} answer(s)")
        code = 130
    finally:
        printer.close()
    s = run.stats
    err.print(
        f"{what}: {s.nodes}/{s.total} nodes asked, {s.found} found, {s.calls} LMM calls, "
        f"{s.cache_hits} cache hits, {s.errors} node errors"
        + (f", stopped: {s.stopped}" if s.stopped else "")
        + f", {s.elapsed_s:.2f} s"
    )
    return code


@app.command("query-near")
def query_near_cmd(
    store: StoreArg,
    question: QuestionArg,
    node: Annotated[int | None, typer.Option("--node", help="start node id (the agent's place)")] = None,
    near: Annotated[
        str | None, typer.Option("--near", help="start at the node nearest to X,Y[,Z] (odometry frame, m)")
    ] = None,
    order: Annotated[
        str, typer.Option("--order", help="hops: breadth-first (ties by distance); metric: travel distance along edges")
    ] = "hops",
    max_nodes: Annotated[int | None, typer.Option("--max-nodes", help="ask at most N nodes")] = None,
    max_hops: Annotated[int | None, typer.Option("--max-hops", help="ask nodes at most H edges away")] = None,
    radius: Annotated[
        float | None, typer.Option("--radius", help="ask nodes within this travel distance, m")
    ] = None,
    stop_on_found: StopOpt = False,
    as_json: JsonOpt = False,
    lmm: LmmOpt = None,
    lmm_url: UrlOpt = None,
    model: ModelOpt = None,
    concurrency: ConcOpt = 4,
    timeout: TimeoutOpt = 120.0,
    retries: RetryOpt = 4,
    image_size: ImgOpt = 512,
    no_cache: NoCacheOpt = False,
    save_views: ViewsOpt = None,
    payload_workers: WorkersOpt = None,
) -> None:
    """Algorithm 1: ask QUESTION of every node outward from a start node, nearest first.

    Example: [bold]datagraph query-near building.datagraph "is there a person lying on the floor?" --node 0 --stop-on-found --json[/bold]
    """
    from datagraph_cli.ask.queries import query_near
    from datagraph_cli.graph.store import load_store

    try:
        st = load_store(store)
        xyz = _parse_floats(near, "--near", (2, 3)) if near is not None else None
        asking = _asking(
            st, lmm, lmm_url, model, concurrency, timeout, retries, image_size, no_cache, save_views, payload_workers
        )
        run, plan = query_near(
            st,
            question,
            asking,
            node=node,
            near=xyz,
            order=order,
            max_nodes=max_nodes,
            max_hops=max_hops,
            radius=radius,
            stop_on_found=stop_on_found,
        )
    except DatagraphError as exc:
        raise _fail(exc) from None
    printer = _Printer(as_json, f"{question}  (from node {plan.start})", path_mode=False)
    code = _run_and_print(run, printer, "query-near")
    # After the run: reading the plan before it would hold the first call back for the graph search.
    if plan.unreachable:
        err.print(f"note: {plan.unreachable} node(s) are not connected to node {plan.start} and are not asked")
    if code:
        raise typer.Exit(code)


@app.command("query-path")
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
        int, typer.Option("--routes", help="answer along the K shortest distinct routes, with a verdict per route")
    ] = 1,
    stop_on_found: StopOpt = False,
    as_json: JsonOpt = False,
    lmm: LmmOpt = None,
    lmm_url: UrlOpt = None,
    model: ModelOpt = None,
    concurrency: ConcOpt = 4,
    timeout: TimeoutOpt = 120.0,
    retries: RetryOpt = 4,
    image_size: ImgOpt = 512,
    no_cache: NoCacheOpt = False,
    save_views: ViewsOpt = None,
    payload_workers: WorkersOpt = None,
) -> None:
    """Algorithm 2: ask QUESTION of every node along a route, in order; compare K routes with --routes.

    Example: [bold]datagraph query-path building.datagraph "is the way blocked?" --from 0 --to 12 --routes 2[/bold]
    """
    from datagraph_cli.ask.queries import query_path, route_verdicts
    from datagraph_cli.graph.store import load_store

    try:
        st = load_store(store)
        ids = None
        if path is not None:
            try:
                ids = [int(v) for v in path.split(",") if v.strip()]
            except ValueError:
                raise InputError(
                    f"--path {path!r} is not a comma-separated list of node ids, e.g. --path 3,4,9"
                ) from None
        asking = _asking(
            st, lmm, lmm_url, model, concurrency, timeout, retries, image_size, no_cache, save_views, payload_workers
        )
        run, plan = query_path(
            st, question, asking, path=ids, source=source, target=target, routes=routes, stop_on_found=stop_on_found
        )
    except DatagraphError as exc:
        raise _fail(exc) from None
    if plan.exhausted:
        err.print(f"note: only {len(plan.routes)} distinct route(s) exist, fewer than the {plan.requested} asked for")
    printer = _Printer(as_json, question, path_mode=True)
    code = _run_and_print(run, printer, "query-path")
    verdicts = route_verdicts(plan, printer.rows)
    if as_json:
        for v in verdicts:
            _emit_json({"route_summary": v})
    elif len(verdicts) > 1 or sys.stdout.isatty():
        from rich.table import Table

        table = Table("route", "length m", "nodes", "asked", "found at", "verdict", title="routes")
        for v in verdicts:
            table.add_row(
                str(v["route"]),
                f"{v['length_m']:.1f}",
                ",".join(map(str, v["nodes"])),
                str(v["asked"]),
                ",".join(map(str, v["found_at"])) or "-",
                v["verdict"],
            )
        out.print(table)
    if code:
        raise typer.Exit(code)


@app.command()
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

    Example: [bold]datagraph build mission.mcap && datagraph prepare mission.datagraph[/bold]
    """
    from datagraph_cli.ask.prepare import prepare_store
    from datagraph_cli.graph.store import load_store

    if workers is not None and workers < 1:
        raise _fail(InputError(f"--workers must be at least 1, got {workers}"))
    progress = _ScanProgress("preparing", "nodes", transient=True) if not quiet and sys.stderr.isatty() else None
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
        err.print("interrupted: the payloads prepared so far stay in the cache")
        raise typer.Exit(130) from None
    except DatagraphError as exc:
        raise _fail(exc) from None
    if as_json:
        _emit_json(res.to_json())
    else:
        sys.stdout.write(
            f"{res.prepared} node payload(s) prepared, {res.cached} already cached, {len(res.failed)} failed "
            f"({res.bytes / 1e6:.1f} MB, {res.workers} worker(s), {res.elapsed_s:.1f} s)\n"
        )
    if res.failed:
        first = min(res.failed)
        err.print(
            f"[red]error:[/red] {len(res.failed)} node(s) could not be prepared (first: {res.failed[first]}); "
            f"the others are cached",
            markup=True,
        )
        raise typer.Exit(1)


@cache_app.command("clear")
def cache_clear(store: StoreArg) -> None:
    """Remove every cached answer of a store.

    Example: [bold]datagraph cache clear building.datagraph[/bold]
    """
    from datagraph_cli.ask.queries import open_cache
    from datagraph_cli.graph.store import load_store

    try:
        with open_cache(load_store(store)) as cache:
            removed = cache.clear()
    except DatagraphError as exc:
        raise _fail(exc) from None
    err.print(f"removed {removed} cached answer(s)")


@app.command()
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
        int | None, typer.Option("--node", help="render this node's views exactly as the LMM receives them")
    ] = None,
    size: Annotated[
        int | None, typer.Option("--size", help="pixels: long side of the map (1600) or each node view (512)")
    ] = None,
) -> None:
    """Draw the datagraph as a top-down map (points, trajectory, nodes, edges, answers), or one node's views.

    Example: [bold]datagraph query-near building.datagraph "person lying?" --node 0 --json > answers.jsonl && datagraph render building.datagraph -o map.png --answers answers.jsonl[/bold]
    """
    from datagraph_cli.ask.answers import read_answers
    from datagraph_cli.graph.store import load_store
    from datagraph_cli.render.map import render_node_sheet, render_store_map

    try:
        st = load_store(store)
        if node is not None:
            if answers is not None:
                raise InputError("--answers colours the map; it does not go with --node")
            st.check_node(node)
            img = render_node_sheet(st, node, size=size or 512)
        else:
            img, _ = render_store_map(st, answers=read_answers(answers) if answers else None, size=size or 1600)
        if output.suffix.lower() != ".png":
            raise InputError(f"-o {output}: the picture is written as PNG; name it something.png")
        output.parent.mkdir(parents=True, exist_ok=True)
        img.save(output)
    except DatagraphError as exc:
        raise _fail(exc) from None
    err.print(f"wrote {output} ({img.width}x{img.height})")


def main() -> None:
    """Console-script entry point: no tracebacks for expected errors, exit 130 on Ctrl-C."""
    try:
        _main()
    except SystemExit as exc:
        _exit_now(exc.code)
    _exit_now(0)


def _exit_now(code) -> None:
    """Leave as ``sys.exit(code)`` would, minus the interpreter's module teardown (~0.1 s with numpy,
    pydantic and networkx loaded, after the last answer is out): flush, run the exit handlers
    (worker threads joined, files closed), then ``os._exit``."""
    import atexit

    if code is None:
        code = 0
    elif not isinstance(code, int):
        sys.stderr.write(f"{code}\n")
        code = 1
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`| head`): nothing more can be written anyway
            pass
    atexit._run_exitfuncs()
    os._exit(code)


def _main() -> None:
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
