#!/usr/bin/env bash
# Set up (if needed) and run every check: lint, types, tests. This is what CI runs.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check .
.venv/bin/mypy
.venv/bin/python -m pytest -q "$@"
# the deployment path: the built wheel in a fresh venv without torch, with the bundle it carries
bash scripts/notorch_check.sh
