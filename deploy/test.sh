#!/usr/bin/env bash
# The whole test suite on a fresh machine: installs the native libraries (idempotent), checks formatting
# and lints, then runs every unit, integration and cross-process test of the workspace.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash deploy/setup.sh
# rustfmt and clippy are rustup components a minimal toolchain may lack.
if command -v rustup > /dev/null; then
  rustup component add rustfmt clippy > /dev/null 2>&1 || true
fi
cargo fmt --all --check
cargo clippy --workspace --all-targets --locked --quiet -- -D warnings
cargo test --workspace --locked "$@"
