"""The error hierarchy: every expected failure is a DatagraphError.

The CLI turns one into a single line on stderr (``error: <message>``) and exits with its
``exit_code``; library users catch the class they care about.
"""

from __future__ import annotations


class DatagraphError(Exception):
    """Base class of every expected failure. ``str(err)`` is a one-line message naming the problem and the fix."""

    exit_code = 1


class InputError(DatagraphError):
    """The user's input is wrong: a missing file, a bad option value, an unknown node id."""

    exit_code = 2


class LogError(InputError):
    """A log cannot be opened or read (not a log, unknown format, no such topic)."""


class StoreError(InputError):
    """A store cannot be read or written (missing, corrupt, hostile, newer format)."""


class LMMError(DatagraphError):
    """The LMM backend failed (server down, timeout, HTTP error, malformed reply)."""

    exit_code = 3
