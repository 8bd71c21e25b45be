#!/usr/bin/env bash
# A sharded esvo build as Slurm jobs (docs/DISTRIBUTED.md): the plan job, a job array of K shard
# tasks that starts once the plan succeeded (afterok), and the merge job once every shard did.
# The plan folder must be on a file system that every node sees.
#
# Usage: scripts/slurm-build.sh MESH OUT --levels N --shards K [options] [sbatch options...] [-- esvo build flags...]
#   --plan-dir DIR   the plan folder (default: OUT.plan); job logs go to DIR/logs
#   --esvo BIN       the esvo binary the jobs run (default: esvo on PATH, else ./target/release/esvo)
#   --wait           wait for the jobs; exit 1 unless every one COMPLETED (a merge cancelled
#                    because a shard failed counts as failed; `sbatch --wait` would report it
#                    as a success)
#   --poll SECONDS   how often --wait asks squeue (default 1)
#   any other option (e.g. --partition=batch --time=2:00:00 --mem=8G) goes to every sbatch call;
#   flags after `--` go to the plan step (e.g. --no-contours --attributes raw --threads 8).
# Prints the job ids ("plan JOB", "shards JOB (array 0-K-1)", "merge JOB"), then with --wait each
# job's final state.
set -euo pipefail

usage() { sed -n '5,17p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2; }
[ $# -ge 2 ] || usage
mesh=$1 out=$2; shift 2
levels="" shards="" dir="" esvo="" wait=0 poll=1
sbatch_opts=() build_opts=()
while [ $# -gt 0 ]; do
  case $1 in
    --levels) levels=${2:?--levels needs a value}; shift 2 ;;
    --levels=*) levels=${1#*=}; shift ;;
    --shards) shards=${2:?--shards needs a value}; shift 2 ;;
    --shards=*) shards=${1#*=}; shift ;;
    --plan-dir) dir=${2:?--plan-dir needs a value}; shift 2 ;;
    --esvo) esvo=${2:?--esvo needs a value}; shift 2 ;;
    --wait) wait=1; shift ;;
    --poll) poll=${2:?--poll needs a value}; shift 2 ;;
    -h|--help) usage ;;
    --) shift; build_opts=("$@"); break ;;
    *) sbatch_opts+=("$1"); shift ;;
  esac
done
[[ $levels =~ ^[0-9]+$ ]] || { echo "slurm-build.sh: --levels N is required" >&2; exit 2; }
[[ $shards =~ ^[0-9]+$ ]] && [ "$shards" -ge 1 ] || { echo "slurm-build.sh: --shards K (K >= 1) is required" >&2; exit 2; }
[ -f "$mesh" ] || { echo "slurm-build.sh: $mesh: no such mesh" >&2; exit 2; }
if [ -z "$esvo" ]; then
  esvo=$(command -v esvo || true)
  [ -n "$esvo" ] || esvo=$(cd "$(dirname "$0")/.." && pwd)/target/release/esvo
fi
[ -x "$esvo" ] || { echo "slurm-build.sh: $esvo is not an executable esvo (use --esvo)" >&2; exit 2; }
command -v sbatch >/dev/null || { echo "slurm-build.sh: sbatch not found" >&2; exit 2; }
# Jobs may start in another folder: absolute paths everywhere.
abs() { case $1 in /*) printf '%s' "$1" ;; *) printf '%s/%s' "$PWD" "$1" ;; esac; }
mesh=$(abs "$mesh") out=$(abs "$out") esvo=$(abs "$esvo")
dir=$(abs "${dir:-$out.plan}")
mkdir -p "$dir/logs"
q() { printf '%q ' "$@"; }

plan=$(sbatch --parsable -J esvo-plan -o "$dir/logs/plan-%j.out" "${sbatch_opts[@]}" \
  --wrap "$(q "$esvo" build "$mesh" --levels "$levels" --plan "$dir" --shards "$shards" "${build_opts[@]}")")
plan=${plan%%;*}
array=$(sbatch --parsable -J esvo-shard --array="0-$((shards - 1))" --dependency="afterok:$plan" \
  -o "$dir/logs/shard-%A_%a.out" "${sbatch_opts[@]}" \
  --wrap "$(q "$esvo" build --plan "$dir") --shard \"\$SLURM_ARRAY_TASK_ID/$shards\"")
array=${array%%;*}
merge=$(sbatch --parsable -J esvo-merge --dependency="afterok:$array" -o "$dir/logs/merge-%j.out" \
  "${sbatch_opts[@]}" --wrap "$(q "$esvo" build --plan "$dir" --merge -o "$out")")
merge=${merge%%;*}
echo "plan $plan"
echo "shards $array (array 0-$((shards - 1)))"
echo "merge $merge"
[ "$wait" = 1 ] || exit 0

# Wait until no job is in the queue. A job whose dependency can never be met (a failed shard,
# on a cluster without DependencyParameters=kill_invalid_depend) would wait for ever: cancel it.
while :; do
  left=$(squeue -h -j "$plan,$array,$merge" -o '%i %T %r' 2>/dev/null || true)
  [ -n "$left" ] || break
  if grep -q DependencyNeverSatisfied <<<"$left"; then
    grep DependencyNeverSatisfied <<<"$left" | while read -r id _; do scancel "$id" || true; done
  fi
  sleep "$poll"
done

# Every job, and every array task, must have COMPLETED.
states() {
  local s
  s=$(scontrol -o show job "$1" 2>/dev/null | grep -o 'JobId=[0-9]* \|ArrayTaskId=[0-9]*\|JobState=[A-Z_]*' | paste -sd' ' || true)
  if [ -z "$s" ] && command -v sacct >/dev/null; then
    # Records gone from the controller (MinJobAge): ask the accounting database.
    s=$(sacct -n -X -P -j "$1" -o JobID,State 2>/dev/null | sed 's/|/ JobState=/' || true)
  fi
  printf '%s' "$s"
}
failed=0
for job in "$plan" "$array" "$merge"; do
  list=$(states "$job" | grep -o 'JobState=[A-Z_]*' | sed 's/JobState=//' || true)
  if [ -z "$list" ]; then
    echo "job $job: state unknown (no record in scontrol or sacct)" >&2; failed=1; continue
  fi
  echo "job $job: $(sort <<<"$list" | uniq -c | awk '{printf "%s%s %s", sep, $1, $2; sep=", "}')"
  grep -qvx COMPLETED <<<"$list" && failed=1
done
if [ "$failed" = 1 ]; then
  echo "slurm-build.sh: a job failed; logs in $dir/logs" >&2
  exit 1
fi
echo "wrote $out"
