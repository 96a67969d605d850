#!/usr/bin/env bash
# Creates .venv-devkit with nuscenes-devkit 1.2.0, used only by tests/test_devkit.py to cross-check this
# project's nuScenes reader and projection against the reference implementation. It is a separate venv
# because the devkit pins numpy<2 and Shapely~=2.0.3, which clash with the project's own environment.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -x .venv-devkit/bin/python ] && .venv-devkit/bin/python -c "import nuscenes.nuscenes" 2>/dev/null; then
  exit 0
fi
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
[ -x .venv-devkit/bin/python ] || "$PY" -m venv .venv-devkit
# This machine's pip config names local index folders that may be absent; pip warns about each one.
quiet() { "$@" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2); }
quiet .venv-devkit/bin/pip install -q --upgrade pip
quiet .venv-devkit/bin/pip install -q "nuscenes-devkit==1.2.0"
.venv-devkit/bin/python -c "import nuscenes.nuscenes"
