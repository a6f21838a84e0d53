"""datagraph: post-mission review of robot lidar logs with LMMs, one place at a time.

The library behind the ``datagraph`` command; the CLI is a thin layer over these names::

    from datagraph_cli import Asking, build_datagraph, load_store, make_backend, open_cache, query_near

    build_datagraph("mission.mcap", "mission.datagraph")           # the build half
    store = load_store("mission.datagraph")
    asking = Asking(backend=make_backend("builtin"), cache=open_cache(store))
    run, plan = query_near(store, "is there a person lying on the floor?", asking, node=0)
    for result in run:                                             # the ask half
        print(result.node, result.found, result.answer)

Names are imported on first use, so that importing the package (and ``datagraph --help``) does not
load KISS-ICP, the log readers and numpy.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS = {
    # the build half
    "build_datagraph": "datagraph_cli.build.pipeline",
    "BuildConfig": "datagraph_cli.build.pipeline",
    "BuildResult": "datagraph_cli.build.pipeline",
    "load_build_config": "datagraph_cli.build.config_file",
    "OdometryConfig": "datagraph_cli.build.odometry",
    "SegmentConfig": "datagraph_cli.build.places",
    "LoopClosureConfig": "datagraph_cli.build.loop_closure",
    "open_log": "datagraph_cli.io.logs",
    # the store
    "load_store": "datagraph_cli.graph.store",
    "Store": "datagraph_cli.graph.store",
    # the ask half
    "Asking": "datagraph_cli.ask.queries",
    "query_near": "datagraph_cli.ask.queries",
    "query_path": "datagraph_cli.ask.queries",
    "query_all": "datagraph_cli.ask.queries",
    "AllResult": "datagraph_cli.ask.queries",
    "prepare_store": "datagraph_cli.ask.prepare",
    "open_cache": "datagraph_cli.ask.cache",
    "make_backend": "datagraph_cli.backends.registry",
    "render_store_map": "datagraph_cli.render.map",
    "export_mcap": "datagraph_cli.review.foxglove",
    "ExportResult": "datagraph_cli.review.foxglove",
    "export_rerun": "datagraph_cli.review.rerun",  # needs the extra datagraph[rerun] when called
    "RerunResult": "datagraph_cli.review.rerun",
    # eval
    "evaluate": "datagraph_cli.eval.run",
    "EvalReport": "datagraph_cli.eval.run",
    "load_truth": "datagraph_cli.eval.truth",
    "load_questions": "datagraph_cli.eval.questions",
    # the simulator, errors
    "simulate_log": "datagraph_cli.sim.simulate",
    "DatagraphError": "datagraph_cli.errors",
}

__all__ = [
    "__version__",
    "build_datagraph",
    "BuildConfig",
    "BuildResult",
    "load_build_config",
    "OdometryConfig",
    "SegmentConfig",
    "LoopClosureConfig",
    "open_log",
    "load_store",
    "Store",
    "Asking",
    "query_near",
    "query_path",
    "query_all",
    "AllResult",
    "prepare_store",
    "open_cache",
    "make_backend",
    "render_store_map",
    "export_mcap",
    "ExportResult",
    "export_rerun",
    "RerunResult",
    "evaluate",
    "EvalReport",
    "load_truth",
    "load_questions",
    "simulate_log",
    "DatagraphError",
]

if TYPE_CHECKING:
    from datagraph_cli.ask.cache import open_cache
    from datagraph_cli.ask.prepare import prepare_store
    from datagraph_cli.ask.queries import AllResult, Asking, query_all, query_near, query_path
    from datagraph_cli.backends.registry import make_backend
    from datagraph_cli.build.config_file import load_build_config
    from datagraph_cli.build.loop_closure import LoopClosureConfig
    from datagraph_cli.build.odometry import OdometryConfig
    from datagraph_cli.build.pipeline import BuildConfig, BuildResult, build_datagraph
    from datagraph_cli.build.places import SegmentConfig
    from datagraph_cli.errors import DatagraphError
    from datagraph_cli.eval.questions import load_questions
    from datagraph_cli.eval.run import EvalReport, evaluate
    from datagraph_cli.eval.truth import load_truth
    from datagraph_cli.graph.store import Store, load_store
    from datagraph_cli.io.logs import open_log
    from datagraph_cli.render.map import render_store_map
    from datagraph_cli.review.foxglove import ExportResult, export_mcap
    from datagraph_cli.review.rerun import RerunResult, export_rerun
    from datagraph_cli.sim.simulate import simulate_log


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'datagraph_cli' has no attribute {name!r}")
