#!/usr/bin/env bash
# Copies what `prc-learner report` reads, and what a reader of a sweep wants to check, out of a sweep's
# directory: the plan (sweep.json), every results.json, every run's summary.json and eval.csv, step 1's
# pretrain.json and true-fit.json, BC's summary and the behaviour runs' snapshot scores. No checkpoints,
# models or datasets (those are large and rebuilt by the sweep). The copy keeps the layout, so
# `prc-learner report DST` rebuilds the report from it alone.
#
#   bash deploy/presets/export.sh runs/sweep-quick results/quick/runs
set -euo pipefail
src=${1:?usage: export.sh SWEEP_DIR DEST}
dst=${2:?usage: export.sh SWEEP_DIR DEST}
[ -f "$src/sweep.json" ] || { echo "$src: no sweep.json (not a sweep directory)" >&2; exit 2; }
dst=$(mkdir -p "$dst" && cd "$dst" && pwd)
cd "$src"
find . \( -name checkpoints -o -name models -o -name snapshots -o -name .jobs \) -prune -o -type f \
  \( -name sweep.json -o -name results.json -o -name summary.json -o -name eval.csv \
     -o -name true-fit.json -o -name snapshots.json \) -print \
  | while read -r f; do mkdir -p "$dst/$(dirname "$f")"; cp "$f" "$dst/$f"; done
# Step 1's report lives beside the models, which are not copied.
find . -path '*/models/pretrain.json' -o -path '*/models-true/true-fit.json' \
  | while read -r f; do mkdir -p "$dst/$(dirname "$f")"; cp "$f" "$dst/$f"; done
echo "copied $(find "$dst" -type f | wc -l) files into $dst"
