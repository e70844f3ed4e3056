#!/usr/bin/env bash
# The deployment path without torch: installs ScatterDet's base dependencies only (no train
# extra) into a throwaway venv, checks that torch cannot be imported there, generates a scene
# and runs `scatterdet detect` on it with the bundle given.
#
#   scripts/notorch_check.sh BUNDLE_DIR
#
# Env: PYTHON (python3), FRAMES (12) and SIZE (320x240) of the generated scene, SRC (the
# working tree to install; default this repository, tracked and untracked-but-not-ignored
# files), KEEP=1 keeps the work folder. Exits non-zero when any step fails.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
if [ $# -ne 1 ]; then
  echo "usage: $0 BUNDLE_DIR" >&2
  exit 2
fi
BUNDLE="$(cd "$1" 2>/dev/null && pwd)" || { echo "notorch_check: no bundle directory $1" >&2; exit 2; }
[ -f "$BUNDLE/manifest.json" ] || { echo "notorch_check: $BUNDLE has no manifest.json" >&2; exit 2; }
PY=${PYTHON:-python3}
SRC=${SRC:-$ROOT}
WORK="$(mktemp -d "${TMPDIR:-/tmp}/notorch_check.XXXXXX")"
if [ "${KEEP:-0}" != 1 ]; then trap 'rm -rf "$WORK"' EXIT; fi
start=$SECONDS
step() { echo "[notorch_check +$((SECONDS - start))s] $*"; }

step "copying the working tree of $SRC into $WORK/src"
mkdir -p "$WORK/src"
if git -C "$SRC" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
  (cd "$SRC" && git ls-files -z --cached --others --exclude-standard \
    | tar --null -T - --ignore-failed-read -cf - 2>/dev/null) | tar -C "$WORK/src" -xf -
else
  cp -a "$SRC/." "$WORK/src/"
fi

step "creating a venv with the base install only (pip install -c constraints.txt .)"
"$PY" -m venv "$WORK/venv"
VPY="$WORK/venv/bin/python"
(cd "$WORK/src" && "$VPY" -m pip install -q -c constraints.txt .)

step "checking that torch is not installed"
if "$VPY" -c "import torch" 2>/dev/null; then
  echo "notorch_check: FAIL: torch is importable in the base install" >&2
  exit 1
fi

step "generating a scene (FRAMES=${FRAMES:-12}, SIZE=${SIZE:-320x240})"
cd "$WORK"  # run away from the source tree so that only the installed package is imported
"$WORK/venv/bin/scatterdet" synth --out "$WORK/data" --scenes 1 --seed 11 \
  --frames "${FRAMES:-12}" --size "${SIZE:-320x240}" --val-fraction 0 --workers 1 --no-progress
SCENE="$(ls -d "$WORK"/data/train/*/ | head -n 1)"

step "scatterdet detect $SCENE --bundle $BUNDLE"
"$WORK/venv/bin/scatterdet" detect "$SCENE" --out "$WORK/out" --bundle "$BUNDLE"
for f in detections.json points.ply scene.glb overview.png; do
  [ -s "$WORK/out/$f" ] || { echo "notorch_check: FAIL: $f was not written" >&2; exit 1; }
done
"$VPY" - "$WORK/out/detections.json" <<'EOF'
import json, sys
data = json.load(open(sys.argv[1]))
assert data["keyframes"], "no keyframes in detections.json"
assert "torch" not in sys.modules
print(f"detections.json: {len(data['detections'])} detections on {len(data['keyframes'])} "
      "keyframes")
EOF
step "OK: the base install detects without torch"
