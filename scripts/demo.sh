#!/usr/bin/env bash
# The main job on a fresh machine: set up, generate a scene the model has never seen, draw its
# contact sheet, and detect its objects from its images and poses alone with the shipped bundle
# (models/scatterdet-synth) and its 2D detector.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${OUT:-out/demo}
# seed 7: scenes the shipped model was not trained on (its data used seed 0)
.venv/bin/scatterdet synth --out "$OUT/data" --scenes 1 --seed 7 --val-fraction 0
SCENE=$(ls -d "$OUT"/data/train/*/ | head -n 1)
.venv/bin/scatterdet show "$SCENE" --out "$OUT/sheet.png"
# from images and poses alone, as a scan comes: the generator's 2D boxes (drawn on the contact
# sheet) are set aside, so the bundle's own 2D detector finds the boxes
rm -rf "$OUT/boxes2d_set_aside" && mv "$SCENE/boxes2d" "$OUT/boxes2d_set_aside"
# the glue's numba kernels compile once per install (about 30 s, a line per kernel); without
# this the first detect would spend that time silently
.venv/bin/scatterdet warmup
# no --score-threshold: the bundle's default, chosen on val (best F1 at IoU 0.25)
.venv/bin/scatterdet detect "$SCENE" --out "$OUT/detect"
echo "contact sheet: $OUT/sheet.png"
echo "detections:    $OUT/detect/overview.png, $OUT/detect/detections.json, $OUT/detect/scene.glb"
echo "in 3D:         $OUT/detect/viewer.html (open it in a browser)"
