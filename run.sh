#!/usr/bin/env bash
# The main job on the embedded default: builds dpvl (with its own setup) and runs `dpvl demo`.
# Extra arguments go to `dpvl demo`.
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup.sh
cargo build --release --locked -p dpvl
exec target/release/dpvl demo "$@"
