#!/usr/bin/env bash
# Everything dpvl needs on a fresh machine, idempotent. For now: the Rust toolchain's
# rustfmt and clippy (the machine image ships cargo and rustc through rustup).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v cargo >/dev/null 2>&1; then
    echo "dpvl setup: cargo is not on PATH; install Rust (rustup) first" >&2
    exit 1
fi
if command -v rustup >/dev/null 2>&1; then
    for c in rustfmt clippy; do
        rustup component list --installed 2>/dev/null | grep -q "^$c" || rustup component add "$c"
    done
fi
