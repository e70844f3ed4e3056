#!/usr/bin/env bash
# Creates .venv (once) and installs ScatterDet with its train, dev and bench extras. torch is
# pinned to the CPU wheel on these machines' disk through constraints.txt. Safe to run repeatedly.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -c constraints.txt -e '.[train,dev,bench]'

# The browser viewer (viewer/): three.js and esbuild from the npm registry, pinned by
# viewer/package-lock.json, bundled into viewer/dist/viewer.html, which sdk/viewer.py fills in.
if ! command -v npm >/dev/null 2>&1; then
  echo "setup: npm (node >= 18) is needed to build the viewer (apt-get install nodejs npm)" >&2
  exit 1
fi
if [ ! -f viewer/node_modules/.package-lock.json ] ||
   [ viewer/package-lock.json -nt viewer/node_modules/.package-lock.json ]; then
  (cd viewer && npm ci --no-audit --no-fund --loglevel=error)
fi
(cd viewer && npm run --silent build)

# Debian's chromium for the viewer's browser tests (Playwright drives it; its own browser
# downloads cannot be had here).
if [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "setup: warning: /usr/bin/chromium is missing, the browser tests will skip" \
         "(sudo apt-get install chromium)" >&2
  fi
fi
