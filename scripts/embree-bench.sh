#!/usr/bin/env bash
# esvo's CPU ray caster side by side with Intel Embree 3, the fastest CPU triangle ray caster:
# the same cameras, primary rays, the same thread count, frames alternating camera by camera
# (Embree, then esvo) so that a changing machine load falls on both.
#
# Usage: scripts/embree-bench.sh [--res WxH] [--level N] [--rounds R] [--repeat N] [SCENE...]
#   SCENE: sibenik, conference, sponza (default: all three); cameras fixtures/cameras/SCENE-{0..4}.json
#   esvo: the level-N octree (default 14) with contours, DXT attributes, LOD 1 px, built once into
#   $OCTREES (default target/bench) with `esvo build`; traced by examples/render_speed (loaded
#   once, each variant N times per camera, the median counts): the SIMD packets with and without
#   the beam, the scalar reference with the beam, and the mesh through obvhs (CWBVH).
#   Embree: ../shared/tools/embree-baseline (16-wide coherent packets, median of 5 frames); it
#   is compiled for 1024x768, other sizes from a patched copy under $TMPDIR (a height that is
#   not a multiple of 16 is rounded up for Embree only, and the table says so).
# Needs: apt-get install -y libembree-dev g++.  THREADS (default 2) threads for both.
# Prints a markdown table: per camera the Mrays/s (wall) of each, esvo's Mrays per CPU second,
# the ratios, esvo's iterations per ray and SIMD efficiency, and both hit fractions.
set -euo pipefail
cd "$(dirname "$0")/.."
res=1024x768 level=14 rounds=1 repeat=5 scenes=()
while [ $# -gt 0 ]; do
  case $1 in
    --res) res=$2; shift 2 ;;
    --level) level=$2; shift 2 ;;
    --rounds) rounds=$2; shift 2 ;;
    --repeat) repeat=$2; shift 2 ;;
    -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
    -*) echo "embree-bench: unknown option $1" >&2; exit 2 ;;
    *) scenes+=("$1"); shift ;;
  esac
done
[ ${#scenes[@]} -gt 0 ] || scenes=(sibenik conference sponza)
shared=../shared
embree_dir=$shared/tools/embree-baseline
[ -d "$shared/scenes" ] || { echo "embree-bench: $shared/scenes not found" >&2; exit 2; }
[ -x "$embree_dir/run.sh" ] || { echo "embree-bench: $embree_dir not found" >&2; exit 2; }
[ -f /usr/include/embree3/rtcore.h ] || { echo "embree-bench: Embree 3 missing (apt-get install -y libembree-dev g++)" >&2; exit 2; }
w=${res%x*} h=${res#*x}
threads=${THREADS:-2}
export RAYON_NUM_THREADS=$threads
octrees=${OCTREES:-target/bench}
mkdir -p "$octrees"
cargo build --release --quiet --bin esvo --example render_speed

# The Embree binary for this image size.
eh=$(( (h + 15) / 16 * 16 )) ew=$(( (w + 15) / 16 * 16 ))
if [ "$ew" = 1024 ] && [ "$eh" = 768 ]; then
  embree=$("$embree_dir/build.sh")
else
  dir=${TMPDIR:-/tmp}/embree-baseline-${ew}x${eh}
  mkdir -p "$dir"
  sed -e "s/WIDTH = 1024;/WIDTH = $ew;/" -e "s/HEIGHT = 768;/HEIGHT = $eh;/" "$embree_dir/trace.cpp" > "$dir/trace.cpp"
  grep -q "WIDTH = $ew;" "$dir/trace.cpp" && grep -q "HEIGHT = $eh;" "$dir/trace.cpp" \
    || { echo "embree-bench: could not set Embree's image size" >&2; exit 2; }
  [ -x "$dir/trace" ] && [ "$dir/trace" -nt "$dir/trace.cpp" ] \
    || g++ -std=c++17 -O3 -march=native -ffp-contract=off -o "$dir/trace" "$dir/trace.cpp" -lembree3 -ltbb -lpthread
  embree=$dir/trace
fi
embree_res=${ew}x${eh}

mesh_of() {
  case $1 in
    sibenik) echo "$shared/scenes/sibenik/sibenik.obj" ;;
    conference) echo "$shared/scenes/conference/conference.obj" ;;
    sponza) echo "$shared/scenes/sponza-dabrovic/sponza.obj" ;;
    *) echo "embree-bench: unknown scene $1 (sibenik, conference, sponza)" >&2; exit 2 ;;
  esac
}

rows=$(mktemp)
trap 'rm -f "$rows"' EXIT
for round in $(seq "$rounds"); do
  for scene in "${scenes[@]}"; do
    mesh=$(mesh_of "$scene")
    oct=$octrees/$scene-$level.esvo
    [ -f "$oct" ] || ./target/release/esvo build "$mesh" -o "$oct" --levels "$level" >&2
    for cam in 0 1 2 3 4; do
      camera=fixtures/cameras/$scene-$cam.json
      spec=$(python3 - "$camera" <<'PY'
import json, sys
c = json.load(open(sys.argv[1]))
v = lambda k: ",".join(repr(float(x)) for x in c[k])
print(f'{sys.argv[1]}:{v("eye")}:{v("look_at")}:{float(c.get("fov", 60))}')
PY
)
      out=$(mktemp -d)
      e=$("$embree" --threads "$threads" --mode packet16 "$scene" "$mesh" "$out" "$spec" 2>/dev/null | grep '^RESULT')
      rm -rf "$out"
      s=$(./target/release/examples/render_speed "$oct" "$camera" --res "$res" --repeat "$repeat" --mesh "$mesh" --json 2>/dev/null)
      printf '%s\t%s\t%s\t%s\n' "$round" "$scene" "$e" "$(echo "$s" | tr '\n' '\036')" >> "$rows"
    done
  done
done

python3 - "$rows" "$res" "$embree_res" "$level" "$threads" <<'PY'
import json, re, statistics, sys
rows, res, eres, level, threads = sys.argv[1:6]
per = {}
for line in open(rows):
    rnd, scene, e, s = line.rstrip("\n").split("\t")
    m = dict(re.findall(r"(\w+)=(\S+)", e))
    v = {j["variant"]: j for j in map(json.loads, filter(None, s.split("\x1e")))}
    cam = list(v.values())[0]["camera"]
    per.setdefault((scene, cam), []).append((m, v))
note = "" if eres == res else f" (Embree at {eres})"
print(f"Level {level}, {res}{note}, {threads} threads; Mrays/s = rays / median frame wall time.")
print()
print("| scene | camera | esvo packets+beam Mrays/s | Mrays/cpu-s | Embree Mrays/s | esvo ÷ Embree | packets no beam | obvhs | esvo ÷ obvhs | scalar+beam | esvo ÷ scalar | iterations | SIMD eff. | hits esvo / Embree |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
ratios = {}
for (scene, cam), runs in per.items():
    med = lambda f: statistics.median(f(m, v) for m, v in runs)
    rays = runs[0][1]["cpu beam"]["rays"]
    mr = lambda name: med(lambda m, v: v[name]["rays"] / v[name]["median_s"] / 1e6)
    esvo, nob, obvhs, scalar = mr("cpu beam"), mr("cpu no-beam"), mr("triangles"), mr("cpu-scalar beam")
    cpu = med(lambda m, v: v["cpu beam"]["rays"] / v["cpu beam"]["median_cpu_s"] / 1e6)
    emb = med(lambda m, v: float(m["median_mrays"]))
    b = runs[-1][1]["cpu beam"]
    ratios.setdefault(scene, []).append(esvo / emb)
    name = cam.split("/")[-1].removesuffix(".json")
    print(f"| {scene.upper()} | {name} | {esvo:.2f} | {cpu:.2f} | {emb:.2f} | **{esvo/emb:.2f}** | {nob:.2f} | {obvhs:.2f} | {esvo/obvhs:.2f} | {scalar:.2f} | {esvo/scalar:.2f} | {b['iterations']:.1f} | {b['simd_efficiency'] or 0:.2f} | {b['hit_fraction']:.4f} / {float(runs[-1][0]['hit_frac']):.4f} |")
print()
for scene, r in ratios.items():
    print(f"{scene.upper()}: esvo ÷ Embree {min(r):.2f}-{max(r):.2f} over {len(r)} cameras")
PY
