#!/usr/bin/env bash
# The Slurm trial: a tiny sweep (Hopper medium, BC, PRC and RM+IQL, two seeds, budgets of seconds)
# written as job arrays by `prc-learner sweep --slurm`, submitted with sbatch to the one-node cluster of
# deploy/slurm/start.sh from another directory than the sweep's (given as relative paths), waited for,
# and reported. Exits non-zero when a task failed or a result is missing.
#
#   bash deploy/slurm/trial.sh [PRC_LEARNER] [WORK_DIR]
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
bin=${1:-$root/target/release/prc-learner}
work=${2:-$(mktemp -d /tmp/prc-slurm-trial.XXXXXX)}
[ -x "$bin" ] || { echo "$bin: no prc-learner (cargo build --release --bins)" >&2; exit 2; }
# A cluster this trial starts, it stops again at the end.
if ! pgrep -x slurmctld > /dev/null; then
  trap 'bash "$root/deploy/slurm/start.sh" stop > /dev/null' EXIT
fi
bash "$root/deploy/slurm/start.sh" > /dev/null
export SLURM_CONF=${PRC_SLURM_DIR:-/tmp/prc-slurm}/slurm.conf
out=$work/sweep
# Relative paths from the work directory, submitted from another one: every task must still find the
# sweep (sweep.json stores absolute paths).
cd "$work"
"$bin" sweep --out-dir sweep --slurm slurm \
  --envs hopper-v5 --kinds medium --methods bc,prc,rm-iql --seeds 0,1 \
  --behaviour-steps 6000 --snapshot-every 2000 --transitions 3000 --pairs 200 \
  --reward-steps 200 --bc-steps 200 --rl-steps 6000 --offline-steps 200 --offline-eval-every 100 \
  --eval-episodes 1
started=$(date +%s)
(cd / && bash "$work/slurm/submit.sh")
# Wait until none of the trial's arrays is queued or running.
while squeue -h -n prc-behaviour,prc-dataset,prc-prefs,prc-step1,prc-method,prc-results | grep -q .; do
  if [ $(( $(date +%s) - started )) -gt 900 ]; then
    echo "the trial's jobs did not finish in 15 min" >&2
    squeue >&2
    exit 2
  fi
  sleep 2
done
echo "all arrays left the queue after $(( $(date +%s) - started )) s; task logs:"
ls "$work/slurm/logs"
missing=0
for seed in 0 1; do
  f=$out/hopper-v5/medium-data0/seed$seed/results.json
  [ -f "$f" ] || { echo "missing: $f" >&2; missing=1; }
done
if [ $missing = 1 ]; then
  tail -n 5 "$work"/slurm/logs/*.out >&2
  exit 2
fi
"$bin" report "$out" --out "$work/report" | sed -n '/| Hopper medium |/p;/dataset-seed runs/p'
