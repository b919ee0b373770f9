#!/usr/bin/env bash
# The Python environment of the comparison benchmarks (OpenCV's EPnP): .venv with the pinned
# packages of bench/requirements.txt. Not needed to build, run or test dpvl.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/pip install -q -r bench/requirements.txt
