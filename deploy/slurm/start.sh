#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, for trying `prc-learner sweep --slurm` for real: munge,
# slurmctld and slurmd on localhost, every CPU one slot. Needs root and Debian's slurm-wlm and munge
# (installed here when missing). State and logs live in $PRC_SLURM_DIR (default /tmp/prc-slurm); the
# config is $PRC_SLURM_DIR/slurm.conf, so nothing in /etc/slurm changes.
#
#   bash deploy/slurm/start.sh          # start (or check) the cluster; prints the SLURM_CONF to export
#   bash deploy/slurm/start.sh stop     # stop its daemons
set -euo pipefail
dir=${PRC_SLURM_DIR:-/tmp/prc-slurm}
if [ "$(id -u)" != 0 ]; then
  echo "deploy/slurm/start.sh: needs root (it starts munged, slurmctld and slurmd)" >&2
  exit 2
fi
if [ "${1:-}" = stop ]; then
  for p in slurmd slurmctld; do
    [ -f "$dir/$p.pid" ] && kill "$(cat "$dir/$p.pid")" 2>/dev/null || true
  done
  pkill -x munged 2>/dev/null || true
  echo "stopped"
  exit 0
fi
if ! command -v slurmctld > /dev/null || ! command -v munged > /dev/null; then
  echo "installing slurm-wlm and munge (apt)" >&2
  apt-get update -qq > "$dir.apt.log" 2>&1 || true
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends slurm-wlm munge >> "$dir.apt.log" 2>&1 \
    || { echo "apt-get install slurm-wlm munge failed; see $dir.apt.log" >&2; exit 2; }
fi
mkdir -p "$dir/spool/ctld" "$dir/spool/d" "$dir/log"
host=$(hostname -s)
cpus=$(nproc)
mem=$(awk '/MemTotal/ {print int($2 / 1024 * 0.9)}' /proc/meminfo)
cat > "$dir/slurm.conf" <<CONF
ClusterName=prc
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
StateSaveLocation=$dir/spool/ctld
SlurmdSpoolDir=$dir/spool/d
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
export SLURM_CONF=$dir/slurm.conf
if ! pgrep -x munged > /dev/null; then
  [ -s /etc/munge/munge.key ] || mungekey --create > /dev/null 2>&1 || /usr/sbin/create-munge-key -f > /dev/null
  mkdir -p /run/munge
  chown -R munge:munge /etc/munge /run/munge /var/lib/munge /var/log/munge 2>/dev/null || true
  if id munge > /dev/null 2>&1; then
    su -s /bin/sh munge -c "munged" || munged --force
  else
    munged --force
  fi
fi
pgrep -x slurmctld > /dev/null || slurmctld -f "$SLURM_CONF"
pgrep -x slurmd > /dev/null || slurmd -f "$SLURM_CONF"
for _ in $(seq 1 30); do
  if sinfo -h -o '%t' 2> /dev/null | grep -qE '^(idle|mix|alloc)'; then
    sinfo
    echo "cluster up; before sbatch: export SLURM_CONF=$SLURM_CONF"
    exit 0
  fi
  sleep 1
done
echo "Slurm did not come up in 30 s; logs in $dir/log" >&2
sinfo >&2 || true
exit 2
