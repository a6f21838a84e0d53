"""Check that requirements/lock.txt is in step with pyproject.toml and with the installed venv.

Run by .ci/run after scripts/setup.sh. Fails (exit 1, one line a problem) when a dependency that
pyproject.toml declares, at run time or in the test extra, has no pin in the lock, or its pin does not
satisfy the declared range (the lock is stale: refresh it with scripts/lock.sh), or when the venv holds
another version than the lock pins (setup did not install through the lock).
"""

from __future__ import annotations

import sys
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parent.parent


def read_lock(path: Path) -> tuple[dict[str, Version], list[str]]:
    pins: dict[str, Version] = {}
    problems: list[str] = []
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        if not sep or not version.strip():
            problems.append(f"{path.name}:{n}: '{line}' is not an exact pin (name==version)")
            continue
        key = canonicalize_name(name.strip())
        if key in pins:
            problems.append(f"{path.name}:{n}: {name.strip()} is pinned twice")
        pins[key] = Version(version.strip())
    return pins, problems


def main() -> int:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = [*project["dependencies"], *project["optional-dependencies"].get("test", [])]
    pins, problems = read_lock(ROOT / "requirements" / "lock.txt")
    for spec in declared:
        req = Requirement(spec)
        key = canonicalize_name(req.name)
        if key not in pins:
            problems.append(f"{req.name} is declared in pyproject.toml but not pinned in the lock: run scripts/lock.sh")
        elif not req.specifier.contains(pins[key], prereleases=True):
            problems.append(f"{req.name}=={pins[key]} in the lock does not satisfy '{spec}': run scripts/lock.sh")
    if "--installed" in sys.argv[1:]:
        for key, version in sorted(pins.items()):
            try:
                have = Version(metadata.version(key))
            except metadata.PackageNotFoundError:
                continue  # pinned for an optional path this venv did not install
            if have != version:
                problems.append(f"{key} {have} is installed but the lock pins {version}: run scripts/setup.sh")
    for problem in problems:
        print(f"check_lock: {problem}", file=sys.stderr)
    if not problems:
        print(f"check_lock: {len(declared)} declared dependencies, {len(pins)} pins, all in step", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
