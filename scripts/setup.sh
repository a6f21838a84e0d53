#!/usr/bin/env bash
# Set up datagraph in ./.venv. With --test, also the test tools (pytest, ruff, mypy, Open3D) and the
# one system library Open3D's wheel loads.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
EXTRA=""
[ "${1:-}" = "--test" ] && EXTRA="[test]"
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"

# Open3D (a test dependency) imports only where libusb-1.0 is installed (Debian/Ubuntu: libusb-1.0-0).
if [ -n "$EXTRA" ] && ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "setup: installing libusb-1.0-0 (needed by Open3D)" >&2
  $SUDO apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >&2
fi

if [ ! -x .venv/bin/python ]; then
  "$PY" -c 'import sys; assert sys.version_info >= (3, 11), "datagraph needs Python 3.11+"'
  if ! "$PY" -m venv .venv >&2; then
    # Debian/Ubuntu's system Python keeps venv (ensurepip) in a package of its own.
    rm -rf .venv
    echo "setup: installing python3-venv" >&2
    $SUDO apt-get update -qq >&2
    ver=$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "python${ver}-venv" >&2 \
      || DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3-venv >&2
    "$PY" -m venv .venv
  fi
fi
# Every distribution comes from requirements/lock.txt (pip constraints), pip itself included, so a fresh
# machine installs exactly the versions CI was green with; scripts/lock.sh refreshes the lock.
.venv/bin/python -m pip install -q --disable-pip-version-check -c requirements/lock.txt pip >&2
.venv/bin/python -m pip install -q --disable-pip-version-check -c requirements/lock.txt -e ".$EXTRA" >&2
# pip byte-compiles what it copies into site-packages, but an editable install leaves the package's own
# modules to be compiled at import, and where PYTHONDONTWRITEBYTECODE is set nothing keeps the result:
# every start would compile them again. Compile them once here, as a normal install does.
.venv/bin/python -m compileall -q datagraph_cli >&2
echo "setup: ready (.venv/bin/datagraph)" >&2
