"""YAML files a user writes (a build's config file, eval's question set), read under one rule.

A file that cannot be read, or is not YAML, is one line naming the file and, for a syntax error,
the problem with its line and column: the user fixes the file without a traceback to read. JSON is
YAML, so a question set may be either.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from datagraph_cli.errors import InputError


def read_yaml(path: Path, what: str, param: str | None = None, missing: str | None = None) -> Any:
    """The document in the YAML file ``path`` (None for an empty file). ``what`` names the file in
    errors ("config file"); ``missing``, when given, is the error for a file that does not exist."""
    import yaml

    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        if missing is not None:
            raise InputError(missing, param=param) from None
        raise InputError(f"cannot read the {what} {path}: No such file or directory", param=param) from None
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or exc
        raise InputError(f"cannot read the {what} {path}: {reason}", param=param) from None
    try:
        return yaml.safe_load(text)
    except RecursionError:  # PyYAML composes nested sequences recursively: "[" a few thousand times
        raise InputError(f"{what} {path} is not YAML: nested too deeply", param=param) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputError(f"{what} {path} is not YAML: {problem}{where}", param=param) from None
