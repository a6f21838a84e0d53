"""The lock (requirements/lock.txt) is in step with pyproject.toml: scripts/check_lock.py."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _check(root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(root / "scripts" / "check_lock.py")], capture_output=True, text=True, check=False
    )


def test_the_committed_lock_pins_every_declared_dependency() -> None:
    done = _check(ROOT)
    assert done.returncode == 0, done.stderr
    assert "all in step" in done.stderr


def _copy(tmp_path: Path, lock: str, pyproject: str | None = None) -> Path:
    (tmp_path / "scripts").mkdir()
    (tmp_path / "requirements").mkdir()
    (tmp_path / "scripts" / "check_lock.py").write_text((ROOT / "scripts" / "check_lock.py").read_text())
    (tmp_path / "pyproject.toml").write_text(pyproject or (ROOT / "pyproject.toml").read_text())
    (tmp_path / "requirements" / "lock.txt").write_text(lock)
    return tmp_path


def test_a_dependency_missing_from_the_lock_is_named(tmp_path: Path) -> None:
    lock = "".join(
        line + "\n"
        for line in (ROOT / "requirements" / "lock.txt").read_text().splitlines()
        if not line.lower().startswith("networkx==")
    )
    done = _check(_copy(tmp_path, lock))
    assert done.returncode == 1
    assert "networkx is declared in pyproject.toml but not pinned in the lock" in done.stderr


def test_a_pin_outside_the_declared_range_is_named(tmp_path: Path) -> None:
    text = (ROOT / "requirements" / "lock.txt").read_text()
    lock = "\n".join("kiss-icp==2.0.0" if line.startswith("kiss-icp==") else line for line in text.splitlines())
    done = _check(_copy(tmp_path, lock))
    assert done.returncode == 1
    assert "kiss-icp==2.0.0 in the lock does not satisfy" in done.stderr


def test_a_range_is_not_a_pin(tmp_path: Path) -> None:
    text = (ROOT / "requirements" / "lock.txt").read_text()
    done = _check(_copy(tmp_path, text + "numpy>=1.26\n"))
    assert done.returncode == 1
    assert "is not an exact pin" in done.stderr
