"""JSON in and out under one rule: every number is finite.

Python's json module reads ``NaN``, ``Infinity`` and numbers too large for a float (``1e400`` becomes
inf), and writes them back as ``NaN`` / ``Infinity``, which is not JSON: a user's ``jq`` or a
JavaScript reader fails on it. So what datagraph reads (graph.json, answers files, scene files)
refuses them with the offending text named (``NonFiniteNumber``, a ValueError), and what it writes is
checked (``allow_nan=False``); ``finite_or_null`` turns a non-finite value a computation produced into
``null`` (unknown) for output.
"""

from __future__ import annotations

import json
import math
from typing import Any


class NonFiniteNumber(ValueError):
    """A JSON text holds NaN, Infinity or a number too large for a float."""


def _refuse(text: str) -> Any:
    raise NonFiniteNumber(f"{text} is not a finite number")


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise NonFiniteNumber(f"{text[:40]} is too large for a number")
    return value


def loads(data: str | bytes) -> Any:
    """``json.loads`` that refuses NaN, Infinity and numbers that overflow a float."""
    return json.loads(data, parse_constant=_refuse, parse_float=_finite)


def finite_or_null(obj: Any) -> Any:
    """``obj`` with every non-finite float (in dicts, lists and tuples) replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # numpy arrays and scalars
        return finite_or_null(obj.tolist())
    return obj


def dumps(obj: Any, *, strict: bool = False, **kwargs: Any) -> str:
    """``json.dumps`` that never writes NaN or Infinity: a non-finite value is written as null, or with
    ``strict`` raises ValueError (a store's file, whose typed model refuses them: one there is a bug)."""
    try:
        return json.dumps(obj, allow_nan=False, **kwargs)
    except ValueError:
        if strict:
            raise
        return json.dumps(finite_or_null(obj), allow_nan=False, **kwargs)
