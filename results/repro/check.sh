#!/usr/bin/env bash
# Runs the small pipeline whose outputs results/repro/hashes.json records (a behaviour run, its dataset,
# preferences, step 1, PRC, naive, KL and the three offline methods, about a minute with release
# binaries) into DIR, then compares every output with the recorded hashes: exit 0 when all match, 1
# naming the files that differ (the first one first).
#   bash results/repro/check.sh DIR            check this build against the recorded hashes
#   bash results/repro/check.sh DIR --record   write the hashes instead (a new revision's fixture)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
if [ $# -lt 1 ]; then
  echo "usage: bash results/repro/check.sh DIR [--record]" >&2
  exit 2
fi
out=$1
cd "$root"
cargo build --release --quiet --bins
learner="$root/target/release/prc-learner"
"$learner" pipeline --env hopper-v5 --kind medium --out-dir "$out" \
  --behaviour-steps 6000 --snapshot-every 5000 --target-return -1000 --transitions 6000 \
  --pairs 2000 --reward-steps 300 --bc-steps 500 --rl-steps 6000 --offline-steps 200 \
  --eval-episodes 2
if [ "${2:-}" = "--record" ]; then
  "$learner" repro record "$out" --out "$root/results/repro/hashes.json" --force
else
  "$learner" repro check "$out" "$root/results/repro/hashes.json"
fi
