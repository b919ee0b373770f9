#!/usr/bin/env bash
# The synthetic datasets the shipped models and the zoom-in study were trained and scored on
# (models/README.md, docs/EXPERIMENTS.md), made again from their seeds: `dpvl synth` is
# deterministic for a seed, so a new machine gets the same images. Kept in the repo because the
# run folders (~/.cache/dpvl-runs) do not survive a machine.
#
#   scripts/make_data.sh ape|driller ROOT [upright|sphere] [SET ...]
#
# Sets, under ROOT (names as the docs give them; the driller's start with drill_, upright
# ones end in _upright):
#   train       4,000 cut-and-paste images on 5 of every 6 photos (by sorted name)
#   train_proc  2,000 on procedural backgrounds
#   held        100 held-out images on the other photos, with unseen occluders (cat, glue)
#   held_proc   100 held-out on procedural backgrounds, the same unseen occluders
#   val         150 more held-out on the held-out photos (for choosing on more than 100)
#   val_proc    150 more held-out on procedural backgrounds, the same unseen occluders
#   train_occ   2,000 occlusion-heavy training images on the training photos (synth --occlusion
#               0.8; the training occluders plus eggbox and holepuncher)
#   train_occ_proc  1,000 of them on procedural backgrounds
#   train_more  4,000 more training images like train's, at a seed of their own (more distinct
#               images instead of more epochs of the same ones)
#   train_occ_more  2,000 more like train_occ's, at a seed of their own
# Without SET names the first four are made; a set whose folder exists is skipped. The photos are
# linked, never copied (they are for research use only). Environment: DPVL (the binary,
# default target/release/dpvl), SHARED (default ../shared next to the repo), COUNT_SCALE
# (divides the training sets' counts, for a quick try; default 1).
set -euo pipefail
[ $# -ge 2 ] || { sed -n 2,26p "$0"; exit 2; }
OBJ=$1 ROOT=$2 VIEWS=${3:-sphere}
shift $(($# >= 3 ? 3 : 2))
REPO=$(cd "$(dirname "$0")/.." && pwd)
DPVL=${DPVL:-$REPO/target/release/dpvl}
SHARED=${SHARED:-$REPO/../shared}
SCALE=${COUNT_SCALE:-1}
D=$SHARED/data/lmo/models
P=$SHARED/data/backgrounds/photos

case $OBJ in
ape) MODEL=$REPO/assets/models/obj_000001.ply PREFIX= SEEDS=(1 21 2 3 6 7 51 52 101 151)
    OCCLUDERS=("$D/obj_000005.ply" "$D/obj_000009.ply" "$D/obj_000008.ply") ;;
driller) MODEL=$D/obj_000008.ply PREFIX=drill_ SEEDS=(11 31 12 13 16 17 41 42 111 141)
    OCCLUDERS=("$D/obj_000001.ply" "$D/obj_000005.ply" "$D/obj_000009.ply") ;;
*) echo "make_data.sh: object must be ape or driller, not $OBJ" >&2; exit 2 ;;
esac
case $VIEWS in
upright) POSES=(--upright 45) SUFFIX=_upright ;;
sphere) POSES=() SUFFIX= ;;
*) echo "make_data.sh: views must be upright or sphere, not $VIEWS" >&2; exit 2 ;;
esac
HELD_OCCLUDERS=("$D/obj_000006.ply" "$D/obj_000011.ply")
# The occlusion-heavy sets add LM-O's two objects that no held-out set uses.
OCC_OCCLUDERS=("${OCCLUDERS[@]}" "$D/obj_000010.ply" "$D/obj_000012.ply")

# The 5:1 split of the photos, by sorted name: every 6th is held out.
B=$ROOT/bg
if [ ! -d "$B/held" ]; then
    rm -rf "$B/train.part" "$B/held.part" # a killed split's, never a finished one
    mkdir -p "$B/train.part" "$B/held.part"
    find "$P" -maxdepth 1 -type f -printf '%f\n' | sort \
        | awk '{print (NR % 6 == 0 ? "held" : "train"), $0}' \
        | while read -r s f; do ln -s "$P/$f" "$B/$s.part/$f"; done
    mv "$B/train.part" "$B/train"
    mv "$B/held.part" "$B/held"
fi

make_set() { # set name, seed, count, then synth's own flags
    local out=$ROOT/$PREFIX$1$SUFFIX seed=$2 count=$3
    shift 3
    [ -d "$out" ] && { echo "make_data.sh: $out exists, skipped"; return 0; }
    echo "make_data.sh: $out ($count images, seed $seed)"
    rm -rf "$out.part" # a killed run's, never a finished set
    "$DPVL" synth --model "$MODEL" --out "$out.part" --count "$count" --seed "$seed" \
        "${POSES[@]}" "$@"
    mv "$out.part" "$out"
}

WANT=("$@")
[ ${#WANT[@]} -gt 0 ] || WANT=(train train_proc held held_proc)
for set in "${WANT[@]}"; do
    case $set in
    train) make_set train "${SEEDS[0]}" $((4000 / SCALE)) --distractors "${OCCLUDERS[@]}" --backgrounds "$B/train" ;;
    train_proc) make_set train_proc "${SEEDS[1]}" $((2000 / SCALE)) --distractors "${OCCLUDERS[@]}" ;;
    held) make_set held "${SEEDS[2]}" 100 --distractors "${HELD_OCCLUDERS[@]}" --backgrounds "$B/held" ;;
    held_proc) make_set held_proc "${SEEDS[3]}" 100 --distractors "${HELD_OCCLUDERS[@]}" ;;
    val) make_set val "${SEEDS[4]}" 150 --distractors "${HELD_OCCLUDERS[@]}" --backgrounds "$B/held" ;;
    val_proc) make_set val_proc "${SEEDS[5]}" 150 --distractors "${HELD_OCCLUDERS[@]}" ;;
    train_occ) make_set train_occ "${SEEDS[6]}" $((2000 / SCALE)) --occlusion 0.8 --distractors "${OCC_OCCLUDERS[@]}" --backgrounds "$B/train" ;;
    train_occ_proc) make_set train_occ_proc "${SEEDS[7]}" $((1000 / SCALE)) --occlusion 0.8 --distractors "${OCC_OCCLUDERS[@]}" ;;
    train_more) make_set train_more "${SEEDS[8]}" $((4000 / SCALE)) --distractors "${OCCLUDERS[@]}" --backgrounds "$B/train" ;;
    train_occ_more) make_set train_occ_more "${SEEDS[9]}" $((2000 / SCALE)) --occlusion 0.8 --distractors "${OCC_OCCLUDERS[@]}" --backgrounds "$B/train" ;;
    *) echo "make_data.sh: no set $set (train, train_proc, held, held_proc, val, val_proc, train_occ, train_occ_proc, train_more, train_occ_more)" >&2; exit 2 ;;
    esac
done
