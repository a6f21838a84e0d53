#!/usr/bin/env bash
# Refresh requirements/lock.txt: resolve pyproject.toml's runtime and test dependencies afresh in a
# throw-away venv and pin every installed distribution. scripts/setup.sh installs through it as pip
# constraints, so a fresh machine gets exactly what CI was green with. Review the diff, run
# ./scripts/run_tests.sh, then commit the lock with the change that needed it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$PY" -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip >&2
"$tmp/venv/bin/python" -m pip install -q --disable-pip-version-check ".[test]" >&2
{
  echo "# Every distribution of a fresh install of '.[test]', pinned; used as pip constraints by scripts/setup.sh."
  echo "# Refresh with scripts/lock.sh; scripts/check_lock.py (run by .ci/run) keeps it in step with pyproject.toml."
  echo "pip==$("$tmp/venv/bin/python" -m pip --version | awk '{print $2}')"
  "$tmp/venv/bin/python" -m pip freeze --exclude-editable --exclude datagraph | LC_ALL=C sort -f
} > requirements/lock.txt
echo "lock: wrote requirements/lock.txt ($(grep -vc '^#' requirements/lock.txt) pins)" >&2
