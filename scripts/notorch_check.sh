#!/usr/bin/env bash
# The deployment path without torch, from a built wheel: builds ScatterDet's wheel, checks that
# it carries the shipped bundle (the files its manifest names) and the viewer's page (setup.py
# builds it with npm, which must be installed), installs it with the base dependencies only (no
# extra: no torch, no Ray) into a throwaway venv, checks that torch cannot be imported there,
# and then, from a folder outside the source tree with no bundle flag: `scatterdet warmup`
# compiles the glue's kernels into the installed package's cache, `Detector()` detects in
# Python, `scatterdet detect` writes its files (viewer.html among them), `scatterdet serve`
# becomes ready, and `scatterdet batch` (local engine) detects a folder of scenes.
#
#   scripts/notorch_check.sh [BUNDLE_DIR]
#
# BUNDLE_DIR (optional): `scatterdet detect` and `scatterdet batch` also run with
# --bundle BUNDLE_DIR (e.g. an INT8 bundle). Env: PYTHON (python3), FRAMES (12) and SIZE
# (320x240) of the generated scenes, SRC (the working tree to build; default this repository,
# tracked and untracked-but-not-ignored files), KEEP=1 keeps the work folder. Exits non-zero
# when any step fails.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
if [ $# -gt 1 ]; then
  echo "usage: $0 [BUNDLE_DIR]" >&2
  exit 2
fi
BUNDLE_FLAG=()
if [ $# -eq 1 ]; then
  BUNDLE="$(cd "$1" 2>/dev/null && pwd)" || { echo "notorch_check: no bundle directory $1" >&2; exit 2; }
  [ -f "$BUNDLE/manifest.json" ] || { echo "notorch_check: $BUNDLE has no manifest.json" >&2; exit 2; }
  BUNDLE_FLAG=(--bundle "$BUNDLE")
fi
PY=${PYTHON:-python3}
SRC=${SRC:-$ROOT}
WORK="$(mktemp -d "${TMPDIR:-/tmp}/notorch_check.XXXXXX")"
SERVER_PID=
cleanup() {
  if [ -n "$SERVER_PID" ]; then kill "$SERVER_PID" 2>/dev/null || true; fi
  if [ "${KEEP:-0}" != 1 ]; then rm -rf "$WORK"; fi
}
trap cleanup EXIT
start=$SECONDS
step() { echo "[notorch_check +$((SECONDS - start))s] $*"; }
fail() { echo "notorch_check: FAIL: $*" >&2; exit 1; }

step "copying the working tree of $SRC into $WORK/src"
mkdir -p "$WORK/src"
if git -C "$SRC" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
  (cd "$SRC" && git ls-files -z --cached --others --exclude-standard \
    | tar --null -T - --ignore-failed-read -cf - 2>/dev/null) | tar -C "$WORK/src" -xf -
else
  cp -a "$SRC/." "$WORK/src/"
fi

step "creating a venv for the base install"
"$PY" -m venv "$WORK/venv"
VPY="$WORK/venv/bin/python"
SD="$WORK/venv/bin/scatterdet"

step "building the wheel (pip wheel --no-deps)"
"$VPY" -m pip wheel -q --no-deps -w "$WORK/dist" "$WORK/src" 2>"$WORK/wheel.log" \
  || { cat "$WORK/wheel.log" >&2; fail "the wheel did not build"; }
WHEEL="$(ls "$WORK"/dist/scatterdet-*.whl)"
"$PY" - "$WHEEL" "$WORK/src/models/scatterdet-synth/manifest.json" <<'EOF'
import json, sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
stages = json.load(open(sys.argv[2]))["stages"]
want = ["manifest.json", *(s["file"] for s in stages.values())]
missing = [f for f in want if f"sdk/bundles/scatterdet-synth/{f}" not in names]
if missing:
    sys.exit(f"notorch_check: FAIL: the wheel lacks sdk/bundles/scatterdet-synth/{missing}")
print(f"the wheel carries the shipped bundle: {', '.join(want)}")
if "sdk/viewer_page/viewer.html" not in names:
    sys.exit("notorch_check: FAIL: the wheel lacks the viewer's page sdk/viewer_page/viewer.html")
print("the wheel carries the viewer's page: sdk/viewer_page/viewer.html")
EOF

step "installing the wheel with the base dependencies only (no extras)"
"$VPY" -m pip install -q -c "$WORK/src/constraints.txt" "$WHEEL"

step "checking that torch and ray are not installed"
if "$VPY" -c "import torch" 2>/dev/null; then fail "torch is importable in the base install"; fi
if "$VPY" -c "import ray" 2>/dev/null; then fail "ray is importable in the base install"; fi

step "generating two scenes (FRAMES=${FRAMES:-12}, SIZE=${SIZE:-320x240})"
cd "$WORK"  # run away from the source tree so that only the installed package is imported
"$SD" synth --out "$WORK/data" --scenes 2 --seed 11 --frames "${FRAMES:-12}" \
  --size "${SIZE:-320x240}" --val-fraction 0 --workers 1 --no-progress
SCENE="$(ls -d "$WORK"/data/train/*/ | head -n 1)"

step "scatterdet warmup (the glue's kernels, compiled into the installed package's cache)"
"$SD" warmup --quiet | tee "$WORK/warmup.log"
grep -q "$WORK/venv/" "$WORK/warmup.log" || fail "scatterdet warmup did not cache into the venv"

step "Detector() with the installed default bundle and viewer page"
"$VPY" - "$SCENE" <<'EOF'
import sys, sysconfig
from pathlib import Path
from sdk import Detector, default_bundle_path
from sdk.viewer import viewer_template_path
site = Path(sysconfig.get_paths()["purelib"]).resolve()
bundle = default_bundle_path().resolve()
assert site in bundle.parents, f"the default bundle {bundle} is not the installed package's"
page = viewer_template_path().resolve()
assert site in page.parents and page.is_file(), f"the viewer page {page} is not the package's"
result = Detector().detect(sys.argv[1])
assert "torch" not in sys.modules
print(f"Detector(): {len(result.detections)} detections with {bundle}")
EOF

step "scatterdet detect $SCENE ${BUNDLE_FLAG[*]}"
"$SD" detect "$SCENE" --out "$WORK/out" "${BUNDLE_FLAG[@]}"
for f in detections.json points.ply scene.glb overview.png viewer.html; do
  [ -s "$WORK/out/$f" ] || fail "$f was not written"
done
"$VPY" - "$WORK/out/detections.json" "$WORK/out/viewer.html" <<'EOF'
import json, sys
data = json.load(open(sys.argv[1]))
assert data["keyframes"], "no keyframes in detections.json"
print(f"detections.json: {len(data['detections'])} detections on {len(data['keyframes'])} "
      "keyframes")
page = open(sys.argv[2], encoding="utf-8").read()
assert "/*SCATTERDET_DATA*/" not in page and '"mode":"result"' in page, "viewer.html is empty"
print(f"viewer.html: {len(page) // 1024} KiB with the result")
EOF

step "scatterdet serve (default bundle) until /readyz answers 200"
PORT="$("$VPY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
"$SD" serve --port "$PORT" --no-access-log >"$WORK/serve.log" 2>&1 &
SERVER_PID=$!
"$VPY" - "$PORT" <<'EOF' || { cat "$WORK/serve.log" >&2; fail "scatterdet serve did not become ready"; }
import sys, time, urllib.request
url = f"http://127.0.0.1:{sys.argv[1]}/readyz"
deadline = time.monotonic() + 120
while True:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            print(f"GET /readyz: {r.status}")
            break
    except OSError:
        if time.monotonic() > deadline:
            sys.exit(1)
        time.sleep(1)
EOF
kill "$SERVER_PID"
wait "$SERVER_PID" 2>/dev/null || true
SERVER_PID=

step "scatterdet batch $WORK/data/train (local engine, no Ray) ${BUNDLE_FLAG[*]}"
"$SD" batch "$WORK/data/train" --out "$WORK/batch" --no-progress "${BUNDLE_FLAG[@]}"
n="$(ls "$WORK"/batch/scenes/*/detections.json | wc -l)"
[ "$n" -eq 2 ] || fail "scatterdet batch wrote $n results for 2 scenes"
step "OK: the installed wheel detects without torch, with its own bundle"
