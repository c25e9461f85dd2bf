#!/usr/bin/env bash
# Set up pbd on a fresh machine: system library for open3d, a venv, the package and its test deps.
# Idempotent: a second run only checks. Usage: scripts/setup.sh  (then use .venv/bin/pbd)
set -euo pipefail
cd "$(dirname "$0")/.."

# open3d's wheel links libusb-1.0.so.0, which a fresh machine may lack.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "[setup] installing libusb-1.0 (needed by open3d)"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi
# MuJoCo's offscreen renderer on the CPU uses EGL (Mesa); OSMesa is the fallback.
if ! ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so.0'; then
  echo "[setup] installing Mesa EGL (offscreen depth rendering)"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libegl1 libgl1 libegl-mesa0 >/dev/null
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
"$PY" -c 'import sys; assert sys.version_info[:2] == (3, 11), f"pbd needs Python 3.11, found {sys.version.split()[0]}"'
[ -x .venv/bin/python ] || "$PY" -m venv .venv
stamp=.venv/.pbd-installed
# (re)install when the package description or the compiled codec's source changed since the last install
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ setup.py -nt "$stamp" ] || [ schemas/_ccodec.c -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e '.[test]'
  touch "$stamp"
fi
echo "[setup] ready: $(.venv/bin/python --version), pbd $(.venv/bin/python -c 'import pbd; print(pbd.__version__)')"
