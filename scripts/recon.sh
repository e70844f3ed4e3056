#!/usr/bin/env bash
# Reconstruction branch from the synth data, end to end (docs/MODEL.md, "Reconstruction"):
#   1. the mesh decoder on the shape library + the training objects' shape codes,
#   2. the fourth training stage `recon` (shape-code head) on the frozen shipped detector,
#   3. the export (the bundle gains the shape_code output and the shape_decoder stage),
#   4. the paper's Table 4 on the val split, and the picture.
# Environment: DATA (default data/synth), CKPT (the detector to start from), OUT (runs/recon),
# BUNDLE (out/scatterdet-synth-recon), STEPS (recon steps, 120), SCENES (val scenes, 60).
set -euo pipefail
cd "$(dirname "$0")/.."
S=${SCATTERDET:-.venv/bin/scatterdet}
PY=${PYTHON:-.venv/bin/python}
DATA=${DATA:-data/synth}
CKPT=${CKPT:-models/scatterdet-synth-train/model.safetensors}
OUT=${OUT:-runs/recon}
BUNDLE=${BUNDLE:-out/scatterdet-synth-recon}
STEPS=${STEPS:-120}
SCENES=${SCENES:-60}

# 1. decoder (about 10 minutes on 2 busy cores): runs/shape_decoder/{decoder.safetensors,
#    codes.npz, metrics.md (held-out quality)}
$S shape-decoder --data "$DATA" --out runs/shape_decoder --steps 1000
# 2. the head; --config keeps the detector's own config (anchors, sizes) from its run
$S train --config "$(dirname "$CKPT")/config.json" --data "$DATA" --init "$CKPT" \
  --steps "recon=$STEPS" --shape-library runs/shape_decoder --out "$OUT" --no-resume
# 3. export: the checkpoint has the reconstruction branch, so the bundle includes it
$S export "$OUT/model.safetensors" --out "$BUNDLE" --data "$DATA" --parity-scenes 3
# 4. Table 2 and Table 4 on the first $SCENES val scenes, and the figure
$S eval "$BUNDLE" --data "$DATA" --limit "$SCENES" --recon --out "$OUT/eval"
$PY scripts/recon_figure.py --bundle "$BUNDLE" --scene "$(ls -d "$DATA"/val/*/ | head -n 1)" \
  --out docs/img/recon.png
