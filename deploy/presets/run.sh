#!/usr/bin/env bash
# The paper's grid (HalfCheetah, Hopper, Walker2d × medium, medium-replay, medium-expert; Oracle IQL, PRC, BC,
# naive and KL two-step, IPL, RM+IQL; seeds 0, 1, 2) as one `prc-learner sweep` with a named preset, then its
# report. Builds once; a repeated call skips every finished job and resumes unfinished ones.
#
#   bash deploy/presets/run.sh PRESET [SWEEP FLAGS...]   e.g. bash deploy/presets/run.sh quick
#   bash deploy/presets/run.sh --list                    the presets and their budgets
#
# `quick` fits the whole grid into under 2 hours on a 2-core machine; `paper` is the paper's budgets (1M env
# steps and gradient steps: days on such a machine, or `--slurm DIR` for a cluster, docs/sweep.md).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$root"
cargo build --release --quiet --bins
bin=target/release/prc-learner
if [ "${1:-}" = --list ] || [ $# -lt 1 ]; then
  "$bin" sweep --list-presets
  [ $# -ge 1 ] && exit 0 || exit 2
fi
preset=$1
shift
"$bin" sweep --preset "$preset" --out-dir "runs/sweep-$preset" "$@"
case " $* " in
  *" --slurm "* | *" --dry-run "*) ;;
  *) "$bin" report "runs/sweep-$preset" --out "runs/sweep-$preset/report" ;;
esac
