#!/usr/bin/env bash
# Paper Table 3 on the synthetic val split: every variant trains the detection stage for the
# same number of steps from the same stage-2 weights (the shipped checkpoint's image stage,
# depth and surface filter; its backbone and heads dropped) with the shipped recipe (CONFIG,
# default the shipped detector run's config: cached point features in each variant's own
# bank, any world yaw, canonical frame, the config's learning rate), then is evaluated on the
# same val scenes. The oracle-depth row trains and evaluates on the rendered depth
# (`scatterdet train --oracle-depth`).
#   [CONFIG=train_config.json] [THREADS=2] [TRAIN_SCENES=N] [EVAL_SCENES=M] \
#     bash scripts/ablation.sh [DETECT_STEPS] [OUT_ROOT] [VARIANT ...]
# VARIANT: gs ps-nomv ps-nosf ps ps-oracle (default all). TRAIN_SCENES trains on the first N
# scenes of data/synth/train only (a smaller, equal budget per row); EVAL_SCENES evaluates the
# first M val scenes (default all). The table (ablation.md, ablation.json) is written into
# OUT_ROOT, or into TABLE_OUT when set.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-1500}
ROOT=${2:-runs/ablation}
shift $(( $# > 2 ? 2 : $# ))
VARIANTS=${*:-ps ps-nosf ps-nomv gs ps-oracle}
CONFIG=${CONFIG:-models/scatterdet-synth-train/detector_config.json}
DATA=data/synth
if [ -n "${TRAIN_SCENES:-}" ]; then
  # a dataset of the first N training scenes (links, nothing copied) and the whole val split
  DATA="$ROOT/data"
  mkdir -p "$DATA/train"
  ls data/synth/train | sort | head -n "$TRAIN_SCENES" | while read -r s; do
    ln -sfn "$(pwd)/data/synth/train/$s" "$DATA/train/$s"
  done
  ln -sfn "$(pwd)/data/synth/val" "$DATA/val"
fi
LIMIT=()
if [ -n "${EVAL_SCENES:-}" ]; then LIMIT=(--limit "$EVAL_SCENES"); fi
PY=.venv/bin/python
THREADS=${THREADS:-2}
mkdir -p "$ROOT"
INIT="$ROOT/stage2.safetensors"
if [ ! -f "$INIT" ]; then
  "$PY" - "$INIT" <<'PYEOF'
import sys
from safetensors.numpy import load_file, save_file
src = load_file("models/scatterdet-synth-train/model.safetensors")
keep = {k: v for k, v in src.items() if k.split(".")[1] in ("image", "points")}
save_file(keep, sys.argv[1])
print(f"stage-2 init: {len(keep)} of {len(src)} tensors (image encoder, point features, surface filter)")
PYEOF
fi
for v in $VARIANTS; do
  ABL=$v; ORACLE=()
  if [ "$v" = "ps-oracle" ]; then ABL=ps; ORACLE=(--oracle-depth); fi
  .venv/bin/scatterdet train --config "$CONFIG" --data "$DATA" --ablation "$ABL" --init "$INIT" \
    "${ORACLE[@]}" \
    --steps "detect=$STEPS" --threads "$THREADS" --out "$ROOT/$v"
  .venv/bin/scatterdet eval "$ROOT/$v/model.safetensors" "${ORACLE[@]}" "${LIMIT[@]}" \
    --threads "$THREADS" \
    --out "$ROOT/$v/eval"
done
# the table beside the runs (docs/ holds the published ones: copy it there on purpose)
"$PY" scripts/ablation_table.py "$ROOT" --out "${TABLE_OUT:-$ROOT}"
