#!/usr/bin/env bash
# The Slurm test (tests/distributed.rs): start a local Slurm, run scripts/slurm-build.sh with
# K = 4 (the output goes to DIR/slurm.esvo), then again with shard 2 made to fail (by a wrapper
# of esvo that exits non-zero for it): the script must exit non-zero and the merge not run
# (DIR/failed.esvo absent). Prints "failing run: exit N". Usage: run.sh ESVO MESH DIR LEVELS
set -uo pipefail
esvo=$1 mesh=$2 dir=$3 levels=$4
root=$(cd "$(dirname "$0")/../.." && pwd)
export PATH=$PATH:/usr/sbin:/sbin
# shellcheck source=local-slurm.sh
source "$root/tests/slurm/local-slurm.sh"
start_local_slurm || exit 1
trap stop_local_slurm EXIT
"$root/scripts/slurm-build.sh" "$mesh" "$dir/slurm.esvo" --levels "$levels" --shards 4 \
  --esvo "$esvo" --wait || { echo "the Slurm build failed" >&2; exit 1; }
cat >"$dir/failing-esvo" <<WRAP
#!/bin/sh
case " \$* " in *" --shard 2/4 "*) echo "shard 2 made to fail" >&2; exit 3;; esac
exec "$esvo" "\$@"
WRAP
chmod +x "$dir/failing-esvo"
"$root/scripts/slurm-build.sh" "$mesh" "$dir/failed.esvo" --levels "$levels" --shards 4 \
  --esvo "$dir/failing-esvo" --plan-dir "$dir/failed.plan" --wait
echo "failing run: exit $?"
exit 0
