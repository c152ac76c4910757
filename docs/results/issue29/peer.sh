#!/usr/bin/env bash
# Issue 29 on a dataset made by a peer library (record_sb3.py): step 1 with the pipeline's budgets, then
# PRC with the main job's settings, without and with the critic pre-fit, for seeds 0 1 2. Resumable:
# a run whose summary.json exists is skipped.
#   bash peer.sh LEARNER DATASET.hdf5 ENV WORKDIR
set -euo pipefail
learner=$1 data=$2 env=$3 work=$4
mkdir -p "$work"
[ -f "$work/prefs.json" ] || "$learner" prefs build --dataset "$data" --out "$work/prefs.json" --pairs 50000 --seed 0
[ -f "$work/models/reward_model.safetensors" ] ||
  "$learner" pretrain --dataset "$data" --prefs "$work/prefs.json" --out-dir "$work/models" --env "$env" \
    --seed 0 --reward-steps 20000 --bc-steps 100000
prc=(train --method prc --env "$env" --clone "$work/models/clone.safetensors"
  --reward-model "$work/models/reward_model.safetensors" --radius 0.5 --start-at-clone true
  --env-steps 100000 --eval-every 5000 --eval-episodes 10)
for seed in 0 1 2; do
  for variant in base prefit; do
    out="$work/$variant-s$seed"
    [ -f "$out/summary.json" ] && continue
    rm -rf "$out"
    extra=()
    [ $variant = prefit ] && extra=(--critic-prefit-updates 20000 --critic-prefit-dataset "$data")
    "$learner" "${prc[@]}" --seed $seed --run-dir "$out" "${extra[@]}"
  done
done
