"""The command line's options: those both queries share, defined once, and the option of each library
parameter (how a library error is told in the CLI's words).

``AskOptions`` holds the options query-near and query-path share (output, backend, cache, views);
``ask_options`` gives a command all of them after its own and calls it with one ``ask`` argument.
``FLAGS`` maps a library parameter (``max_nodes``; a build configuration key by its section,
``odometry.voxel_size``) to its option; ``build_config`` makes the build's configuration from
``--config`` and the options given.
``Command`` and ``Group`` are the typer classes of every command: a flag shows no value placeholder
in ``--help`` (``--json``, not ``--json <bool>``: it takes none).
"""

import contextlib
import functools
import inspect
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar, get_type_hints

import typer
import typer.core

from datagraph_cli.errors import DatagraphError, InputError

if TYPE_CHECKING:
    from datagraph_cli.ask.queries import Asking
    from datagraph_cli.backends.registry import BackendSettings
    from datagraph_cli.build.pipeline import BuildConfig
    from datagraph_cli.graph.store import Store

FLAGS = {
    # query_near / query_path
    "node": "--node",
    "near": "--near",
    "order": "--order",
    "max_nodes": "--max-nodes",
    "max_hops": "--max-hops",
    "radius": "--radius",
    "stop_on_found": "--stop-on-found",
    "path": "--path",
    "source": "--from",
    "target": "--to",
    "routes": "--routes",
    # query_all
    "nodes": "--nodes",
    "aggregate": "--aggregate",
    "merge_radius": "--merge-radius",
    # backends and Asking
    "backend": "--lmm",
    "url": "--lmm-url",
    "model": "--model",
    "timeout": "--lmm-timeout",
    "max_retries": "--lmm-retries",
    "image_size": "--lmm-image-size",
    "concurrency": "--concurrency",
    "save_views": "--save-views",
    "payload_workers": "--payload-workers",
    "cache": "--no-cache",  # "ask without the `cache`"
    # prepare_store
    "workers": "--workers",
    # evaluate, load_truth
    "scene": "--scene",
    "gt": "--gt",
    "questions": "--questions",
    # build_datagraph (BuildConfig's keys: BUILD_OPTIONS below)
    "output": "-o",
    "force": "--force",
    # render
    "size": "--size",
    "answers": "--answers",
    # export
    "rerun": "--rerun",
    # simulate_log
    "max_range": "--max-range",
    "rooms": "--rooms",
    "laps": "--laps",
    "columns": "--columns",
    "rate_hz": "--rate",
    "speed": "--speed",
    "max_scans": "--max-scans",
    "layout": "--layout",
    "sensor": "--sensor",
    "designs": "--designs",
    "vibration_deg": "--vibration",
    "azimuth_jitter_deg": "--azimuth-jitter",
    "range_noise": "--range-noise",
    "dropout": "--dropout",
    "camera_rate_hz": "--camera-rate",
    "camera_extrinsic": "--camera-extrinsic",
    # asking with images
    "views": "--views",
    "max_images": "--lmm-max-images",
}
"""Library parameter -> the option that sets it."""

BUILD_OPTIONS = {
    "topic": "topic",
    "voxel_size": "odometry.voxel_size",
    "max_range": "odometry.max_range",
    "min_range": "odometry.min_range",
    "no_deskew": "odometry.deskew",
    "node_spacing": "segment.node_spacing",
    "snapshot_radius": "segment.snapshot_radius",
    "max_points_per_node": "segment.max_points_per_node",
    "no_loop_closure": "loop_closure.enabled",
    "local_map_length": "loop_closure.local_map_length",
    "strict": "strict",
    "camera": "camera.topics",
    "no_camera": "camera.enabled",
    "camera_keyframes": "camera.keyframes",
    "camera_extrinsic": "camera.extrinsics",
}
"""``datagraph build``'s configuration options (by parameter name) -> the ``BuildConfig`` key each sets,
``section.field`` as in a ``--config`` file; a ``no_`` option sets its key to false."""

FLAGS.update({key: "--" + param.replace("_", "-") for param, key in BUILD_OPTIONS.items()})


def _bare_flags(params: list[Any]) -> list[Any]:
    for p in params:
        if getattr(p, "is_flag", False) and p.metavar is None:
            p.metavar = ""  # typer shows a flag's type (<bool>) as if it took a value
    return params


class Command(typer.core.TyperCommand):
    """A command whose flags show no value placeholder in ``--help``."""

    def get_params(self, ctx: Any) -> list[Any]:
        return _bare_flags(super().get_params(ctx))


class Group(typer.core.TyperGroup):
    """A command group whose flags (``--version``, ``--help``) show no value placeholder in ``--help``."""

    def get_params(self, ctx: Any) -> list[Any]:
        return _bare_flags(super().get_params(ctx))


_NAMED = re.compile(r"`(\w+)`")


def in_cli_words(exc: DatagraphError) -> str:
    """The error's message with each `parameter` it names as the option that sets it, and the option at
    fault in front when the message does not name it (``--path: nodes 3 and 9 ... are not neighbours``)."""
    message = str(exc)
    param = exc.param
    if param in FLAGS and f"`{param}`" not in message:
        message = f"`{param}`: {message}"
    return _NAMED.sub(lambda m: FLAGS.get(m.group(1), m.group(0)), message)


def validation_message(exc: Exception) -> str:
    """The first problem of a pydantic ValidationError (a config model's field), naming its option (or
    its key, ``section.field``, when no option sets it)."""
    errors = getattr(exc, "errors", None)
    if not callable(errors):
        return str(exc).splitlines()[0]
    e = errors()[0]
    key = ".".join(str(x) for x in e["loc"])
    where = FLAGS.get(key, key) if key else "value"
    return f"{where}: {str(e['msg']).removeprefix('Value error, ')}"


def given_build_options(ctx: Any) -> dict[str, Any]:
    """The build configuration's options given on the command line (``BUILD_OPTIONS``) as a nested
    ``BuildConfig`` mapping; options left at their default are left out (a ``--config`` file's value
    then holds)."""
    from click.core import ParameterSource

    out: dict[str, Any] = {}
    for param, key in BUILD_OPTIONS.items():
        if ctx.get_parameter_source(param) not in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT):
            continue
        value = ctx.params[param]
        *sections, name = key.split(".")
        section = out
        for s in sections:
            section = section.setdefault(s, {})
        section[name] = not value if param.startswith("no_") else list(value) if isinstance(value, tuple) else value
    return out


def build_config(config_file: Path | None, options: dict[str, Any]) -> "BuildConfig":
    """The build's configuration: the ``--config`` file's (if any), with the ``options`` given in its
    place (``given_build_options``). A bad file names its key; a bad option, the option."""
    from pydantic import ValidationError

    from datagraph_cli.build.config_file import merged, read_config_file
    from datagraph_cli.build.pipeline import BuildConfig

    base = read_config_file(config_file) if config_file is not None else {}
    try:
        return BuildConfig.model_validate(merged(base, options))
    except ValidationError as exc:  # the file alone was valid: an option is at fault
        raise InputError(f"bad build option: {validation_message(exc)}") from None


# ---------------------------------------------------------------------------------------------
# Arguments and the options both queries share

StoreArg = Annotated[Path, typer.Argument(help="store folder written by `datagraph build`")]
QuestionArg = Annotated[str, typer.Argument(help="the question put to every node, e.g. 'any gas cylinder?'")]

_NEAR_POINT = "a point X,Y[,Z] (odometry frame, m)"
NearOpt = Annotated[str | None, typer.Option("--near", help=f"{_NEAR_POINT}: start at the node nearest it")]
NearAllOpt = Annotated[
    str | None, typer.Option("--near", help=f"{_NEAR_POINT}: ask the nodes by distance from it, nearest first")
]
StopOpt = Annotated[
    bool, typer.Option("--stop-on-found", help="stop at the first node whose answer satisfies the question")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="one JSON object per node, as soon as it is answered")]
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
ViewsModeOpt = Annotated[
    str | None,
    typer.Option(
        "--views",
        help="what the openai backend sends of each node: lidar (rendered views), camera (its keyframes) or both "
        "(default: both when the store has camera keyframes)",
    ),
]
MaxImagesOpt = Annotated[
    int, typer.Option("--lmm-max-images", help="images per request at most (lidar views first, then keyframes)")
]
NoCacheOpt = Annotated[bool, typer.Option("--no-cache", help="bypass the store's answer cache")]
ViewsOpt = Annotated[
    Path | None,
    typer.Option("--save-views", help="keep the images of each node (as the LMM sees them) in this folder"),
]
WorkersOpt = Annotated[
    int | None,
    typer.Option(
        "--payload-workers",
        help="processes that make LMM payloads beside the query's threads while the store's are not cached "
        "(default: CPU cores - 1, none at --concurrency 1; 0: none)",
    ),
]


@dataclass(frozen=True)
class AskOptions:
    """The options the queries (query-near, query-path, query-all) share: how answers are printed and who
    answers them."""

    stop_on_found: StopOpt = False
    as_json: JsonOpt = False
    lmm: LmmOpt = None
    lmm_url: UrlOpt = None
    model: ModelOpt = None
    concurrency: ConcOpt = 4
    timeout: TimeoutOpt = 120.0
    retries: RetryOpt = 4
    image_size: ImgOpt = 512
    views: ViewsModeOpt = None
    max_images: MaxImagesOpt = 6
    no_cache: NoCacheOpt = False
    save_views: ViewsOpt = None
    payload_workers: WorkersOpt = None

    def check(self) -> "BackendSettings":
        """Check the options (InputError naming the one at fault) and resolve the backend settings
        they and the environment give, without making the backend."""
        from datagraph_cli.backends.registry import resolve_backend_settings

        self._check_values()
        return resolve_backend_settings(self.lmm, self.lmm_url, self.model)

    def _check_values(self) -> None:
        from datagraph_cli.backends.payload import check_max_images, check_views

        check_views(self.views)
        check_max_images(self.max_images)
        if self.concurrency < 1:
            raise InputError(f"`concurrency` must be at least 1, got {self.concurrency}", param="concurrency")
        if self.payload_workers is not None and self.payload_workers < 0:
            raise InputError(
                f"`payload_workers` must be 0 or more, got {self.payload_workers}", param="payload_workers"
            )
        if self.save_views is not None:
            _views_folder(self.save_views)

    @contextlib.contextmanager
    def asking(self, store: "Store", backend: Any = None) -> Iterator["Asking"]:
        """The library's ``Asking`` for these options; its cache, backend and workers closed on exit.
        ``backend``: this one rather than the one the options name (eval's reference backends)."""
        from datagraph_cli.ask.cache import open_cache
        from datagraph_cli.ask.queries import Asking
        from datagraph_cli.backends.registry import make_backend

        if backend is None:
            settings = self.check()
            opts: dict[str, Any] = {}
            if settings.name == "openai":
                opts = {
                    "timeout": self.timeout,
                    "max_retries": self.retries,
                    "image_size": self.image_size,
                    "views": self.views,
                    "max_images": self.max_images,
                }
            if self.views == "camera" and not store.has_images:
                raise InputError(
                    f"`views` camera: the store {store.root} has no camera keyframes (built from a log without an "
                    "image topic, or with --no-camera); ask with --views lidar",
                    param="views",
                )
            backend = make_backend(
                settings.name, url=settings.url, model=settings.model, api_key=settings.api_key, **opts
            )
        else:
            self._check_values()
        with contextlib.ExitStack() as stack:
            close = getattr(backend, "close", None)
            if callable(close):
                stack.callback(close)
            cache = open_cache(store, not self.no_cache)
            if cache is not None:
                stack.callback(cache.close)  # checkpoints the WAL: no -wal file left beside the store
            asking = Asking(
                backend=backend,
                cache=cache,
                concurrency=self.concurrency,
                save_views=self.save_views,
                image_size=self.image_size,
                payload_workers=self.payload_workers,
            )
            stack.callback(asking.close)
            yield asking


def file_in_the_way(path: Path) -> Path | None:
    """The file that stops ``path`` from being a folder: ``path`` itself or one of its parents."""
    return next((p for p in [path, *path.parents] if p.exists() and not p.is_dir()), None)


def _views_folder(path: Path) -> None:
    """Make the ``save_views`` folder before anything is asked: a file in the way, or a folder that
    cannot be made, is said at once rather than after the first answer."""
    blocker = file_in_the_way(path)
    if blocker is not None:
        raise InputError(
            f"`save_views` {path}: {blocker} is a file, not a folder; give a new or existing folder", param="save_views"
        )
    if not path.parent.is_dir():  # the views folder is made, never the folders above it
        raise InputError(
            f"`save_views` {path}: the folder {path.parent} does not exist; create it or give an existing folder",
            param="save_views",
        )
    try:
        path.mkdir(exist_ok=True)
    except OSError as exc:
        raise InputError(
            f"cannot make the `save_views` folder {path}: {exc.strerror or exc}", param="save_views"
        ) from None


_Command = TypeVar("_Command", bound=Callable[..., Any])


# Who answers and how: what eval and mcp take of the queries' options (they print no answer lines).
BACKEND_OPTIONS = (
    "lmm",
    "lmm_url",
    "model",
    "concurrency",
    "timeout",
    "retries",
    "image_size",
    "no_cache",
    "payload_workers",
)


def ask_options(command: _Command) -> _Command:
    """Give a typer command the ``AskOptions`` (after its own options, in the order declared there) and
    call it with them gathered into its ``ask`` parameter."""
    return _gathered(command, [f.name for f in fields(AskOptions)])


def backend_options(command: _Command) -> _Command:
    """``ask_options`` for a command that asks but prints no answer lines: only ``BACKEND_OPTIONS``
    (the others keep their defaults in its ``ask``)."""
    return _gathered(command, list(BACKEND_OPTIONS))


def _gathered(command: _Command, names: list[str]) -> _Command:
    hints = get_type_hints(AskOptions, include_extras=True)
    own = [p for name, p in inspect.signature(command).parameters.items() if name != "ask"]
    shared = [
        inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=f.default, annotation=hints[f.name])
        for f in fields(AskOptions)
        if f.name in names
    ]

    @functools.wraps(command)
    def run(*args: Any, **kwargs: Any) -> Any:
        ask = AskOptions(**{name: kwargs.pop(name) for name in names})
        return command(*args, ask=ask, **kwargs)

    run.__signature__ = inspect.Signature(own + shared)  # type: ignore[attr-defined]
    return run  # type: ignore[return-value]
