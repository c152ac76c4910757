#!/usr/bin/env bash
# End-to-end throughput: env steps/s of SAC (replay ratio 1) and PPO on hopper-v5 with 1 and 2 actors,
# measured in one run of this script on this machine (release binaries).
#   bash deploy/bench/end-to-end.sh [SAC_STEPS] [PPO_STEPS]
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$root"
sac_steps=${1:-20000}
ppo_steps=${2:-262144}
cargo build --release --quiet --bins
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
printf '%-5s %7s %12s %14s %14s %8s\n' algo actors env_steps "env steps/s" "updates/s" lost
for algo in sac ppo; do
  for n in 1 2; do
    if [ "$algo" = sac ]; then
      extra=(--env-steps "$sac_steps" --warmup 2000)
    else
      extra=(--env-steps "$ppo_steps" --envs-per-actor 8 --ppo-steps $((256 / n)))
    fi
    RUST_LOG=warn target/release/prc-learner train --env hopper-v5 --algo "$algo" --actors "$n" \
      --eval-every 100000000 --eval-episodes 1 --run-dir "$out/$algo-$n" "${extra[@]}" > /dev/null
    python3 - "$out/$algo-$n/summary.json" "$algo" "$n" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"{sys.argv[2]:<5} {sys.argv[3]:>7} {s['env_steps']:>12} {s['env_steps_per_second']:>14.0f} {s['updates_per_second']:>14.1f} {s['transitions_lost']:>8}")
PY
  done
done
