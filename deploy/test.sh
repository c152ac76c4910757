#!/usr/bin/env bash
# The whole test suite on a fresh machine: installs the native libraries (idempotent), then runs every
# unit, integration and cross-process test of the workspace.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash deploy/setup.sh
cargo test --workspace --locked "$@"
