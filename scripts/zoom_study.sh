#!/usr/bin/env bash
# The zoom-in study (docs/EXPERIMENTS.md, "The zoom-in study"): which recipe leaves the
# "point at the middle" plateau soonest on this CPU. Every arm trains on the same data from
# random weights, one after the other (never side by side: the timings need an idle machine),
# first for the same wall-clock budget, scored every CHUNK minutes, then for the same number of
# samples. Resumable: rerun the same command and finished pieces are skipped.
#
#   scripts/zoom_study.sh OBJ TRAIN_DIR HELD_DIR [ARM ...]
#
# OBJ is the object id (1: ape, 8: driller); TRAIN_DIR and HELD_DIR are `dpvl synth` datasets
# (the commands that make them are in docs/EXPERIMENTS.md). Without ARM names every arm runs.
# Environment: STUDY (the runs' root, default ~/.cache/dpvl-runs/study), DPVL (the binary,
# default target/release/dpvl), MINUTES (the wall-clock budget, default 45), CHUNK (minutes
# between scores, default 15), SAMPLES (the samples budget, default: the fewest any arm reached
# in MINUTES), NICE (default 19).
set -euo pipefail
[ $# -ge 3 ] || { sed -n 2,16p "$0"; exit 2; }
OBJ=$1 TRAIN=$2 HELD=$3
shift 3
STUDY=${STUDY:-$HOME/.cache/dpvl-runs/study}
DPVL=${DPVL:-$(cd "$(dirname "$0")/.." && pwd)/target/release/dpvl}
MINUTES=${MINUTES:-45}
CHUNK=${CHUNK:-15}
NICE=${NICE:-19}
OUT=$STUDY/obj$OBJ
mkdir -p "$OUT"

# name | training flags. Every arm: lambda 1e-3 unless said, 10% negative windows, a 200-step
# warm-up, seed 0, precision auto (bf16 here) unless said. The learning rate scales with the
# batch (1e-3 at 16).
ARMS="
native128|--size 128x128 --batch 8 --lr 5e-4
zoom128|--size zoom128 --batch 8 --lr 5e-4
zoom96|--size zoom96 --batch 16 --lr 1e-3
zoom64|--size zoom64 --batch 16 --lr 1e-3
zoom96_fp32|--size zoom96 --batch 16 --lr 1e-3 --precision fp32
zoom96_b8|--size zoom96 --batch 8 --lr 5e-4
zoom96_b32|--size zoom96 --batch 32 --lr 2e-3
zoom96_lambda0|--size zoom96 --batch 16 --lr 1e-3 --lambda 0
"
COMMON="--object $OBJ --background-crops 0.1 --warmup-steps 200 --seed 0 --checkpoint-every 200 --val $HELD --val-count 50"

WANT=("$@")
wanted() {
    [ ${#WANT[@]} -eq 0 ] && return 0
    for w in "${WANT[@]}"; do [ "$w" = "$1" ] && return 0; done
    return 1
}

score() { # checkpoint, eval folder
    [ -f "$2/report.json" ] && return 0
    nice -n "$NICE" "$DPVL" eval --checkpoint "$1" --dataset "$HELD" --out "$2" > "$2.log" 2>&1
}

# The wall-clock budget, in CHUNK-minute pieces, each piece's checkpoint scored.
while IFS='|' read -r name flags; do
    [ -n "$name" ] || continue
    wanted "$name" || continue
    run=$OUT/$name
    mkdir -p "$run"
    sed -n 's/.*--batch \([0-9]*\).*/\1/p' <<< "$flags" > "$run/batch"
    for ((m = CHUNK; m <= MINUTES; m += CHUNK)); do
        ck=$run/ck_${m}min.safetensors
        if [ ! -f "$ck" ]; then
            echo "$(date -u +%H:%M) $name: minutes $((m - CHUNK))-$m"
            # shellcheck disable=SC2086
            nice -n "$NICE" "$DPVL" train --data "$TRAIN" --out "$run/train" $COMMON $flags \
                --minutes "$CHUNK" --resume >> "$run/train.log" 2>&1
            cp "$run/train/checkpoint.safetensors" "$ck.part" && mv "$ck.part" "$ck"
        fi
        score "$ck" "$run/eval_${m}min"
    done
done <<< "$ARMS"

# The samples budget: every arm again from scratch, up to the same number of samples.
if [ -z "${SAMPLES:-}" ]; then
    SAMPLES=$(python3 - "$OUT" <<'EOF'
import csv, os, sys
least = None
for arm in sorted(os.listdir(sys.argv[1])):
    log = os.path.join(sys.argv[1], arm, "train", "log.csv")
    if not os.path.isfile(log):
        continue
    rows = list(csv.DictReader(open(log)))
    if rows:
        batch = int(open(os.path.join(sys.argv[1], arm, "batch")).read())
        n = (int(rows[-1]["step"]) + 1) * batch
        least = n if least is None else min(least, n)
print(least or 0)
EOF
)
fi
[ "$SAMPLES" -gt 0 ] || { echo "no arm has trained yet: no samples budget"; exit 0; }
echo "samples budget: $SAMPLES"
while IFS='|' read -r name flags; do
    [ -n "$name" ] || continue
    wanted "$name" || continue
    batch=$(sed -n 's/.*--batch \([0-9]*\).*/\1/p' <<< "$flags")
    run=$OUT/$name/samples_$SAMPLES
    mkdir -p "$run"
    ck=$run/checkpoint.safetensors
    if [ ! -f "$ck" ]; then
        echo "$(date -u +%H:%M) $name: $SAMPLES samples"
        # shellcheck disable=SC2086
        nice -n "$NICE" "$DPVL" train --data "$TRAIN" --out "$run/train" $COMMON $flags \
            --max-steps $(((SAMPLES + batch - 1) / batch)) --resume >> "$run/train.log" 2>&1
        cp "$run/train/checkpoint.safetensors" "$ck.part" && mv "$ck.part" "$ck"
    fi
    score "$ck" "$run/eval"
done <<< "$ARMS"
echo "done: python3 scripts/zoom_study_report.py $OUT"
