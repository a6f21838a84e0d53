"""The build's configuration as a YAML file: read (every key checked), merged, and written back.

The file holds ``BuildConfig`` as its sections spell it::

    odometry:
      voxel_size: 0.5
    loop_closure:
      enabled: false

Any key may be left out (its default holds). ``config_yaml`` writes a whole configuration, each key
with its meaning as a comment, in the form ``read_config_file`` reads: the effective configuration of
a build, printed, is a config file for the next one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from datagraph_cli.build.pipeline import BuildConfig
from datagraph_cli.errors import InputError
from datagraph_cli.yamlio import read_yaml


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The configuration in the YAML file ``path``, as a nested mapping checked against ``BuildConfig``
    (every key known, every value valid). Raises InputError naming the file and the key at fault."""
    path = Path(path)
    data = read_yaml(path, "config file")
    if data is None:  # an empty file: every default
        return {}
    if not isinstance(data, dict):
        raise InputError(
            f"config file {path}: the top level should be a mapping of keys ({', '.join(BuildConfig.model_fields)}), "
            f"not a {type(data).__name__}"
        )
    unknown = _unknown_key(data, BuildConfig)
    if unknown is not None:
        key, known = unknown
        raise InputError(f"config file {path}: unknown key {key}; known keys there: {', '.join(known)}")
    try:
        BuildConfig.model_validate(data)
    except ValidationError as exc:
        raise InputError(f"config file {path}: {validation_problem(exc)}") from None
    return data


def load_build_config(path: str | Path, overrides: dict[str, Any] | None = None) -> BuildConfig:
    """``BuildConfig`` from the YAML file ``path``, with ``overrides`` (a nested mapping in the same
    form, e.g. ``{"odometry": {"voxel_size": 0.5}}``) in place of the file's values."""
    return BuildConfig.model_validate(merged(read_config_file(path), overrides or {}))


def merged(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` in place, section by section (neither is changed)."""
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merged(out[key], value)
        else:
            out[key] = value
    return out


def validation_problem(exc: ValidationError) -> str:
    """The first problem of a config's ValidationError as ``section.key: what is wrong (got value)``."""
    e = exc.errors()[0]
    key = ".".join(str(x) for x in e["loc"]) or "value"
    got = e.get("input")
    if e["type"] == "model_type":  # a section given as a value
        return f"{key}: should be a section (its keys indented below it), got {got!r}"
    return f"{key}: {e['msg']} (got {got!r})"


def _unknown_key(data: dict[str, Any], model: type[BaseModel], prefix: str = "") -> tuple[str, list[str]] | None:
    """The first key of ``data`` that ``model`` (or a section model in it) does not have, with the keys
    it does have; None when every key is known."""
    fields = model.model_fields
    for key, value in data.items():
        field = fields.get(str(key))
        if field is None:
            return f"{prefix}{key}", list(fields)
        section = field.annotation
        if isinstance(value, dict) and isinstance(section, type) and issubclass(section, BaseModel):
            inner = _unknown_key(value, section, f"{prefix}{key}.")
            if inner is not None:
                return inner
    return None


def config_yaml(config: BuildConfig) -> str:
    """``config`` as a YAML config file: every key, each with its meaning as a comment."""
    import yaml

    lines = ["# datagraph build configuration: datagraph build LOG --config FILE (options given beside it win)"]
    for name, field in BuildConfig.model_fields.items():
        value = getattr(config, name)
        if isinstance(value, BaseModel):
            lines.append(f"{name}:{_comment(type(value).__doc__)}")
            for key, inner in type(value).model_fields.items():
                lines.append(f"  {key}: {_scalar(yaml, getattr(value, key))}{_comment(inner.description)}")
        else:
            lines.append(f"{name}: {_scalar(yaml, value)}{_comment(field.description)}")
    return "\n".join(lines) + "\n"


def _scalar(yaml: Any, value: Any) -> str:
    """One value as YAML reads it back (``1.0e-05``, not ``1e-05``, which YAML 1.1 reads as a string)."""
    return yaml.safe_dump([value], default_flow_style=True, width=1 << 30).strip()[1:-1]


def _comment(text: str | None) -> str:
    first = (text or "").strip().splitlines()[0] if text and text.strip() else ""
    return f"  # {first}" if first else ""
