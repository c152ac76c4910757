#!/usr/bin/env bash
# The whole test suite on a fresh machine: installs the native libraries (idempotent), checks formatting
# and lints, then runs every unit, integration and cross-process test of the workspace.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
# --reference: the tests compare the native learners with their libtorch references; --python: the
# tests of the Python side (the policy loader in Gymnasium, TensorBoard reading a run's events); --ffmpeg:
# the MP4 videos' test; --browser: the labelling page's test in headless Chromium.
bash deploy/setup.sh --reference --ffmpeg --browser --python
# rustfmt and clippy are rustup components a minimal toolchain may lack; where they cannot be added
# (no rustup, or its server out of reach) the check is skipped with a warning rather than failing the tests.
if command -v rustup > /dev/null; then
  rustup component add rustfmt clippy > /dev/null 2>&1 || true
fi
if cargo fmt --version > /dev/null 2>&1; then
  cargo fmt --all --check
else
  echo "warning: rustfmt is not installed; formatting not checked" >&2
fi
if cargo clippy --version > /dev/null 2>&1; then
  # Both builds: the programs' (no libtorch) and the tests' (the references).
  cargo clippy --workspace --all-targets --locked --quiet -- -D warnings
  cargo clippy --workspace --all-targets --locked --quiet --features prc-learner/reference -- -D warnings
else
  echo "warning: clippy is not installed; lints not checked" >&2
fi
# --no-fail-fast: a failing test crate does not hide the rest of the suite; cargo still exits non-zero.
# MKL_CBWR (CPU-independent libtorch arithmetic) comes from .cargo/config.toml.
# prc-learner/reference: the libtorch references and their equivalence tests; the cross-process tests
# build the programs as shipped, without it.
cargo test --workspace --locked --no-fail-fast --features prc-learner/reference "$@"
# The Slurm trial (a tiny sweep submitted with sbatch to a one-node cluster on this machine): it needs root
# to start the daemons and Debian's slurm-wlm and munge (deploy/slurm/start.sh installs them). Where the
# cluster cannot start (no root, no apt, daemons refused by a container) the trial is skipped with a
# warning; once the cluster is up, a failed trial fails the tests. PRC_SKIP_SLURM=1 skips it.
slurm_was_up=0
pgrep -x slurmctld > /dev/null 2>&1 && slurm_was_up=1
if [ "${PRC_SKIP_SLURM:-0}" = 1 ]; then
  echo "warning: PRC_SKIP_SLURM=1; the Slurm trial was not run" >&2
elif [ "$(id -u)" != 0 ]; then
  echo "warning: not root; the Slurm trial was not run (deploy/slurm/start.sh needs root)" >&2
elif ! log=$(bash deploy/slurm/start.sh 2>&1); then
  echo "warning: a one-node Slurm cluster could not start here; the Slurm trial was not run:" >&2
  echo "$log" | tail -n 5 >&2
  [ $slurm_was_up = 1 ] || bash deploy/slurm/start.sh stop > /dev/null 2>&1 || true
else
  # A cluster started for the trial is stopped after it, pass or fail.
  [ $slurm_was_up = 1 ] || trap 'bash deploy/slurm/start.sh stop > /dev/null' EXIT
  cargo build --locked --quiet --bins -p prc-learner -p prc-actor
  bash deploy/slurm/trial.sh "$root/target/debug/prc-learner"
fi
