#!/usr/bin/env bash
# Build benchmark: seconds, peak RSS, bytes and bytes per voxel for SIBENIK and CONFERENCE by
# level, cubes and contours, printed as a markdown table (the paper's tables 2 and 3).
# Usage: scripts/build-bench.sh [LEVELS...]   (default: 8 9 10 11)
set -euo pipefail
cd "$(dirname "$0")/.."
scenes=../shared/scenes
[ -d "$scenes" ] || { echo "$scenes not found" >&2; exit 2; }
cargo build --release --quiet
levels=${*:-8 9 10 11}
out=$(mktemp -d)
echo "| scene | level | variant | seconds | peak RSS MB | voxels | MB in memory | bytes/voxel |"
echo "|---|---|---|---|---|---|---|---|"
for scene in sibenik/sibenik.obj conference/conference.obj; do
  for level in $levels; do
    for variant in contours no-contours; do
      json=$(./target/release/esvo build "$scenes/$scene" -o "$out/x.esvo" --levels "$level" --"$variant" --json 2>/dev/null)
      python3 - "$scene" "$level" "$variant" "$json" <<'PY'
import json, sys
scene, level, variant, j = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
name = scene.split('/')[0].upper()
v = "contours" if variant == "contours" else "cubes"
print(f"| {name} | {level} | {v} | {j['seconds']:.1f} | {j['peak_rss_bytes']/2**20:.0f} | {j['voxels']} | {j['bytes']/1e6:.1f} | {j['bytes_per_voxel']:.2f} |")
PY
    done
  done
done
rm -rf "$out"
