"""What the `datagraph` command prints, and where.

Data goes to stdout: a table when stdout is a terminal, else tab-separated or JSON lines (``--json``),
one per answer as soon as it is in. Progress, notes, warnings and errors go to stderr. An error is one
line ``error: <message>`` (never wrapped, whatever the width: scripts grep for it) with the library's
parameter names replaced by the options that set them (``options.in_cli_words``).
"""

import json
import sys
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from datagraph_cli.cli.options import in_cli_words
from datagraph_cli.errors import DatagraphError

# soft_wrap: a long line stays one line; emoji off: a ":name:" in a path or an answer is text.
err = Console(stderr=True, highlight=False, soft_wrap=True, emoji=False)
out = Console(highlight=False, soft_wrap=True, emoji=False)


def error(exc: DatagraphError, suffix: str = "") -> None:
    """The one-line ``error: ...`` of a library error, in the CLI's option names."""
    err.print(f"[red]error:[/red] {escape(in_cli_words(exc) + suffix)}")


def fail(exc: DatagraphError) -> typer.Exit:
    """Print the error; the exit to raise (with the error's exit code)."""
    error(exc)
    return typer.Exit(exc.exit_code)


def warning(message: str) -> None:
    err.print(f"[yellow]warning:[/yellow] {escape(message)}")


def note(message: str) -> None:
    """A plain line on stderr (progress notes, summaries)."""
    err.print(escape(message))


def json_default(o: Any) -> Any:
    """JSON for the values results carry besides the built-in types: numpy arrays and scalars, paths."""
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def emit_json(obj: Any) -> None:
    """One JSON line on stdout, flushed (a reader of the pipe sees each answer as it comes)."""
    sys.stdout.write(json.dumps(obj, default=json_default) + "\n")
    sys.stdout.flush()


def table(*columns: str, rows: list[list[str]], title: str, show_header: bool = True) -> None:
    """A rich table on stdout."""
    t = Table(*columns, title=title, show_header=show_header)
    for row in rows:
        t.add_row(*row)
    out.print(t)


class ProgressBar:
    """A rich progress bar on stderr: items done, items/s, ETA when the count is known."""

    def __init__(self, label: str = "registering", unit: str = "scans", transient: bool = False) -> None:
        self._p = Progress(
            TextColumn(label),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]} " + unit + "/s"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=err,
            transient=transient,
        )
        self._task: Any = None
        self._label = label

    def update(self, done: int, total: int | None) -> None:
        if self._task is None:
            self._p.start()
            self._task = self._p.add_task(self._label, total=total, rate="-")
        task = self._p.tasks[0]
        rate = f"{done / task.elapsed:.1f}" if task.elapsed else "-"
        self._p.update(self._task, completed=done, rate=rate)

    def close(self) -> None:
        """Stop the bar (its last state stays on stderr unless transient); again: nothing."""
        if self._p.live.is_started:  # stopping prints a line break on a non-terminal, each time
            self._p.stop()


class AnswerPrinter:
    """Prints query results as they arrive: JSON lines, a live table on a terminal, or tab-separated lines.

    ``path_mode``: the rows of a path query (route and step) rather than a near query (hop).
    """

    def __init__(self, as_json: bool, title: str, path_mode: bool) -> None:
        self.as_json = as_json
        self.path_mode = path_mode
        self.rows: list[Any] = []
        self.live: Any = None
        if not as_json and sys.stdout.isatty():
            from rich.live import Live

            cols = ["route", "step"] if path_mode else ["hop"]
            self.table = Table(*cols, "node", "dist m", "found", "answer", title=title, expand=True)
            self.live = Live(self.table, console=out, refresh_per_second=8)
            self.live.start()

    def __call__(self, r: Any) -> None:
        self.rows.append(r)
        if self.as_json:
            emit_json(r.to_json())
            return
        found = {True: "yes", False: "no", None: "?"}[r.found]
        text = (f"[{r.error}] " if r.error else "") + r.answer.replace("\n", " ")
        where = [str(r.route if r.route is not None else 0), str(r.step)] if self.path_mode else [str(r.hop)]
        if self.live is not None:
            style = {"yes": "bold green", "no": "", "?": "yellow"}[found]
            self.table.add_row(
                *where,
                str(r.node),
                f"{r.distance_m:.1f}",
                found,
                escape(text + (" (cached)" if r.cached else "")),
                style="red" if r.error else style,
            )
        else:
            sys.stdout.write("\t".join([*where, str(r.node), f"{r.distance_m:.1f}", found, text]) + "\n")
            sys.stdout.flush()

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()
            self.live = None
