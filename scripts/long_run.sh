#!/usr/bin/env bash
# The driller from random weights over one 12,000-step cosine (docs/EXPERIMENTS.md, "The
# driller from random weights over one 12,000-step cosine"): its data, the run, and a watcher
# beside it that keeps and scores a snapshot every 2,000 steps and, at the end, exports the
# run, scores it as the shipped files are and scores it as an ensemble with the shipped
# driller. Kept in the repo because a run's folder and scripts do not outlive their machine:
# on a new one, `start` makes everything again from the seeds.
#
#   scripts/long_run.sh start ROOT    make the data if missing, then start or resume the run
#   scripts/long_run.sh stop ROOT     stop the watcher, SIGTERM the run (it saves its step)
#   scripts/long_run.sh status ROOT   the checkpoint's step and what is running
#   scripts/long_run.sh save ROOT     export the run's weights (fp16) and step into the repo's
#                                     runs/drill_long/, for a commit: the resume point
#
# A machine may not come back, and a checkpoint with its optimiser state (150 MB) is too large
# to commit each session, so `save` keeps the weights alone (26 MB). On a machine without the
# run's folder, or with a run older than that point (a machine that came back: its run is
# moved aside), `start` goes on from that resume point: a warm start from its weights at the
# learning rate the run had reached, along a new cosine over the steps left (Adam's moments
# start afresh, after a 100-step warm-up): close to the run's own tail, not the same run.
# `save` refuses within a warm-up, whose logged rate is not the cosine's.
#
# ROOT (for example ~/.cache/dpvl-runs/s41) gets data/ (the sets), dpvl (a copy of the binary,
# so that builds in the repo do not change the run's code), and drill_long/ (the run, its
# snapshots/ and their scores, snapscore/, and at the end score/ and score_ensemble/). Both
# processes run under nohup and nice; a session's end kills them (SIGKILL), so `stop` before
# it ends loses no steps, and `start` again goes on from the checkpoint.
# Environment: DPVL (the binary to copy, default target/release/dpvl), SHARED.
set -euo pipefail
[ $# -eq 2 ] || { sed -n 2,28p "$0"; exit 2; }
CMD=$1
mkdir -p "$2"
ROOT=$(cd "$2" && pwd) # absolute: the processes are found by it
REPO=$(cd "$(dirname "$0")/.." && pwd)
RUN=$ROOT/drill_long
STEPS=12000 SNAP_EVERY=2000
SAVED=$REPO/runs/drill_long
# A run started from the resume point counts its own steps from 0: OFFSET is the step of the
# whole cosine it started at, LR the rate there (written by `start` into $RUN/offset).
OFFSET=0 LR=1e-3
[ -f "$RUN/offset" ] && read -r OFFSET LR < "$RUN/offset"

# The step stored in a checkpoint's metadata (a uint8 tensor holding JSON), without reading
# its 150 MB of tensors.
step_of() {
    python3 - "$1" <<'EOF'
import json, struct, sys
with open(sys.argv[1], "rb") as f:
    n = struct.unpack("<Q", f.read(8))[0]
    header = json.loads(f.read(n))
    for name, t in header.items():
        if name != "__metadata__" and t.get("dtype") == "U8":
            a, b = t["data_offsets"]
            f.seek(8 + n + a)
            print(json.loads(f.read(b - a))["step"])
            break
EOF
}

running() { pgrep -f "$1" > /dev/null; }
# The watcher of this ROOT and no other (ROOT .../s4 is a prefix of .../s41).
WATCHER="long_run.sh _watch $ROOT\$"

train() {
    local schedule=(--lr 1e-3 --warmup-steps 200 --max-steps $STEPS --seed 10)
    [ "$OFFSET" -gt 0 ] && schedule=(--init "$SAVED/resume.safetensors" --lr "$LR" \
        --warmup-steps 100 --cosine-steps $((STEPS - OFFSET)) --max-steps $((STEPS - OFFSET)) \
        --seed $((10 + OFFSET)))
    cd "$ROOT/data"
    # Always --resume: without a checkpoint it starts afresh (setting aside the log of a run
    # killed before its first checkpoint, which a plain start refuses).
    exec nice "$ROOT/dpvl" train --data drill_train_upright drill_train_proc_upright \
        drill_train_occ_upright drill_train_occ_proc_upright --object 8 --out "$RUN" \
        --size zoom128 --batch 16 --background-crops 0.1 --checkpoint-every 200 \
        --val drill_held_upright --val-count 50 "${schedule[@]}" --resume
}

# `cp` and `mv`: a copy killed part way leaves a .part, never a torn file at the name that
# says "done".
copy() { cp "$1" "$2.part" && mv "$2.part" "$2"; }
# A one-line file written whole or not at all.
write_line() { echo "$2" > "$1.part" && mv "$1.part" "$1"; }

# One set, scored as scripts/score_models.sh scores the shipped files.
score() { # weights, out, sets, then eval flags
    local w=$1 out=$2 sets=$3
    shift 3
    # Scored, or failed once (its logs say why, in $out.failed.logs; remove $out.failed to
    # try again, from the start).
    [ -f "$out/summary.txt" ] || [ -f "$out.failed" ] && return 0
    mkdir -p "$(dirname "$out")"
    # --resume: a scoring killed part way (a session's end) goes on from its eval journals.
    if SETS=$sets DRILLER=$w DPVL=$ROOT/dpvl nice "$REPO/scripts/score_models.sh" \
        "$ROOT/data" "$out.part" "$@" --resume; then
        rm -rf "$out" && mv "$out.part" "$out"
    else
        # Moved out of the way: a retry (after a fix: a new binary, a set made again) would
        # meet journals its eval refuses as made with other settings.
        rm -rf "$out.failed.logs" && mv "$out.part" "$out.failed.logs"
        echo "long_run.sh: scoring $w into $out failed (logs in $out.failed.logs)" >&2
        touch "$out.failed"
    fi
}

watch() {
    local ck step due s snap
    mkdir -p "$RUN/snapshots"
    while true; do
        ck=$RUN/checkpoint.safetensors step=$OFFSET
        [ -f "$ck" ] && step=$(($(step_of "$ck" 2> /dev/null || echo 0) + OFFSET))
        due=$((step / SNAP_EVERY * SNAP_EVERY))
        # A run warm-started at OFFSET has no snapshot of the steps before it.
        if [ "$due" -gt "$OFFSET" ] && [ "$step" -lt $STEPS ] \
            && ! compgen -G "$RUN/snapshots/from$due-*" > /dev/null; then
            # cp reads one inode: the trainer's rename of a new checkpoint does not tear it.
            cp "$ck" "$RUN/snapshots/tmp.safetensors"
            s=$(($(step_of "$RUN/snapshots/tmp.safetensors") + OFFSET))
            mv "$RUN/snapshots/tmp.safetensors" "$RUN/snapshots/from$due-step$s.safetensors"
        fi
        # Every snapshot, so that one whose scoring was stopped is scored again (score skips
        # those with a summary).
        for snap in "$RUN"/snapshots/from*-step*.safetensors; do
            [ -f "$snap" ] || continue
            s=${snap##*-step}
            score "$snap" "$RUN/snapscore/step${s%.safetensors}" drill_held
        done
        if [ "$step" -ge $STEPS ] && ! running "$ROOT/dpvl train"; then
            [ -f "$RUN/driller_fp16.safetensors" ] || { "$ROOT/dpvl" export --checkpoint "$ck" \
                --out "$RUN/driller_fp16.part.safetensors" --overwrite \
                && mv "$RUN/driller_fp16.part.safetensors" "$RUN/driller_fp16.safetensors"; }
            [ -f "$RUN/shipped_driller.safetensors" ] \
                || copy "$REPO/models/driller.safetensors" "$RUN/shipped_driller.safetensors"
            score "$RUN/driller_fp16.safetensors" "$RUN/score" \
                "drill_held drill_proc drill_val drill_val_proc drill_lmo"
            score "$RUN/shipped_driller.safetensors" "$RUN/score_ensemble" \
                "drill_held drill_proc drill_lmo" --ensemble "$RUN/driller_fp16.safetensors"
            echo "long_run.sh: done: $RUN/score/summary.txt, $RUN/score_ensemble/summary.txt"
            exit 0
        fi
        sleep 60
    done
}

case $CMD in
start)
    running "$ROOT/dpvl train" && { echo "long_run.sh: the run is already running" >&2; exit 1; }
    mkdir -p "$ROOT/data" "$RUN"
    [ -x "$ROOT/dpvl" ] || copy "${DPVL:-$REPO/target/release/dpvl}" "$ROOT/dpvl"
    DPVL=$ROOT/dpvl "$REPO/scripts/make_data.sh" driller "$ROOT/data" upright \
        train train_proc train_occ train_occ_proc held
    here=$OFFSET
    [ -f "$RUN/checkpoint.safetensors" ] \
        && here=$(($(step_of "$RUN/checkpoint.safetensors") + OFFSET))
    saved=-1
    [ -f "$SAVED/resume.txt" ] && read -r saved _ < "$SAVED/resume.txt"
    if [ "$saved" -gt "$here" ]; then
        # A machine that came back with an older run than the repo's: the repo's goes on.
        if [ -f "$RUN/log.csv" ] || [ -f "$RUN/checkpoint.safetensors" ]; then
            n=0
            while [ -e "$RUN.older.$n" ]; do n=$((n + 1)); done
            mv "$RUN" "$RUN.older.$n"
            mkdir -p "$RUN"
            echo "long_run.sh: this machine's run (step $here) is older than the resume point;" \
                "kept as $RUN.older.$n"
        fi
        read -r OFFSET LR < "$SAVED/resume.txt"
        write_line "$RUN/offset" "$OFFSET $LR"
        echo "long_run.sh: going on from the resume point at step $OFFSET (rate $LR)"
    elif [ -f "$RUN/checkpoint.safetensors" ]; then
        echo "long_run.sh: resuming from step $here"
    fi
    if [ "$OFFSET" -ge $STEPS ]; then
        # The whole cosine was run: its weights are the resume point; the watcher scores them.
        [ -f "$RUN/driller_fp16.safetensors" ] \
            || copy "$SAVED/resume.safetensors" "$RUN/driller_fp16.safetensors"
    else
        nohup "$0" _train "$ROOT" >> "$RUN/train.out" 2>&1 < /dev/null &
    fi
    if ! running "$WATCHER"; then
        nohup "$0" _watch "$ROOT" >> "$RUN/watch.out" 2>&1 < /dev/null &
    fi
    echo "long_run.sh: started; logs in $RUN/train.out and $RUN/watch.out"
    ;;
stop)
    pkill -f "$WATCHER" || true
    # A snapshot being scored: the next `start` goes on with it (eval --resume).
    pkill -f "score_models.sh $ROOT/data" || true
    pkill -f "$ROOT/dpvl (eval|export)" || true
    pkill -TERM -f "$ROOT/dpvl train" || true
    pkill -CONT -f "$ROOT/dpvl train" || true # a run paused (SIGSTOP) for a measurement
    while running "$ROOT/dpvl train"; do sleep 1; done
    if [ -f "$RUN/checkpoint.safetensors" ]; then
        echo "long_run.sh: stopped at step $(($(step_of "$RUN/checkpoint.safetensors") + OFFSET))"
    fi
    ;;
status)
    [ -f "$RUN/checkpoint.safetensors" ] \
        && echo "checkpoint: step $(($(step_of "$RUN/checkpoint.safetensors") + OFFSET))"
    running "$ROOT/dpvl train" && echo "training: running" || echo "training: not running"
    running "$WATCHER" && echo "watcher: running" || echo "watcher: not running"
    ;;
save)
    [ -f "$RUN/checkpoint.safetensors" ] || { echo "long_run.sh: no checkpoint in $RUN" >&2; exit 1; }
    # Step and weights from one copy: the trainer, if running, renames a new checkpoint in
    # every 200 steps, which would pair one step's number with the next one's weights.
    ck=$RUN/save.safetensors
    trap 'rm -f "$ck" "$ck.part"' EXIT
    copy "$RUN/checkpoint.safetensors" "$ck"
    local_step=$(step_of "$ck")
    # Within the warm-up the logged rate is a fraction of the cosine's: not one to go on at.
    warmup=200
    [ "$OFFSET" -gt 0 ] && warmup=100
    [ "$local_step" -ge "$warmup" ] || {
        echo "long_run.sh: step $local_step is within the run's $warmup-step warm-up;" \
            "nothing saved" >&2
        exit 1
    }
    # The rate of the last step run (log.csv: step, epoch, lr, ...; steps from 0, and the
    # checkpoint's step is the next to run): one cosine step from the next one's.
    lr=$(awk -F, -v s="$local_step" '$1 == s - 1 { l = $3 } END { print l }' "$RUN/log.csv")
    [ -n "$lr" ] || { echo "long_run.sh: no rate for step $local_step in log.csv" >&2; exit 1; }
    mkdir -p "$SAVED"
    # Both renamed in at the end, one after the other: a kill before them leaves the last
    # resume point whole.
    "$ROOT/dpvl" export --checkpoint "$ck" --out "$SAVED/.resume.part.safetensors" --overwrite
    echo "$((local_step + OFFSET)) $lr" > "$SAVED/.resume.txt.part"
    mv "$SAVED/.resume.part.safetensors" "$SAVED/resume.safetensors"
    mv "$SAVED/.resume.txt.part" "$SAVED/resume.txt"
    echo "long_run.sh: saved step $((local_step + OFFSET)) (rate $lr) in $SAVED: commit it"
    ;;
_train) train ;;
_watch) watch ;;
*) sed -n 2,28p "$0"; exit 2 ;;
esac
