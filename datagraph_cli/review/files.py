"""Where a review file is written, and what it wrote (``Written``): the target checked before anything
is written (bad input is one line and no file), and write errors said in the user's words. Each writer
writes to a temporary file beside the target and renames it into place when complete, so a failed or
interrupted export leaves no file behind."""

from __future__ import annotations

import errno
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datagraph_cli.errors import InputError


def check_output(target: Path, suffix: str, param: str = "output") -> Path:
    """``target`` if a file of type ``suffix`` (".mcap") can be written there, else an InputError."""
    kind = suffix.lstrip(".").upper()
    if target.suffix.lower() != suffix:
        raise InputError(f"`{param}` {target}: the review is written as {kind}; name it something{suffix}", param=param)
    if target.is_dir():
        raise InputError(f"`{param}` {target} is a folder; give the file to write, e.g. {target / ('review' + suffix)}")
    if target.parent.exists() and not target.parent.is_dir():
        raise InputError(f"`{param}` {target}: {target.parent} is a file, not a folder; choose another `{param}`")
    if not target.parent.is_dir():
        raise InputError(
            f"`{param}` {target}: the folder {target.parent} does not exist; create it or choose another `{param}`"
        )
    return target


def temporary_beside(target: Path) -> Path:
    """The temporary file a writer fills before renaming it to ``target`` (hidden, this process's)."""
    return target.parent / f".{target.name}.tmp-{os.getpid()}"


def write_error(exc: OSError, target: Path, param: str = "output") -> InputError:
    reason = "no space left on the device" if exc.errno == errno.ENOSPC else exc.strerror or str(exc)
    return InputError(f"cannot write {target}: {reason}; choose another `{param}`", param=param)


@dataclass(kw_only=True)
class Written:
    """What a review writer wrote: the file, its size, what it holds, the log span it covers."""

    output: Path
    bytes: int
    nodes: int
    edges: int
    routes: int
    objects: int
    clouds: int
    images: int = 0
    start_ns: int
    end_ns: int
    skipped: list[str] = field(default_factory=list)  # what the store lacks (an older store's trajectory)

    def _held(self) -> dict[str, Any]:
        """The writer's own count of what the file holds (messages per topic, entities)."""
        return {}

    def _held_text(self) -> str:
        return ""

    def summary(self) -> str:
        """One line for the terminal: the file written and what it holds."""
        return (
            f"wrote {self.output}: {self.nodes} nodes, {self.edges} edges, {self.routes} routes, "
            f"{self.objects} objects, {self.clouds} clouds, {self.images} images, {self._held_text()} "
            f"({self.bytes / 1e6:.1f} MB), log time {self.start_ns / 1e9:.3f} - {self.end_ns / 1e9:.3f} s"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "output": str(self.output),
            "bytes": self.bytes,
            **self._held(),
            "nodes": self.nodes,
            "edges": self.edges,
            "routes": self.routes,
            "objects": self.objects,
            "clouds": self.clouds,
            "images": self.images,
            "time_span": [self.start_ns / 1e9, self.end_ns / 1e9],
            "skipped": self.skipped,
        }
