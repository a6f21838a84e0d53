"""What the `datagraph` command prints, and where.

Data goes to stdout: a table when stdout is a terminal, else tab-separated or JSON lines (``--json``),
one per answer as soon as it is in. Progress, notes, warnings and errors go to stderr. An error is one
line ``error: <message>`` (never wrapped, whatever the width: scripts grep for it) with the library's
parameter names replaced by the options that set them (``options.in_cli_words``).

Text that did not come from the program (paths, topics, answers, server replies, graph.json fields) is
never parsed as rich markup, and reaches a terminal or a TSV field only through ``printable``: control
characters (ESC, BEL, C1, DEL), bidirectional overrides and zero-width characters are shown as ``\\x1b``
/ ``\\u202e`` escapes, and tabs, carriage returns and line breaks become spaces, so untrusted text can
neither drive the terminal nor break a line or a column. ``--json`` keeps the exact text, JSON-escaped.

When stdout is not a terminal it carries data lines only (TSV or JSON); tables are drawn on terminals.
"""

import re
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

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
from rich.text import Text

from datagraph_cli import jsonio
from datagraph_cli.cli.options import in_cli_words
from datagraph_cli.errors import DatagraphError

# soft_wrap: a long line stays one line; emoji off: a ":name:" in a path or an answer is text.
err = Console(stderr=True, highlight=False, soft_wrap=True, emoji=False)
out = Console(highlight=False, soft_wrap=True, emoji=False)


# C0 and C1 controls, DEL, zero-width and bidirectional formatting characters: what can move the
# cursor, retitle the window, open a hyperlink or reorder what a reader sees.
_UNSAFE = re.compile(r"[\x00-\x1f\x7f-\x9f\u200b-\u200f\u2028-\u202e\u2060-\u206f\ufeff]")
_SPACES = {"\t": " ", "\n": " ", "\r": " "}


def _shown(m: re.Match[str]) -> str:
    c = m.group(0)
    if c in _SPACES:
        return _SPACES[c]
    return f"\\x{ord(c):02x}" if ord(c) < 0x100 else f"\\u{ord(c):04x}"


def printable(text: object) -> str:
    """``text`` made safe for one terminal line or one TSV field (see the module's rules)."""
    return _UNSAFE.sub(_shown, str(text))


def cell(text: object, style: str = "") -> Text:
    """A table cell (or title) of untrusted text: printable, never read as markup."""
    return Text(printable(text), style=style)


def error(exc: DatagraphError, suffix: str = "") -> None:
    """The one-line ``error: ...`` of a library error, in the CLI's option names."""
    err.print(f"[red]error:[/red] {escape(printable(in_cli_words(exc) + suffix))}")


def warning(message: str) -> None:
    err.print(f"[yellow]warning:[/yellow] {escape(printable(message))}")


def note(message: str) -> None:
    """A plain line on stderr (progress notes, summaries)."""
    err.print(printable(message), markup=False)


class StdoutClosed(Exception):
    """The reader of stdout has gone (``datagraph info st | head -1``): the command stops, exit 0, as
    ``cat`` does. Not an OSError, so that nothing on the way up takes it for a failure to handle."""


def _emit(text: str) -> None:
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:
        raise StdoutClosed() from None


def data(line: str) -> None:
    """One line of data on stdout (a summary of a command), printable, flushed."""
    _emit(printable(line) + "\n")


def tsv(*fields: object) -> None:
    """One tab-separated line on stdout, each field printable (no tab or line break inside), flushed."""
    _emit("\t".join(printable(f) for f in fields) + "\n")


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
    _emit(jsonio.dumps(obj, default=json_default) + "\n")


def _print_table(t: Table) -> None:
    try:
        out.print(t)
    except BrokenPipeError:
        raise StdoutClosed() from None


def table(*columns: str, rows: list[list[str]], title: str, show_header: bool = True) -> None:
    """A rich table on stdout when it is a terminal, else its rows as tab-separated lines (data only)."""
    if not sys.stdout.isatty():
        for row in rows:
            tsv(*row)
        return
    t = Table(*columns, title=cell(title), show_header=show_header)
    for row in rows:
        t.add_row(*(cell(c) for c in row))
    _print_table(t)


@contextmanager
def _signals_held() -> Iterator[None]:
    """Ctrl-C (SIGINT) and SIGTERM held until the block is done, then raised as they would have been.

    rich's display start and stop are not safe against an exception mid-way: a Ctrl-C inside them
    left the console's hooks half set, and the stop after it failed (IndexError, exit 1)."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers run in the main thread only
        return
    held: list[int] = []
    previous = {sig: signal.signal(sig, lambda s, _f: held.append(s)) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if held:
            signal.raise_signal(held[0])  # to the handler it was meant for (KeyboardInterrupt, Terminated)


class ProgressBar:
    """A rich progress bar on stderr: items done, items/s, ETA when the count is known. Its display is
    started, updated and stopped with Ctrl-C held (``_signals_held``): an interrupt lands between."""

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
        with _signals_held():
            if self._task is None:
                # The task before the display: a bar started without its task prints an empty line.
                self._task = self._p.add_task(self._label, total=total, rate="-")
                self._p.start()
            task = self._p.tasks[0]
            rate = f"{done / task.elapsed:.1f}" if task.elapsed else "-"
            self._p.update(self._task, completed=done, rate=rate)

    def close(self) -> None:
        """Stop the bar (its last state stays on stderr unless transient); again: nothing."""
        with _signals_held():
            if self._p.live.is_started:  # stopping prints a line break on a non-terminal, each time
                self._p.stop()


class AnswerPrinter:
    """Prints query results as they arrive: JSON lines, a live table on a terminal, or tab-separated lines.

    ``path_mode``: the rows of a path query (route and step) rather than a near query (hop);
    ``all_mode``: the rows of a query over many nodes (node, found, how many things it found: no hop,
    no route); ``extra``: fields every JSON line of the run carries besides the result's
    (``store_id``, ``start``).
    """

    def __init__(
        self,
        as_json: bool,
        title: str,
        path_mode: bool,
        extra: dict[str, Any] | None = None,
        *,
        all_mode: bool = False,
    ) -> None:
        self.as_json = as_json
        self.path_mode = path_mode
        self.all_mode = all_mode
        self.extra = extra or {}
        self.rows: list[Any] = []
        self.live: Any = None
        if not as_json and sys.stdout.isatty():
            from rich.live import Live

            if all_mode:
                cols = ["node", "found", "detections", "degraded", "answer"]
            else:
                cols = [*(["route", "step"] if path_mode else ["hop"]), "node", "dist m", "found", "degraded", "answer"]
            self.table = Table(*cols, title=cell(title), expand=True)
            self.live = Live(self.table, console=out, refresh_per_second=8)
            self.live.start()

    def __call__(self, r: Any) -> None:
        self.rows.append(r)
        if self.as_json:
            from datagraph_cli.formats.answers import NodeRow

            emit_json(NodeRow.model_validate({**r.to_json(), **self.extra}).to_json())
            return
        found = {True: "yes", False: "no", None: "?"}[r.found]
        text = (f"[{r.error}] " if r.error else "") + r.answer
        # A node built where the odometry was degraded: its cloud may be smeared or misplaced.
        degraded = "yes" if r.details.get("degraded") else "no"
        if self.all_mode:
            fields = [str(r.node), found, str(len(r.detections))]
        else:
            where = [str(r.route if r.route is not None else 0), str(r.step)] if self.path_mode else [str(r.hop)]
            fields = [*where, str(r.node), f"{r.distance_m:.1f}", found]
        if self.live is not None:
            style = {"yes": "bold green", "no": "", "?": "yellow"}[found]
            self.table.add_row(
                *fields, degraded, cell(text + (" (cached)" if r.cached else "")), style="red" if r.error else style
            )
        else:
            # Piped, the degraded column comes last: scripts that read the answer by its field keep it.
            tsv(*fields, text, degraded)

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()
            self.live = None


def object_texts(objects: list[dict[str, Any]]) -> list[str]:
    """An aggregate's objects, one text each: ``label (x, y) nodes 1,2``."""
    return [
        f"{o['label']} ({o['position'][0]:.1f}, {o['position'][1]:.1f}) nodes {','.join(map(str, o['nodes']))}"
        for o in objects
    ]


def print_aggregate(agg: Any, as_json: bool, extra: dict[str, Any]) -> None:
    """The aggregate of a query over many nodes (``ask.aggregate.Aggregate``) after its answers: a JSON
    line ``{"aggregate": {...}, **extra}``, a table row on a terminal, else one TSV line ``aggregate mode
    count objects asked/total unknown_nodes calls cached``."""
    d = agg.to_json()
    if as_json:
        from datagraph_cli.formats.answers import AggregateLine

        emit_json(AggregateLine.model_validate({"aggregate": d, **extra, "count_text": agg.count_text}).to_json())
        return
    objects = object_texts(d["objects"])
    asked = f"{d['nodes_asked']}/{d['nodes_total']}"
    rest = [",".join(map(str, d["unknown_nodes"])) or "-", str(d["calls"]), str(d["cached"])]
    if not sys.stdout.isatty():
        tsv("aggregate", d["mode"], agg.count_text, "; ".join(objects) or "-", asked, *rest)
        return
    columns = ("mode", "count", "objects", "nodes asked", "unknown nodes", "calls", "cached")
    t = Table(*columns, title=cell(f"aggregate: {d['question']}"))
    one_per_line = Text("\n").join(cell(o) for o in objects) if objects else cell("-")
    t.add_row(cell(d["mode"]), cell(agg.count_text), one_per_line, cell(asked), *(cell(c) for c in rest))
    _print_table(t)
