# A single-node Slurm cluster in the background for tests (no system services, nothing under
# /etc): munged, slurmctld and slurmd with their config, key, state and logs in one temporary
# folder; clients find it through SLURM_CONF. Needs root and the Debian packages slurmctld, slurmd,
# slurm-client and munge (.ci/run installs them). Source it, then start_local_slurm ...
# stop_local_slurm; wait_slurm_jobs ID... waits and fails unless every job COMPLETED.
# Needs root, /usr/sbin on PATH, the packages above. Exports SLURM_CONF and LOCAL_SLURM_DIR.
start_local_slurm() {
  local d n p=${LOCAL_SLURM_PORT:-6817}; d=$(mktemp -d /tmp/localslurm.XXXXXX) || return 1
  chmod 755 "$d"; mkdir -m 711 "$d/munge"; mkdir "$d/state" "$d/spool"; n=$(hostname -s)
  export SLURM_CONF="$d/slurm.conf" LOCAL_SLURM_DIR="$d"
  mungekey -c -k "$d/munge/key" || return 1
  munged -F --force --key-file="$d/munge/key" --socket="$d/munge/sock" --pid-file="$d/munge/pid" \
    --seed-file="$d/munge/seed" >"$d/munged.log" 2>&1 & echo $! >"$d/munged.pid"
  printf '%s\n' >"$SLURM_CONF" ClusterName=ci "SlurmctldHost=$n(127.0.0.1)" SlurmUser=root SlurmdUser=root \
    AuthType=auth/munge CredType=cred/munge "AuthInfo=socket=$d/munge/sock" "SlurmdSpoolDir=$d/spool" \
    "StateSaveLocation=$d/state" "SlurmctldPort=$p" "SlurmdPort=$((p+1))" "SlurmctldPidFile=$d/ctld.pidf" \
    "SlurmdPidFile=$d/d.pidf" "SlurmctldLogFile=$d/slurmctld.log" "SlurmdLogFile=$d/slurmd.log" \
    ProctrackType=proctrack/linuxproc TaskPlugin=task/none JobAcctGatherType=jobacct_gather/none \
    AccountingStorageType=accounting_storage/none SelectType=select/cons_tres SelectTypeParameters=CR_Core \
    MpiDefault=none MailProg=/bin/true ReturnToService=2 MinJobAge=600 \
    DependencyParameters=kill_invalid_depend SchedulerParameters=sched_interval=1 \
    "$(slurmd -C | head -1) NodeAddr=127.0.0.1 State=UNKNOWN" \
    "PartitionName=ci Nodes=ALL Default=YES MaxTime=INFINITE State=UP"
  slurmctld -D >/dev/null 2>&1 & echo $! >"$d/slurmctld.pid"
  slurmd -D -N "$n" >/dev/null 2>&1 & echo $! >"$d/slurmd.pid"
  local t=$((SECONDS+60))  # fail fast if a daemon died; sinfo alone can block ~9 s per call
  while [ $SECONDS -lt $t ] && kill -0 "$(cat "$d/slurmctld.pid")" && kill -0 "$(cat "$d/slurmd.pid")"; do
    timeout 5 sinfo -h -N -o %t 2>/dev/null | grep -qx idle && return 0; sleep 0.5; done
  echo "local slurm not up:" >&2; tail -n 5 "$d"/*.log >&2; stop_local_slurm; return 1
}
stop_local_slurm() {  # waits for lingering slurmstepd (kills nothing by name), then our 3 daemons by PID
  local d=${LOCAL_SLURM_DIR:?} p
  for _ in $(seq 50); do ps -eo comm= | grep -qx slurmstepd || break; sleep 0.2; done
  for p in slurmd slurmctld munged; do kill "$(cat "$d/$p.pid")" 2>/dev/null || true; done
  for p in slurmd slurmctld munged; do for _ in $(seq 50); do kill -0 "$(cat "$d/$p.pid")" 2>/dev/null || break; sleep 0.2; done
    kill -9 "$(cat "$d/$p.pid")" 2>/dev/null || true; done  # slurmd can ignore TERM while it retries registering
  rm -rf "$d"; unset SLURM_CONF LOCAL_SLURM_DIR
}
wait_slurm_jobs() {  # wait until the ids leave the queue; fail unless every job/array task COMPLETED
  local j; while [ -n "$(squeue -h -j "$(IFS=,; echo "$*")" -o %i 2>/dev/null)" ]; do sleep 0.2; done
  for j in "$@"; do scontrol -o show job "$j" | grep -vq JobState=COMPLETED && { echo "job $j failed" >&2; return 1; }; done; return 0
}
