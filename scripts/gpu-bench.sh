#!/usr/bin/env bash
# GPU benchmark: Mrays/s per scene and variant (cubes / contours, beam off / on) for the CPU
# packet back end and the Vulkan back end, at 1024x768 over the five cameras of
# fixtures/cameras, LOD 1 px. Vulkan Mrays/s come from kernel time (timestamp queries); the
# wall column adds ray upload and hit read-back.
# Usage: scripts/gpu-bench.sh [LEVEL]   (default 12; env RES=WxH, DEVICE=N|NAME, SCENES="sibenik conference sponza")
# Octrees are built once into target/bench/ and reused. Prints the device first.
set -euo pipefail
cd "$(dirname "$0")/.."
scenes=../shared/scenes
[ -d "$scenes" ] || { echo "$scenes not found" >&2; exit 2; }
level=${1:-12}
res=${RES:-1024x768}
device=${DEVICE:+--device $DEVICE}
cargo build --release --quiet
mkdir -p target/bench
./target/release/esvo devices
declare -A mesh=([sibenik]=sibenik/sibenik.obj [conference]=conference/conference.obj [sponza]=sponza-dabrovic/sponza.obj)
echo
echo "| scene | level | variant | backend | beam | Mrays/s | wall Mrays/s | iterations | device |"
echo "|---|---|---|---|---|---|---|---|---|"
for name in ${SCENES:-sibenik conference sponza}; do
  for variant in cubes contours; do
    oct=target/bench/$name-$level.esvo
    flag=--contours
    if [ $variant = cubes ]; then oct=target/bench/$name-$level-cubes.esvo; flag=--no-contours; fi
    [ -f "$oct" ] || ./target/release/esvo build "$scenes/${mesh[$name]}" -o "$oct" --levels "$level" $flag 2>/dev/null
    for backend in cpu vulkan; do
      for beam in no-beam beam; do
        rows=""
        for cam in 0 1 2 3 4; do
          extra=""
          [ $backend = vulkan ] && extra="$device"
          rows+=$(./target/release/esvo render "$oct" -o target/bench/gpu-frame.png --res "$res" --camera fixtures/cameras/$name-$cam.json --backend $backend --$beam --json $extra)$'\n'
        done
        python3 - "$name" "$level" "$variant" "$backend" "$beam" "$rows" <<'PY'
import json, sys
name, level, variant, backend, beam, rows = sys.argv[1:7]
rs = [json.loads(l) for l in rows.splitlines() if l.strip()]
m = lambda k: sum(r.get(k) or 0 for r in rs) / len(rs)
wall = m("wall_mrays_per_s") if backend == "vulkan" else m("mrays_per_s")
dev = rs[0].get("device") or "CPU, %d threads" % rs[0].get("threads", 0)
print(f"| {name.upper()} | {level} | {variant} | {backend} | {'on' if beam == 'beam' else 'off'} | {m('mrays_per_s'):.1f} | {wall:.1f} | {m('iterations'):.1f} | {dev} |")
PY
      done
    done
  done
done
