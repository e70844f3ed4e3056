#!/usr/bin/env bash
# Paper Table 3 on the synthetic val split: every variant trains the detection stage for the
# same number of steps from the same stage-2 weights (depth + surface filter of the shipped
# run; its backbone and heads dropped), then is evaluated on the same val scenes.
#   [CONFIG=train_config.json] [THREADS=2] bash scripts/ablation.sh [DETECT_STEPS] [OUT_ROOT] [VARIANT ...]
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-500}
ROOT=${2:-runs/ablation}
shift $(( $# > 2 ? 2 : $# ))
VARIANTS=${*:-ps ps-nosf ps-nomv gs}
CFG=()
if [ -n "${CONFIG:-}" ]; then CFG=(--config "$CONFIG"); fi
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
  .venv/bin/scatterdet train "${CFG[@]}" --ablation "$v" --init "$INIT" \
    --steps "detect=$STEPS" --threads "$THREADS" --out "$ROOT/$v"
  .venv/bin/scatterdet eval "$ROOT/$v/model.safetensors" --threads "$THREADS" --out "$ROOT/$v/eval"
done
case " $VARIANTS " in *" ps "*) .venv/bin/scatterdet eval "$ROOT/ps/model.safetensors" --oracle-depth --threads "$THREADS" \
    --out "$ROOT/ps/eval_oracle" ;;
esac
"$PY" scripts/ablation_table.py "$ROOT"
