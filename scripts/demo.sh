#!/usr/bin/env bash
# The main job on a fresh machine: set up, generate a sample scene, draw its contact sheet.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${OUT:-out/demo}
.venv/bin/scatterdet synth --out "$OUT/data" --scenes 1 --seed 7 --val-fraction 0
SCENE=$(ls -d "$OUT"/data/train/*/ | head -n 1)
.venv/bin/scatterdet show "$SCENE" --out "$OUT/sheet.png"
echo "contact sheet: $OUT/sheet.png"
