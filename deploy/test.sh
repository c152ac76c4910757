#!/usr/bin/env bash
# The whole test suite on a fresh machine: installs the native libraries (idempotent), checks formatting
# and lints, then runs every unit, integration and cross-process test of the workspace.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash deploy/setup.sh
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
  cargo clippy --workspace --all-targets --locked --quiet -- -D warnings
else
  echo "warning: clippy is not installed; lints not checked" >&2
fi
cargo test --workspace --locked "$@"
