#!/usr/bin/env bash
# Everything dpvl needs on a fresh machine, idempotent:
#  - rustfmt and clippy (the machine image ships cargo and rustc through rustup);
#  - .venv with the pinned torch of requirements.txt, whose libtorch the network links
#    (about 90 s and 5 GB the first time), and the link .venv/torch that .cargo/config.toml
#    points LIBTORCH at.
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
want=$(sed -n 's/^torch==//p' requirements.txt)
[ -x .venv/bin/python ] || python3 -m venv .venv
have=$(.venv/bin/python -c 'import torch; print(torch.__version__.split("+")[0])' 2>/dev/null || true)
if [ "$have" != "$want" ]; then
    echo "dpvl setup: installing torch==$want into .venv (once; about 90 s)" >&2
    .venv/bin/pip install -q -r requirements.txt
fi
torch_dir=$(.venv/bin/python -c 'import torch, os; print(os.path.dirname(torch.__file__))' 2>/dev/null)
ln -sfn "$torch_dir" .venv/torch
