#!/usr/bin/env bash
# The tests, with their own setup: formatting, clippy with warnings as errors, then every
# unit, integration and end-to-end test of the workspace.
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup.sh
cargo fmt --all -- --check
cargo clippy --locked --workspace --all-targets -- -D warnings
cargo test --locked --workspace
