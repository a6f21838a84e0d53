"""YAML in under one rule: a document too deeply nested to read is a YAML error like any other.

PyYAML composes nested sequences and mappings recursively, so ``[`` repeated a few thousand times
raises RecursionError (neither a YAMLError nor a ValueError) from ``yaml.safe_load``; ``safe_load``
here turns it into ``NestedTooDeeply``, a ``yaml.YAMLError`` whose ``problem`` says so, so that every
reader's handler of bad YAML names it in one line.
"""

from __future__ import annotations

from typing import Any

import yaml


class NestedTooDeeply(yaml.YAMLError):
    """A YAML text nested deeper than the parser can follow."""

    problem = "nested too deeply"
    problem_mark = None

    def __str__(self) -> str:
        return self.problem


def safe_load(text: str | bytes) -> Any:
    """``yaml.safe_load``, with a document nested too deeply raised as ``NestedTooDeeply``."""
    try:
        return yaml.safe_load(text)
    except RecursionError:
        raise NestedTooDeeply() from None
