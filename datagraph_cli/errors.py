"""The error hierarchy: every expected failure is a DatagraphError.

The CLI turns one into a single line on stderr (``error: <message>``) and exits with its
``exit_code``; library users catch the class they care about.

Messages are in library words: a parameter is named as the library spells it, in backticks
(``"`max_nodes` must be at least 1, got 0"``), and ``param`` names the one parameter at fault when there
is one. The CLI prints the same message with its option names in their place (``--max-nodes``), and
with the option in front when the message does not name it (``--path: nodes 3 and 9 ...``).
"""

from __future__ import annotations


class DatagraphError(Exception):
    """Base class of every expected failure. ``str(err)`` is a one-line message naming the problem and the fix.

    ``param``: the library parameter whose value is at fault (``"image_size"``, ``"path"``), or None.
    """

    exit_code = 1

    def __init__(self, message: str, *, param: str | None = None) -> None:
        super().__init__(message)
        self.param = param


class InputError(DatagraphError):
    """The user's input is wrong: a missing file, a bad option value, an unknown node id."""

    exit_code = 2


class LogError(InputError):
    """A log cannot be opened or read (not a log, unknown format, no such topic)."""


class StoreError(InputError):
    """A store cannot be read or written (missing, corrupt, hostile, newer format)."""


class ImplausibleMapError(DatagraphError):
    """``build --strict``: the loop closer had to drop closures because the trajectory optimised with
    them was implausible; without ``--strict`` the build warns and those stretches follow the odometry."""

    exit_code = 2


class LMMError(DatagraphError):
    """The LMM backend failed (server down, timeout, HTTP error, malformed reply)."""

    exit_code = 3
