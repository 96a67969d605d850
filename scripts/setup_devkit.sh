#!/usr/bin/env bash
# Creates .venv-devkit with nuscenes-devkit 1.2.0, used only by tests/test_devkit.py to cross-check this
# project's nuScenes reader and projection against the reference implementation. It is a separate venv
# because the devkit pins numpy<2 and Shapely~=2.0.3, which clash with the project's own environment.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/side_venv.sh
side_venv .venv-devkit nuscenes.nuscenes
quiet .venv-devkit/bin/pip install -q "nuscenes-devkit==1.2.0"
.venv-devkit/bin/python -c "import nuscenes.nuscenes"
