#!/usr/bin/env bash
# The zoom-in study (docs/EXPERIMENTS.md, "The zoom-in study"): which recipe leaves the
# "point at the middle" plateau soonest on this CPU. Every arm trains on the same data from
# random weights, one after the other (never side by side: the timings need an idle machine),
# for the same wall-clock budget, scored every CHUNK minutes. The same-samples budget costs no
# second run: the first arm (fp32, the slowest) sets it, and every later arm's run is
# snapshotted when it reaches that many samples (a run resumes exactly, so the snapshot is what
# a run stopped there would give); an arm slower than that goes on past its budget to reach it.
# Resumable: rerun the same command and finished pieces are skipped.
#
#   scripts/zoom_study.sh OBJ TRAIN_DIR HELD_DIR [ARM ...]
#
# OBJ is the object id (1: ape, 8: driller); TRAIN_DIR and HELD_DIR are `dpvl synth` datasets
# (the commands that make them are in docs/EXPERIMENTS.md). Without ARM names every arm runs.
# Environment: STUDY (the runs' root, default ~/.cache/dpvl-runs/study), DPVL (the binary,
# default target/release/dpvl), MINUTES (the wall-clock budget, default 45), CHUNK (minutes
# between scores, default 15), SAMPLES (the samples budget, default: what the first arm run
# reached in MINUTES), NICE (default 19), WALL_ONLY (1: stop at the wall-clock budget, without
# going on to the samples budget; a snapshot taken on the way is still scored).
set -euo pipefail
[ $# -ge 3 ] || { sed -n 2,19p "$0"; exit 2; }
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
# warm-up, seed 0, precision auto (bf16 on a CPU with AMX-BF16 or AVX512-BF16, fp32 on one
# without) unless said. The learning rate scales with the batch (1e-3 at 16). fp32 comes first:
# it is the slowest, and sets the samples budget. Most *_fp32 arms after the first are the
# same arms pinned to fp32, for a machine without native bf16, where they are compared with
# zoom96_fp32 at the same samples (bf16 is emulated there, and slower than fp32). The cosine
# arm is our own idea: the learning rate falls along a cosine to --lr-min over @BUDGET_STEPS@,
# the samples budget's steps at the arm's batch (1,460 for the ape's 23,360 at batch 16), so
# that the run is annealed at the budget instead of near its starting rate. Its lambda-0 twin is
# the paper's Fig. 4 claim (DPVL converges faster) at the recipe that leaves the plateau, and its
# zoom64 twin the smallest input at that recipe, its batch-32 twin (learning rate 2e-3) the
# batch arm at that recipe, and zoom96_cosine (precision auto) its bf16 arm, for a CPU with
# native bf16. zoom128_cosine_fp32 and native128_cosine_fp32 are the input-size arms at that
# recipe: the zoom-in crop at 128, and today's native-scale 128 window.
ARMS="
zoom96_fp32|--size zoom96 --batch 16 --lr 1e-3 --precision fp32
native128|--size 128x128 --batch 8 --lr 5e-4
zoom128|--size zoom128 --batch 8 --lr 5e-4
zoom96|--size zoom96 --batch 16 --lr 1e-3
zoom64|--size zoom64 --batch 16 --lr 1e-3
zoom96_b8|--size zoom96 --batch 8 --lr 5e-4
zoom96_b32|--size zoom96 --batch 32 --lr 2e-3
zoom96_lambda0|--size zoom96 --batch 16 --lr 1e-3 --lambda 0
zoom64_fp32|--size zoom64 --batch 16 --lr 1e-3 --precision fp32
zoom96_lambda0_fp32|--size zoom96 --batch 16 --lr 1e-3 --lambda 0 --precision fp32
zoom96_cosine_fp32|--size zoom96 --batch 16 --lr 1e-3 --precision fp32 --cosine-steps @BUDGET_STEPS@
zoom96_b8_fp32|--size zoom96 --batch 8 --lr 5e-4 --precision fp32
zoom96_b32_fp32|--size zoom96 --batch 32 --lr 2e-3 --precision fp32
zoom96_cosine_lambda0_fp32|--size zoom96 --batch 16 --lr 1e-3 --lambda 0 --precision fp32 --cosine-steps @BUDGET_STEPS@
zoom64_cosine_fp32|--size zoom64 --batch 16 --lr 1e-3 --precision fp32 --cosine-steps @BUDGET_STEPS@
zoom96_cosine_b32_fp32|--size zoom96 --batch 32 --lr 2e-3 --precision fp32 --cosine-steps @BUDGET_STEPS@
zoom96_cosine|--size zoom96 --batch 16 --lr 1e-3 --cosine-steps @BUDGET_STEPS@
zoom128_cosine_fp32|--size zoom128 --batch 16 --lr 1e-3 --precision fp32 --cosine-steps @BUDGET_STEPS@
native128_cosine_fp32|--size 128x128 --batch 16 --lr 1e-3 --precision fp32 --cosine-steps @BUDGET_STEPS@
"
COMMON=(--object "$OBJ" --background-crops 0.1 --warmup-steps 200 --seed 0 --checkpoint-every 200 --val "$HELD" --val-count 50)

WANT=("$@")
wanted() {
    [ ${#WANT[@]} -eq 0 ] && return 0
    for w in "${WANT[@]}"; do [ "$w" = "$1" ] && return 0; done
    return 1
}

score() { # checkpoint, eval folder
    [ -f "$2/report.json" ] && return 0
    # --resume: a score killed part-way goes on from its journal.
    nice -n "$NICE" "$DPVL" eval --checkpoint "$1" --dataset "$HELD" --out "$2" --resume > "$2.log" 2>&1
}

steps_done() { # run folder: the steps its log has
    local n
    n=$(tail -n 1 "$1/log.csv" 2>/dev/null | cut -d, -f1)
    [[ "$n" =~ ^[0-9]+$ ]] && echo $((n + 1)) || echo 0
}

train() { # arm folder, flags, then train's own stopping flags
    local run=$1 flags=$2
    shift 2
    # shellcheck disable=SC2086
    nice -n "$NICE" "$DPVL" train --data "$TRAIN" --out "$run/train" "${COMMON[@]}" $flags \
        --resume "$@" >> "$run/train.log" 2>&1
}

# The run as it stands, as the samples budget's checkpoint with its logs (for the report).
snapshot() { # arm folder
    local to=$1/samples_$SAMPLES
    mkdir -p "$to/train"
    cp "$1/train/log.csv" "$1/train/val_log.csv" "$to/train/" 2>/dev/null || true
    cp "$1/train/checkpoint.safetensors" "$to/checkpoint.safetensors.part"
    mv "$to/checkpoint.safetensors.part" "$to/checkpoint.safetensors"
}

SAMPLES=${SAMPLES:-$(cat "$OUT/samples_budget" 2>/dev/null || true)}
while IFS='|' read -r name flags; do
    [ -n "$name" ] || continue
    wanted "$name" || continue
    run=$OUT/$name
    mkdir -p "$run"
    batch=$(sed -n 's/.*--batch \([0-9]*\).*/\1/p' <<< "$flags")
    if [[ "$flags" == *@BUDGET_STEPS@* ]]; then
        [ -n "$SAMPLES" ] || { echo "$name needs the samples budget: run the first arm, or set SAMPLES" >&2; exit 2; }
        flags=${flags//@BUDGET_STEPS@/$(((SAMPLES + batch - 1) / batch))}
    fi
    echo "$batch" > "$run/batch"
    # The wall-clock budget, in CHUNK-minute pieces, each piece's checkpoint scored; stopping
    # on the way at the samples budget, when there is one, for its snapshot.
    for ((m = CHUNK; m <= MINUTES; m += CHUNK)); do
        ck=$run/ck_${m}min.safetensors
        if [ ! -f "$ck" ]; then
            # A piece killed part way (a session ending) is run again whole, from the last
            # piece's checkpoint, so that every piece is CHUNK minutes of training (resuming
            # cuts the logs back to the checkpoint's step).
            prev=$run/ck_$((m - CHUNK))min.safetensors
            if [ "$m" -eq "$CHUNK" ]; then
                rm -rf "$run/train"
            elif ! cmp -s "$prev" "$run/train/checkpoint.safetensors"; then
                cp "$prev" "$run/train/checkpoint.safetensors"
            fi
            echo "$(date -u +%H:%M) $name: minutes $((m - CHUNK))-$m"
            start=$(date +%s)
            if [ -n "$SAMPLES" ] && [ ! -f "$run/samples_$SAMPLES/checkpoint.safetensors" ]; then
                target=$(((SAMPLES + batch - 1) / batch))
                train "$run" "$flags" --minutes "$CHUNK" --max-steps "$target"
                if [ "$(steps_done "$run/train")" -ge "$target" ]; then
                    snapshot "$run"
                    left=$((CHUNK * 60 - ($(date +%s) - start)))
                    [ "$left" -lt 10 ] || train "$run" "$flags" --minutes "$(awk "BEGIN{print $left/60}")"
                fi
            else
                train "$run" "$flags" --minutes "$CHUNK"
            fi
            cp "$run/train/checkpoint.safetensors" "$ck.part" && mv "$ck.part" "$ck"
        fi
        score "$ck" "$run/eval_${m}min"
    done
    # The first arm to finish sets the samples budget.
    if [ -z "$SAMPLES" ]; then
        SAMPLES=$(($(steps_done "$run/train") * batch))
        echo "$SAMPLES" > "$OUT/samples_budget"
        echo "samples budget: $SAMPLES (from $name)"
    fi
    # An arm slower than the first goes on past its budget to the same samples.
    if [ "${WALL_ONLY:-0}" != 1 ] && [ ! -f "$run/samples_$SAMPLES/checkpoint.safetensors" ]; then
        target=$(((SAMPLES + batch - 1) / batch))
        if [ "$(steps_done "$run/train")" -lt "$target" ]; then
            echo "$(date -u +%H:%M) $name: on to $SAMPLES samples"
            train "$run" "$flags" --max-steps "$target"
        fi
        if [ "$(steps_done "$run/train")" -eq "$target" ]; then
            snapshot "$run"
        else
            echo "$name: already past $SAMPLES samples, so no snapshot of them (rerun the arm from scratch)"
        fi
    fi
    [ -f "$run/samples_$SAMPLES/checkpoint.safetensors" ] &&
        score "$run/samples_$SAMPLES/checkpoint.safetensors" "$run/samples_$SAMPLES/eval"
done <<< "$ARMS"
echo "done: python3 scripts/zoom_study_report.py $OUT"
