#!/usr/bin/env bash
# Sets up everything the test suite needs and runs it. This is the README's test command.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/setup_devkit.sh
exec .venv/bin/python -m pytest "$@"
