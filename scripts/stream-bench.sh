#!/usr/bin/env bash
# Streaming benchmark: a walk-through (the five cameras of fixtures/cameras/SCENE-*.json as
# keyframes, FRAMES frames) rendered from the slices under memory budgets of 32, 64, 128 and
# 256 MiB, against the same frames fully resident (a budget larger than everything). Prints per
# scene and budget: peak resident MiB, slices loaded / evicted, MB loaded (payloads placed),
# read MB/s (payload bytes read / the updating thread's wait for the reader threads, which
# read, check and merge the slices into their blocks while it places earlier ones; page
# cache), load MB/s (payload bytes placed / (that wait + placement time: copy into the arena,
# linking, eviction and compaction); the feedback frames are not counted), mean frame ms
# (update, feedback and render), FLIP mean against the fully resident frame (mean and worst
# over the walk).
# Usage: scripts/stream-bench.sh [LEVEL]  (default 14; env RES=WxH (512x384), FRAMES (300),
#        SCENES ("sibenik conference"), BUDGETS ("32 64 128 256"), BACKEND (cpu))
set -euo pipefail
cd "$(dirname "$0")/.."
scenes=../shared/scenes
[ -d "$scenes" ] || { echo "$scenes not found" >&2; exit 2; }
level=${1:-14}
res=${RES:-512x384}
frames=${FRAMES:-300}
backend=${BACKEND:-cpu}
cargo build --release --quiet
esvo=./target/release/esvo
declare -A mesh=([sibenik]=sibenik/sibenik.obj [conference]=conference/conference.obj [sponza]=sponza-dabrovic/sponza.obj)
echo "| scene | level | file MB | budget MiB | peak resident MiB | loaded | evicted | MB loaded | read MB/s | load MB/s | frame ms | FLIP mean | FLIP worst frame |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|"
for name in ${SCENES:-sibenik conference}; do
  oct=target/bench/$name-$level.esvo
  mkdir -p target/bench
  [ -f "$oct" ] || $esvo build "$scenes/${mesh[$name]}" -o "$oct" --levels "$level" 2>/dev/null
  walk=target/bench/walk-$name
  rm -rf "$walk"
  mkdir -p "$walk"
  python3 - "$name" "$frames" > "$walk/path.json" <<'PY'
import json, sys
name, frames = sys.argv[1], int(sys.argv[2])
keys = [json.load(open(f"fixtures/cameras/{name}-{i}.json")) for i in range(5)]
print(json.dumps({"keyframes": keys, "frames": frames}))
PY
  $esvo render "$oct" --path "$walk/path.json" -o "$walk/full/%04d.png" --res "$res" --memory-budget 6GiB --backend "$backend" --json > "$walk/full.json"
  for budget in ${BUDGETS:-32 64 128 256}; do
    $esvo render "$oct" --path "$walk/path.json" -o "$walk/b$budget/%04d.png" --res "$res" --memory-budget "${budget}MiB" --backend "$backend" --json > "$walk/b$budget.json"
    python3 - "$name" "$level" "$oct" "$walk" "$budget" "$frames" <<'PY'
import json, os, subprocess, sys
name, level, oct, walk, budget, frames = sys.argv[1:7]
d = json.load(open(f"{walk}/b{budget}.json"))
flips = []
for i in range(int(frames)):
    out = subprocess.run(["./target/release/esvo", "diff", f"{walk}/b{budget}/{i:04d}.png", f"{walk}/full/{i:04d}.png", "--json"], capture_output=True, text=True)
    flips.append(json.loads(out.stdout)["flip_mean"])
mb = d["loaded_bytes"] / 1e6
load = d["load_mb_per_s"]
print(f"| {name.upper()} | {level} | {os.path.getsize(oct)/1e6:.0f} | {budget} | {d['resident_bytes']/2**20:.1f} | {d['slices_loaded']} | {d['slices_evicted']} | {mb:.0f} | {d['io_mb_per_s']:.0f} | {load:.0f} | {1e3*d['seconds']/d['frames']:.0f} | {sum(flips)/len(flips):.4f} | {max(flips):.4f} |")
PY
  done
done
