#!/usr/bin/env bash
# Paper Table 3 on the synthetic val split: every variant trains the detection stage for the
# same number of steps from the same stage-2 weights (the shipped checkpoint's image stage,
# depth and surface filter; its backbone and heads dropped) with the shipped recipe (CONFIG,
# default the shipped run's config: cached point features, any world yaw, canonical frame),
# then is evaluated on the same val scenes. The oracle-depth row trains and evaluates on the
# rendered depth (`scatterdet train --oracle-depth`).
#   [CONFIG=train_config.json] [THREADS=2] bash scripts/ablation.sh [DETECT_STEPS] [OUT_ROOT] [VARIANT ...]
# VARIANT: gs ps-nomv ps-nosf ps ps-oracle (default all).
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-1500}
ROOT=${2:-runs/ablation}
shift $(( $# > 2 ? 2 : $# ))
VARIANTS=${*:-ps ps-nosf ps-nomv gs ps-oracle}
CONFIG=${CONFIG:-models/scatterdet-synth-train/config.json}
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
  .venv/bin/scatterdet train --config "$CONFIG" --ablation "$ABL" --init "$INIT" "${ORACLE[@]}" \
    --steps "detect=$STEPS" --threads "$THREADS" --out "$ROOT/$v"
  .venv/bin/scatterdet eval "$ROOT/$v/model.safetensors" "${ORACLE[@]}" --threads "$THREADS" \
    --out "$ROOT/$v/eval"
done
"$PY" scripts/ablation_table.py "$ROOT"
