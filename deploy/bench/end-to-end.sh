#!/usr/bin/env bash
# End-to-end throughput: env steps/s of SAC (replay ratio 1) and PPO on hopper-v5 with 1 and 2 actors,
# each in lockstep (the default: a run fixed by its seed) and with --async, measured in one run of this
# script on this machine (release binaries).
#   bash deploy/bench/end-to-end.sh [--baseline REV] [SAC_STEPS] [PPO_STEPS]
# With --baseline, revision REV is built too (a git worktree under target/, its own target directory) and
# measured in the same run. Ends with one JSON line per (algo, actors): lockstep's env steps/s over
# --async's, and over the baseline's.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$root"
baseline=""
rev=""
if [ "${1:-}" = "--baseline" ]; then
  baseline=$2
  shift 2
fi
sac_steps=${1:-20000}
ppo_steps=${2:-262144}
cargo build --release --quiet --bins
bins=("$root/target/release")
if [ -n "$baseline" ]; then
  rev=$(git rev-parse --short "$baseline")
  tree="$root/target/baseline-$rev"
  if [ ! -d "$tree" ]; then
    git worktree add --detach "$tree" "$rev" >/dev/null
  fi
  ln -sfn "$root/.deps" "$tree/.deps"
  echo "building $rev in $tree (once)" >&2
  (cd "$tree" && cargo build --release --quiet --bins)
  bins+=("$tree/target/release")
fi
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
cpu=$(awk -F': ' '/model name/ {print $2; exit}' /proc/cpuinfo)
echo "on $cpu" >&2
printf '%-9s %-5s %7s %12s %14s %14s %8s\n' build algo actors env_steps "env steps/s" "updates/s" lost
for algo in sac ppo; do
  for n in 1 2; do
    if [ "$algo" = sac ]; then
      extra=(--env-steps "$sac_steps" --warmup 2000)
    else
      extra=(--env-steps "$ppo_steps" --envs-per-actor 8 --ppo-steps $((256 / n)))
    fi
    # Current build in lockstep, then with --async, then the baseline (its own default), back to back.
    runs=("${bins[0]}|current|" "${bins[0]}|async|--async")
    if [ -n "$baseline" ]; then
      runs+=("${bins[1]}|$rev|")
    fi
    rates=()
    for r in "${runs[@]}"; do
      IFS='|' read -r b label mode <<< "$r"
      dir="$out/$algo-$n-$label"
      # shellcheck disable=SC2086
      RUST_LOG=warn "$b/prc-learner" train --env hopper-v5 --algo "$algo" --actors "$n" $mode \
        --eval-every 100000000 --eval-episodes 1 --run-dir "$dir" "${extra[@]}" > /dev/null
      rates+=("$(python3 - "$dir/summary.json" "$algo" "$n" "$label" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"{sys.argv[4]:<9} {sys.argv[2]:<5} {sys.argv[3]:>7} {s['env_steps']:>12} {s['env_steps_per_second']:>14.0f} {s['updates_per_second']:>14.1f} {s['transitions_lost']:>8}", file=sys.stderr)
print(s['env_steps_per_second'])
PY
)")
    done
    python3 - "$algo" "$n" "$cpu" "$rev" "${rates[@]}" <<'PY'
import json, sys
algo, n, cpu, rev, *rates = sys.argv[1:]
lockstep, asynchronous = float(rates[0]), float(rates[1])
row = {'bench': 'end_to_end', 'algo': algo, 'actors': int(n), 'env_steps_per_s': lockstep,
       'async_env_steps_per_s': asynchronous, 'lockstep_over_async': lockstep / asynchronous, 'cpu': cpu}
if len(rates) > 2:
    row.update(baseline=rev, baseline_env_steps_per_s=float(rates[2]), ratio=lockstep / float(rates[2]))
print(json.dumps(row))
PY
  done
done
