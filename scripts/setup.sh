#!/usr/bin/env bash
# Creates .venv (once) and installs ScatterDet with its train, dev, bench and fleet extras.
# torch is pinned to the CPU wheel on these machines' disk through constraints.txt. Safe to run
# repeatedly.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -c constraints.txt -e '.[train,dev,bench,fleet]'
