#!/usr/bin/env bash
# The paper's nine datasets (three envs × medium, medium-replay, medium-expert) at full size, each as one
# `prc-learner pipeline` call: generate the dataset (SAC behaviour policies in the D4RL-compatible env),
# preferences, step 1, BC, PRC (SAC, r = 0.2, 1M env steps), naive and KL two-step, RM+IQL, IPL and
# Oracle IQL (1M gradient steps each), with the results table at the end.
# Stages are reused when a call is repeated; the three kinds of one env share one behaviour run and
# every seed shares the dataset (data seed 0), as in the paper's protocol.
#
#   bash deploy/presets/run.sh PRESET [SEED]      e.g. bash deploy/presets/run.sh hopper-medium 0
#   bash deploy/presets/run.sh --list
#
# Budgets (the paper's, docs/methods.md): behaviour SAC 1M env steps (snapshots every 10k, scored on 10 episodes with
# sampled actions), 1M transitions per dataset part, 20k reward-model steps, 100k clone steps.
# On a 2-core machine one preset takes several hours; the behaviour run is the longest part.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
presets="hopper-medium hopper-medium-replay hopper-medium-expert
halfcheetah-medium halfcheetah-medium-replay halfcheetah-medium-expert
walker2d-medium walker2d-medium-replay walker2d-medium-expert"
if [ "${1:-}" = --list ] || [ $# -lt 1 ]; then
  echo "$presets"
  [ $# -ge 1 ] && exit 0 || exit 2
fi
preset=$1
seed=${2:-0}
case " $(echo $presets) " in *" $preset "*) ;; *) echo "unknown preset '$preset'; one of: $(echo $presets)" >&2; exit 2 ;; esac
env=${preset%%-*}
kind=${preset#*-}
# D4RL medium levels (docs/methods.md): the first snapshot whose sampled-action return reaches it is "medium".
case $env in
  hopper) target=1400 ;;
  halfcheetah) target=4700 ;;
  walker2d) target=2900 ;;
esac
cd "$root"
cargo build --release --quiet --bins
exec target/release/prc-learner pipeline \
  --env "$env-d4rl" --kind "$kind" --seed "$seed" \
  --behaviour-steps 1000000 --snapshot-every 10000 --target-return "$target" \
  --transitions 1000000 --reward-steps 20000 --bc-steps 100000 \
  --rl-steps 1000000 --radius 0.2 --offline-steps 1000000 --eval-episodes 10 \
  --out-dir "runs/$env-d4rl"
