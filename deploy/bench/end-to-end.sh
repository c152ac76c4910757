#!/usr/bin/env bash
# End-to-end throughput: env steps/s of SAC (replay ratio 1) and PPO on hopper-v5 with 1 and 2 actors,
# measured in one run of this script on this machine (release binaries).
#   bash deploy/bench/end-to-end.sh [--baseline REV] [SAC_STEPS] [PPO_STEPS]
# With --baseline, revision REV is built too (a git worktree under target/, its own target directory) and
# measured in the same run; the table then shows both and their ratio. Ends with one JSON line per row.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$root"
baseline=""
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
    rates=()
    for b in "${bins[@]}"; do
      label=$([ "$b" = "${bins[0]}" ] && echo current || echo "$rev")
      dir="$out/$algo-$n-$label"
      RUST_LOG=warn "$b/prc-learner" train --env hopper-v5 --algo "$algo" --actors "$n" \
        --eval-every 100000000 --eval-episodes 1 --run-dir "$dir" "${extra[@]}" > /dev/null
      rates+=("$(python3 - "$dir/summary.json" "$algo" "$n" "$label" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"{sys.argv[4]:<9} {sys.argv[2]:<5} {sys.argv[3]:>7} {s['env_steps']:>12} {s['env_steps_per_second']:>14.0f} {s['updates_per_second']:>14.1f} {s['transitions_lost']:>8}", file=sys.stderr)
print(s['env_steps_per_second'])
PY
)")
    done
    if [ -n "$baseline" ]; then
      python3 -c "import json,sys; c,b=map(float,sys.argv[1:3]); print(json.dumps({'bench':'end_to_end','algo':sys.argv[3],'actors':int(sys.argv[4]),'env_steps_per_s':c,'baseline_env_steps_per_s':b,'ratio':c/b,'baseline':sys.argv[5],'cpu':sys.argv[6]}))" "${rates[0]}" "${rates[1]}" "$algo" "$n" "$rev" "$cpu"
    else
      python3 -c "import json,sys; print(json.dumps({'bench':'end_to_end','algo':sys.argv[2],'actors':int(sys.argv[3]),'env_steps_per_s':float(sys.argv[1]),'cpu':sys.argv[4]}))" "${rates[0]}" "$algo" "$n" "$cpu"
    fi
  done
done
