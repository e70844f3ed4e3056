#!/usr/bin/env bash
# Set up (if needed) and run every check: lint, types, tests. This is what CI runs.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check .
.venv/bin/mypy
.venv/bin/python -m pytest -q "$@"
# the deployment path in a fresh venv without torch, on the shipped bundle
bash scripts/notorch_check.sh models/scatterdet-synth
