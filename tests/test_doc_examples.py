"""The docs run: every example command of README.md, docs/*.md and each command's --help exits 0 on the
sample, and the figures the README states about the sample are the sample's.

Where examples come from:

* the ``datagraph ...`` lines of the bash code blocks (a block is one session: its lines run in
  order in one folder, so a later line may read what an earlier one wrote);
* inline ``datagraph ...`` spans with concrete arguments (a file name, no STORE-like placeholder);
* the ``Example: [bold]...[/bold]`` of every command's help, as typer shows it.

Each runs with bash in a fresh folder holding what the docs assume the reader has: the sample log at
``sample_logs/building.mcap`` with its scene and ground truth (copies: one example regenerates them in
place) and, unless the example builds it, ``building.datagraph``, a copy of the session's sample store.
Paths under /tmp/ are put in that folder; an ``--lmm-url`` is the URL of the fake chat-completions
server (tests/fake_lmm.py).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fake_lmm import FakeLMM

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
SAMPLE_LOG = ROOT / "sample_logs" / "building.mcap"
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_BLOCKS = {"bash", "sh", "shell", "console"}
FILE_ARG = re.compile(r"\.(datagraph|mcap|bag|png|jsonl)\b")
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*(\.[a-z]+)?$")  # STORE, LOG, ID, OUT.mcap, NEW.datagraph
SKIPPED = {
    "datagraph simulate /tmp/big.mcap --rooms 100 --laps 2": "a 1 km drive: minutes of CPU to write, as its doc says",
    "datagraph simulate /tmp/ward.mcap --layout ward --rooms 13 --laps 3 --sensor os-32 --columns 512 --vibration 2 "
    "--azimuth-jitter 0.05 --dropout 0.01": "3807 scans of 16384 beams: many minutes to write (the help's example "
    "is the same testbed cut short)",
}


@dataclass(frozen=True)
class Snippet:
    where: str  # file:line, or the --help it is shown by
    commands: tuple[str, ...]


def _strip_comment(line: str) -> str:
    """The line without a trailing shell comment (a # after a blank, outside quotes)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def _concrete(command: str) -> bool:
    """An inline span that is an example to run, not a mention of a command's syntax."""
    try:
        words = shlex.split(command)
    except ValueError:
        return False
    return (
        "..." not in command
        and not any(PLACEHOLDER.match(w) for w in words)
        and any(FILE_ARG.search(w) for w in words[2:])
    )


def doc_snippets(path: Path) -> Iterator[Snippet]:
    name = path.relative_to(ROOT).as_posix()
    lines = path.read_text(encoding="utf-8").splitlines()
    block: list[str] | None = None  # the commands of the shell block we are in
    language, start, pending = "", 0, ""
    for number, line in enumerate(lines, 1):
        fence = re.match(r"^\s*```(\w*)", line)
        if fence:
            if block is None:
                block, language, start = [], fence.group(1), number
            else:
                if language in SHELL_BLOCKS and block:
                    yield Snippet(f"{name}:{start}", tuple(block))
                block = None
            continue
        if block is not None:
            text = pending + _strip_comment(line).strip()
            if text.endswith("\\"):
                pending = text[:-1].rstrip() + " "
                continue
            pending = ""
            if text.startswith("datagraph "):
                block.append(text)
            continue
        for command in re.findall(r"`(datagraph [^`]+)`", line):
            if _concrete(command):
                yield Snippet(f"{name}:{number}", (command,))


def cli_commands() -> Iterator[tuple[list[str], Any]]:
    """(["datagraph", ...], click command) of the app, its groups and every command in them."""
    import typer.main

    from datagraph_cli.cli.app import app

    def walk(command: Any, path: list[str]) -> Iterator[tuple[list[str], Any]]:
        yield path, command
        for name, sub in sorted(getattr(command, "commands", {}).items()):
            yield from walk(sub, [*path, name])

    yield from walk(typer.main.get_command(app), ["datagraph"])


def help_snippets() -> Iterator[Snippet]:
    for path, command in cli_commands():
        for example in re.findall(r"Example: \[bold\](.+?)\[/bold\]", command.help or "", flags=re.S):
            yield Snippet(" ".join([*path, "--help"]), (" ".join(example.split()),))


def all_snippets() -> list[Snippet]:
    """Every example, each distinct one once (the first place that shows it names it)."""
    seen: dict[tuple[str, ...], Snippet] = {}
    for snippet in [s for doc in DOCS for s in doc_snippets(doc)] + list(help_snippets()):
        seen.setdefault(snippet.commands, snippet)
    return list(seen.values())


SNIPPETS = all_snippets()


@pytest.fixture(scope="module")
def lmm_server():
    with FakeLMM() as server:
        yield server


@pytest.fixture(scope="module")
def cli_bin(tmp_path_factory) -> Path:
    """A folder holding a ``datagraph`` that runs this interpreter's datagraph_cli."""
    folder = tmp_path_factory.mktemp("bin")
    script = folder / "datagraph"
    script.write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -m datagraph_cli "$@"\n')
    script.chmod(0o755)
    return folder


def localise(command: str, lmm_url: str) -> str:
    """The command as it runs here: /tmp/ paths in the working folder, the fake server's URL."""
    command = re.sub(r"(?<![\w./])/tmp/", "./", command)
    return re.sub(r"--lmm-url\s+\S+", f"--lmm-url {lmm_url}", command)


def test_every_command_shows_an_example():
    every = {" ".join([*path, "--help"]) for path, _ in cli_commands()}
    assert {"datagraph --help", "datagraph cache clear --help", "datagraph render --help"} <= every
    assert every == {s.where for s in help_snippets()}


def test_the_docs_have_examples_of_every_command():
    # The extraction finds them (a change of the docs' layout that hid the examples would pass
    # every test below without running anything).
    named = {s.commands[0].split()[1] for s in SNIPPETS if not s.where.endswith("--help")}
    assert {"build", "topics", "info", "query-near", "query-path", "prepare", "cache", "render", "simulate"} <= named
    assert any("--lmm-url" in c for s in SNIPPETS for c in s.commands)


@pytest.mark.parametrize("snippet", SNIPPETS, ids=[f"{s.where}: {s.commands[0][:60]}" for s in SNIPPETS])
def test_example_runs(snippet, sample_store, cli_bin, lmm_server, tmp_path):
    commands = [c for c in snippet.commands if c not in SKIPPED]
    if not commands:
        pytest.skip("; ".join(f"{c}: {SKIPPED[c]}" for c in snippet.commands))
    work = tmp_path / "work"
    (work / "sample_logs").mkdir(parents=True)
    for name in (SAMPLE_LOG.name, "building_scene.json", "building_gt.tum"):  # the log and its ground truth
        shutil.copy(SAMPLE_LOG.with_name(name), work / "sample_logs" / name)
    if not any(re.search(r"\bdatagraph build\b", c) for c in commands):
        shutil.copytree(sample_store, work / "building.datagraph", ignore=shutil.ignore_patterns("cache.sqlite*"))
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DATAGRAPH_", "OPENAI_"))}
    env["PATH"] = f"{cli_bin}{os.pathsep}{env.get('PATH', '')}"
    for command in commands:
        asked_before = len(lmm_server.requests)
        run = localise(command, lmm_server.url)
        proc = subprocess.run(
            ["bash", "-c", f"set -o pipefail; {run}"],
            cwd=work,
            env=env,
            capture_output=True,
            text=True,
            timeout=900,
        )
        said = f"{snippet.where}: {command}\n--- stderr:\n{proc.stderr[-3000:]}"
        assert proc.returncode == 0, said
        assert "Traceback" not in proc.stderr + proc.stdout, said
        assert not re.search(r"^(error|internal error):", proc.stderr, flags=re.M), said
        if "--lmm-url" in command:  # the example did talk to a server: the one given
            assert len(lmm_server.requests) > asked_before, said


# --------------------------------------------------------------------------------------------------
# The figures the README states about the sample


def _readme() -> str:
    return " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())


ARROW = " \N{RIGHTWARDS ARROW} "


def _num(v: float) -> str:
    return f"{v:.1f}".replace("-", "\N{MINUS SIGN}")


def test_readme_figures_are_the_samples(sample_build):
    from datagraph_cli import load_store
    from datagraph_cli.ask.queries import Asking, query_near, query_path
    from datagraph_cli.backends.builtin import BuiltinBackend

    result, path = sample_build
    store = load_store(path)
    info = store.info()
    asking = Asking(backend=BuiltinBackend(), cache=None, concurrency=2)
    try:
        run, _ = query_near(store, "is there a person lying on the floor?", asking, node=0, stop_on_found=True)
        near = list(run)
        run, _ = query_near(store, "is there a person lying on the floor?", asking, node=0)
        every = list(run)
        run, plan = query_path(store, "is the corridor blocked?", asking, source=0, target=max(store.nodes))
        path_rows = list(run)
    finally:
        asking.close()

    # What the sample is ...
    assert result.scans_registered == result.scans_read
    assert sum(info.edges_by_kind.values()) == result.edges and info.components == 1
    kinds = ", ".join(f"{n} `{kind}`" for kind, n in sorted(info.edges_by_kind.items(), key=lambda kv: -kv[1]))
    found = [r for r in near if r.found]
    assert len(found) == 1 and near[-1] is found[0]  # the near query stopped at its one yes
    hit = found[0]
    yes = [r.node for r in every if r.found]  # every node that measures the body, without stopping
    assert yes[0] == hit.node and len(yes) >= 2
    person = next(o for o in hit.details["measurements"]["objects"] if o["person_sized"])
    route = plan.routes[0]
    assert [r.node for r in path_rows] == route and all(r.found is False for r in path_rows)
    # ... is what the README says.
    readme = _readme()
    stated = [
        f"all {result.scans_read} scans registered",
        f"{result.nodes} nodes and {result.edges} edges ({kinds}), one connected component",
        f"The trajectory is {result.path_length_m:.1f} m long",
        f"nodes {', '.join(str(r.node) for r in near[:-1])} answer no; **node {hit.node}**, {hit.hop} hops and "
        f"{hit.distance_m:.1f} m of travel from node {near[0].node}, answers yes",
        f"one person-sized object lying at ({_num(person['centre'][0])}, {_num(person['centre'][1])}), "
        f"{person['length']:.2f} \N{MULTIPLICATION SIGN} {person['width']:.2f} m, {person['height']:.2f} m high",
        f"{len(near)} of {result.nodes} nodes asked",
        f"without `--stop-on-found` nodes {', '.join(map(str, sorted(yes)))} report it",
        f"the shortest route {ARROW.join(map(str, route))}; every node answers that a 0.6 m wide "
        "robot can pass (`found: false`",
    ]
    for phrase in stated:
        assert phrase in readme, phrase


@pytest.mark.parametrize("writer, form", [("ros2_mcap", "ROS 2 `.mcap`"), ("ros1_mcap", "ROS 1 `.mcap`")])
def test_readme_names_the_encoding_topics_prints(writer, form, cli_bin, tmp_path):
    # The README's list of log forms names each one's encoding as `datagraph topics` prints it.
    from logwriters import WRITERS, random_scans

    log = WRITERS[writer](tmp_path, "/points", random_scans(2, 200))
    proc = subprocess.run(
        [str(cli_bin / "datagraph"), "topics", str(log), "--json"], capture_output=True, text=True, check=True
    )
    encodings = {json.loads(line)["encoding"] for line in proc.stdout.splitlines()}
    assert len(encodings) == 1
    assert f"{form} (`{encodings.pop()}`)" in _readme()
