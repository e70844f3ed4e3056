#!/usr/bin/env bash
# Creates .venv (once) and installs ScatterDet with its train, dev, bench and fleet extras.
# torch is pinned to the CPU wheel on these machines' disk through constraints.txt. Then builds
# the browser viewer (npm) and makes sure chromium is there for its tests. Safe to run
# repeatedly.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -c constraints.txt -e '.[train,dev,bench,fleet]'

# The browser viewer (viewer/): three.js and esbuild from the npm registry, pinned by
# viewer/package-lock.json, bundled into viewer/dist/viewer.html, which sdk/viewer.py fills in.
# Debian's chromium for the viewer's browser tests (Playwright drives it; its own browser
# downloads cannot be had here). As root, whatever is missing comes from apt.
missing=""
command -v npm >/dev/null 2>&1 || missing="$missing nodejs npm"
[ -x /usr/bin/chromium ] || missing="$missing chromium"
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  else
    echo "setup: warning: missing$missing (sudo apt-get install$missing): without npm no" \
         "viewer.html is written, without chromium the browser tests skip" >&2
  fi
fi
if command -v npm >/dev/null 2>&1; then
  if [ ! -f viewer/node_modules/.package-lock.json ] ||
     [ viewer/package-lock.json -nt viewer/node_modules/.package-lock.json ]; then
    (cd viewer && npm ci --no-audit --no-fund --loglevel=error)
  fi
  (cd viewer && npm run --silent build)
fi
