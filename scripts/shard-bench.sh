#!/usr/bin/env bash
# Sharded build benchmark (docs/DISTRIBUTED.md): per scene, one `esvo build` and, for each K, the
# plan, the K shards one after the other (each with all threads) and the merge; the file must be
# the same bytes. Prints a markdown table: CPU seconds of the single build and the sum of the
# steps' (plan + shards + merge, and shards alone), the largest shard's peak RSS against the
# single build's, bytes in the plan folder, and the per-slice figures that docs/DISTRIBUTED.md
# extrapolates from. The JSON of every step goes to $ESVO_BENCH_LOG (default: a temp file).
# Each line also goes to stderr with the time it finished, so a long run shows its progress; the
# single build runs again after the sharded runs of a scene (its CPU s before and after go to
# stderr: how much the machine's load moved; ESVO_BENCH_AGAIN=0 skips it). ESVO_BENCH_REF=DIR
# compares the single build with DIR/NAME-LEVEL.esvo; with ESVO_BENCH_SINGLE_LOG=LOG as well, the
# script builds no single file but takes the report from LOG (another run's ESVO_BENCH_LOG) and
# the file from DIR, so that several runs share one single build (ESVO_BENCH_KEEP=DIR makes the
# run that builds it keep the file there).
# Usage: scripts/shard-bench.sh LEVEL "K..." SCENE...   e.g. 14 "1 2 4 8" sibenik/sibenik.obj
set -euo pipefail
cd "$(dirname "$0")/.."
scenes=../shared/scenes
[ -d "$scenes" ] || { echo "$scenes not found" >&2; exit 2; }
[ $# -ge 3 ] || { echo "usage: $0 LEVEL \"K...\" SCENE..." >&2; exit 2; }
level=$1; ks=$2; shift 2
esvo=${ESVO:-./target/release/esvo}
[ -n "${ESVO:-}" ] || cargo build --release --quiet
out=$(mktemp -d)
log=${ESVO_BENCH_LOG:-$out/log.jsonl}
trap 'rm -rf "$out"' EXIT
echo "| scene | level | K | single CPU s | plan+shards+merge CPU s | shards CPU s | overhead | single peak RSS MB | largest shard RSS MB | merge RSS MB | plan dir MB | largest shard triangles | slices | same bytes |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
for scene in "$@"; do
  if [ -n "${ESVO_BENCH_SINGLE_LOG:-}" ]; then
    # Another run of this script builds the single file (its log ESVO_BENCH_SINGLE_LOG, its
    # file the same bytes as ESVO_BENCH_REF's): wait for its report and compare with that file,
    # so several K run side by side.
    until single=$(python3 -c 'import json,sys
for l in open(sys.argv[1]):
    r = json.loads(l)
    if r["scene"] == sys.argv[2] and r["step"] == "single":
        print(json.dumps(r["report"])); break
else: sys.exit(1)' "$ESVO_BENCH_SINGLE_LOG" "$scene" 2>/dev/null); do sleep 10; done
    cp "$ESVO_BENCH_REF/$(basename "$scene" .obj)-$level.esvo" "$out/single.esvo"
  else
    single=$("$esvo" build "$scenes/$scene" -o "$out/single.esvo" --levels "$level" --json 2>/dev/null)
    # ESVO_BENCH_KEEP=DIR: keep the single file as DIR/NAME-LEVEL.esvo (another run's REF).
    [ -z "${ESVO_BENCH_KEEP:-}" ] || cp "$out/single.esvo" "$ESVO_BENCH_KEEP/$(basename "$scene" .obj)-$level.esvo"
  fi
  echo "{\"scene\":\"$scene\",\"step\":\"single\",\"report\":$single}" >>"$log"
  # ESVO_BENCH_REF=DIR: compare the single build with DIR/NAME-LEVEL.esvo (another build's).
  ref=${ESVO_BENCH_REF:-}/$(basename "$scene" .obj)-$level.esvo
  if [ -n "${ESVO_BENCH_REF:-}" ] && [ -f "$ref" ]; then
    if cmp -s "$out/single.esvo" "$ref"; then echo "$scene: the single build equals $ref" >&2
    else echo "$scene: the single build DIFFERS from $ref" >&2; fi
  fi
  for k in $ks; do
    rm -rf "$out/plan"
    plan=$("$esvo" build "$scenes/$scene" --levels "$level" --plan "$out/plan" --shards "$k" --json 2>/dev/null)
    echo "{\"scene\":\"$scene\",\"step\":\"plan\",\"k\":$k,\"report\":$plan}" >>"$log"
    shards="["
    for ((i = 0; i < k; i++)); do
      s=$("$esvo" build --plan "$out/plan" --shard "$i/$k" --json 2>/dev/null)
      echo "{\"scene\":\"$scene\",\"step\":\"shard\",\"k\":$k,\"report\":$s}" >>"$log"
      shards+="$s"; [ $i -lt $((k - 1)) ] && shards+=","
    done
    shards+="]"
    dir_bytes=$(du -sb "$out/plan" | cut -f1)
    merge=$("$esvo" build --plan "$out/plan" --merge -o "$out/merged.esvo" --json 2>/dev/null)
    echo "{\"scene\":\"$scene\",\"step\":\"merge\",\"k\":$k,\"report\":$merge}" >>"$log"
    same=no; cmp -s "$out/single.esvo" "$out/merged.esvo" && same=yes
    python3 - "$scene" "$level" "$k" "$single" "$plan" "$shards" "$merge" "$dir_bytes" "$same" <<'PY'
import json, sys
scene, level, k = sys.argv[1].split('/')[0].upper(), sys.argv[2], sys.argv[3]
single, plan, shards, merge = (json.loads(a) for a in sys.argv[4:8])
dir_mb, same = int(sys.argv[8]) / 2**20, sys.argv[9]
mb = lambda b: b / 2**20
scpu = single["cpu_seconds"]
steps = plan["cpu_seconds"] + sum(s["cpu_seconds"] for s in shards) + merge["cpu_seconds"]
sh = sum(s["cpu_seconds"] for s in shards)
over = f"{100 * (steps / scpu - 1):+.1f}%" if scpu else "-"
slices = plan["top_slices"] + sum(s["slices"] for s in shards)
line = (f"| {scene} | {level} | {k} | {scpu:.1f} | {steps:.1f} | {sh:.1f} | {over} | {mb(single['peak_rss_bytes']):.0f} | {mb(max(s['peak_rss_bytes'] for s in shards)):.0f} | {mb(merge['peak_rss_bytes']):.0f} | {dir_mb:.1f} | {max(plan['shard_triangles'])} of {plan['triangles']} | {slices} | {same} |")
print(line, flush=True)
import time
print(time.strftime("%H:%M:%S"), line, file=sys.stderr, flush=True)
PY
  done
  # The single build again, after the sharded runs: how far the machine's load moved its CPU s
  # (ESVO_BENCH_AGAIN=0 skips it).
  [ "${ESVO_BENCH_AGAIN:-1}" = 1 ] || continue
  again=$("$esvo" build "$scenes/$scene" -o "$out/single.esvo" --levels "$level" --json 2>/dev/null)
  echo "{\"scene\":\"$scene\",\"step\":\"single-again\",\"report\":$again}" >>"$log"
  python3 -c 'import json,sys; a,b=(json.loads(x)["cpu_seconds"] for x in sys.argv[2:4]); print(f"{sys.argv[1]}: single build CPU s {a:.1f} before the sharded runs, {b:.1f} after", file=sys.stderr)' "$scene" "$single" "$again"
done
