"""The JSON Schema of every format, generated from its model: ``docs/schemas/<name>.schema.json``.

Regenerate after changing a model: ``python -m datagraph_cli.formats.schemas docs/schemas``
(``tests/test_formats.py`` fails while a file is not what its model generates).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from pydantic import BaseModel

from datagraph_cli.formats.answers import AggregateLine, NodeRow, RouteSummaryLine
from datagraph_cli.formats.graph import GraphFile, StoreInfo
from datagraph_cli.formats.report import EvalReportFile
from datagraph_cli.formats.scene import SceneFile

SCHEMAS: dict[str, tuple[type[BaseModel], str]] = {
    "graph": (GraphFile, "a datagraph store's graph.json"),
    "info": (StoreInfo, "the object `datagraph info --json` prints"),
    "scene": (SceneFile, "the simulator's <stem>_scene.json"),
    "answer-node": (NodeRow, "a node row of query-near / query-path / query-all --json"),
    "answer-route-summary": (RouteSummaryLine, "a route_summary line of query-path --routes K --json"),
    "answer-aggregate": (AggregateLine, "the aggregate line of query-all --json"),
    "eval": (EvalReportFile, "the object `datagraph eval --json` prints"),
}


def schema_text(name: str) -> str:
    """The JSON Schema of format ``name``, as the file holds it."""
    model, what = SCHEMAS[name]
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"{name}.schema.json",
        "description": f"{what} (generated from datagraph_cli.formats.{model.__module__.rsplit('.', 1)[-1]}."
        f"{model.__name__})",
        **model.model_json_schema(mode="serialization"),
    }
    return json.dumps(schema, indent=1, allow_nan=False) + "\n"


def write_schemas(folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name in SCHEMAS:
        path = folder / f"{name}.schema.json"
        path.write_text(schema_text(name))
        written.append(path)
    return written


if __name__ == "__main__":
    for p in write_schemas(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/schemas")):
        print(p)
