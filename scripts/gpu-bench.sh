#!/usr/bin/env bash
# GPU benchmark: level-14 SIBENIK and CONFERENCE at 1024x768 and 1920x1080, beam off and on,
# on both GPU back ends (vulkan through ash, wgpu), over the five cameras of fixtures/cameras:
# kernel Mrays/s (timestamp queries around ray generation, beam and trace) and wall Mrays/s
# (the whole frame: setup, dispatches, read-back of the image and hit records). Each back end
# loads and uploads an octree once (examples/gpu_bench.rs); each camera is rendered once to
# warm up, then REPEAT times (default 3), the fastest kept.
#
# Usage: scripts/gpu-bench.sh [--small]
#   --small: level 8 at 256x192 and 320x240, one repeat: the same steps at a size lavapipe (no
#            GPU) finishes in a minute or two, to check the script itself.
# Env: LEVEL, RES="WxH WxH", SCENES="sibenik conference", DEVICE=N|NAME, REPEAT=N,
#      OCTREES=DIR (where NAME-LEVEL.esvo are read from or built into; default target/bench).
# The goal on an H100-class GPU: >= 3000 kernel Mrays/s at 1920x1080 on CONFERENCE.
set -euo pipefail
cd "$(dirname "$0")/.."
scenes=../shared/scenes
[ -d "$scenes" ] || { echo "$scenes not found" >&2; exit 2; }
small=0
for a in "$@"; do
  case $a in
    --small) small=1 ;;
    *) echo "usage: $0 [--small]" >&2; exit 2 ;;
  esac
done
if [ $small = 1 ]; then
  level=${LEVEL:-8}; res=${RES:-"256x192 320x240"}; repeat=${REPEAT:-1}
else
  level=${LEVEL:-14}; res=${RES:-"1024x768 1920x1080"}; repeat=${REPEAT:-3}
fi
octrees=${OCTREES:-target/bench}
start=$(date +%s)
cargo build --release --quiet --example gpu_bench
mkdir -p "$octrees"
./target/release/esvo devices
declare -A mesh=([sibenik]=sibenik/sibenik.obj [conference]=conference/conference.obj)
args=(--repeat "$repeat")
for r in $res; do args+=(--res "$r"); done
[ -n "${DEVICE:-}" ] && args+=(--device "$DEVICE")
rows=""
for name in ${SCENES:-sibenik conference}; do
  oct=$octrees/$name-$level.esvo
  if [ ! -f "$oct" ]; then
    echo "building $oct" >&2
    ./target/release/esvo build "$scenes/${mesh[$name]}" -o "$oct" --levels "$level" >&2
  fi
  rows+=$(./target/release/examples/gpu_bench "$oct" fixtures/cameras/$name-{0,1,2,3,4}.json "${args[@]}")$'\n'
done
python3 - "$rows" "$(( $(date +%s) - start ))" <<'PY'
import json, os, sys
rows = [json.loads(l) for l in sys.argv[1].splitlines() if l.strip()]
print()
print("| scene | level | resolution | backend | beam | kernel Mrays/s | wall Mrays/s | rays on device | device |")
print("|---|---|---|---|---|---|---|---|---|")
for r in rows:
    scene, level = os.path.basename(r["file"]).rsplit(".", 1)[0].rsplit("-", 1)
    k = r["kernel_mrays_per_s"]
    print(f"| {scene.upper()} | {level} | {r['width']}x{r['height']} | {r['backend']} | "
          f"{'on' if r['beam'] else 'off'} | {'n/a' if k is None else f'{k:.1f}'} | "
          f"{r['wall_mrays_per_s']:.1f} | {'yes' if r['device_rays'] else 'no'} | {r['device']} |")
print(f"\n{len(rows)} rows in {sys.argv[2]} s (builds included)")
PY
