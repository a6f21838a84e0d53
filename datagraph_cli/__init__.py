"""datagraph: post-mission review of robot lidar logs with LMMs, one place at a time.

Library API (the CLI is a thin layer over these)::

    from datagraph_cli import build_datagraph, BuildConfig, load_store
    result = build_datagraph("mission.mcap", "mission.datagraph")
    store = load_store("mission.datagraph")
"""

from __future__ import annotations

__version__ = "0.1.0"

_EXPORTS = {
    "build_datagraph": ".build.pipeline",
    "BuildConfig": ".build.pipeline",
    "BuildResult": ".build.pipeline",
    "load_store": ".graph.store",
    "Store": ".graph.store",
    "open_log": ".io.logs",
    "OdometryConfig": ".build.odometry",
    "SegmentConfig": ".build.places",
    "simulate_log": ".sim.simulate",
    "DatagraphError": ".errors",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    # Lazy: `datagraph --help` must not pay for importing KISS-ICP, Open3D and the log readers.
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(name)
