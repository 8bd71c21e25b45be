#!/usr/bin/env bash
# Render benchmark (paper tables 4 and 6): Mrays/s and per-ray counters at 1024x768, averaged
# over the five cameras of fixtures/cameras, for each backend with the beam off and on.
# Usage: scripts/render-bench.sh LEVEL [BACKENDS...]   (default: cpu-scalar cpu triangles)
# `triangles` renders the original mesh with the obvhs baseline (no beam; one row).
# Octrees are built once into target/bench/ (with contours) and reused.
# Mrays/cpu-s divides by the CPU time of all threads (steadier than wall time on a shared
# machine); the other rates by wall time.
set -euo pipefail
cd "$(dirname "$0")/.."
scenes=../shared/scenes
[ -d "$scenes" ] || { echo "$scenes not found" >&2; exit 2; }
level=${1:?level}
shift
backends=${*:-cpu-scalar cpu triangles}
cargo build --release --quiet
mkdir -p target/bench
res=${RES:-1024x768}
echo "| scene | level | backend | beam | Mrays/s | Mrays/s/core | Mrays/cpu-s | iterations | intersect | push | stores | advance | pop | SIMD eff. |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
for pair in sibenik:sibenik/sibenik.obj conference:conference/conference.obj sponza:sponza-dabrovic/sponza.obj; do
  name=${pair%%:*}
  oct=target/bench/$name-$level.esvo
  [ -f "$oct" ] || ./target/release/esvo build "$scenes/${pair#*:}" -o "$oct" --levels "$level" 2>/dev/null
  for backend in $backends; do
    beams="no-beam beam"
    [ "$backend" = triangles ] && beams=no-beam
    for beam in $beams; do
      rows=""
      for cam in 0 1 2 3 4; do
        if [ "$backend" = triangles ]; then
          rows+=$(./target/release/esvo render "$scenes/${pair#*:}" -o target/bench/frame.png --res "$res" --camera fixtures/cameras/$name-$cam.json --json)$'\n'
        else
          rows+=$(./target/release/esvo render "$oct" -o target/bench/frame.png --res "$res" --camera fixtures/cameras/$name-$cam.json --backend "$backend" --"$beam" --json)$'\n'
        fi
      done
      python3 - "$name" "$level" "$backend" "$beam" "$rows" <<'PY'
import json, sys
name, level, backend, beam, rows = sys.argv[1:6]
rs = [json.loads(l) for l in rows.splitlines() if l.strip()]
m = lambda k: sum(r[k] or 0 for r in rs) / len(rs)
eff = [r["simd_efficiency"] for r in rs if r["simd_efficiency"] is not None]
e = f"{sum(eff)/len(eff):.2f}" if eff else "-"
b = "-" if backend == "triangles" else ('on' if beam == 'beam' else 'off')
print(f"| {name.upper()} | {level} | {backend} | {b} | {m('mrays_per_s'):.2f} | {m('mrays_per_s_per_core'):.2f} | {m('mrays_per_cpu_s'):.2f} | {m('iterations'):.1f} | {m('intersect'):.1f} | {m('push'):.1f} | {m('stores'):.1f} | {m('advance'):.1f} | {m('pop'):.1f} | {e} |")
PY
    done
  done
done
