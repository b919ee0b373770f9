#!/usr/bin/env bash
# The shipped models' scores as models/README.md gives them: `dpvl eval --both-pnp` of
# models/ape.safetensors and models/driller.safetensors on their upright held-out sets (photos
# and procedural backgrounds, made by scripts/make_data.sh) and on LM-O's real images, one
# line per set and PnP mode in OUT/summary.txt.
#
#   scripts/score_models.sh DATA_ROOT OUT [eval flags ...]
#
# DATA_ROOT holds the sets scripts/make_data.sh makes (it makes the held-out ones that are
# missing: they take seconds). Extra flags go to every `dpvl eval` (for example
# --silhouette-no-leave-one-out, to compare with the search before it; --resume, to go on
# after a kill into the same OUT). Environment: DPVL (the
# binary, default target/release/dpvl), SHARED (default ../shared next to the repo), SETS (a
# subset of: ape_held ape_proc ape_val ape_val_proc ape_lmo, the same with drill_), APE and
# DRILLER (the weights to score, default the shipped files: for a candidate before it ships).
set -euo pipefail
[ $# -ge 2 ] || { sed -n 2,15p "$0"; exit 2; }
ROOT=$1 OUT=$2
shift 2
REPO=$(cd "$(dirname "$0")/.." && pwd)
DPVL=${DPVL:-$REPO/target/release/dpvl}
SHARED=${SHARED:-$REPO/../shared}
SETS=${SETS:-ape_held ape_proc ape_val ape_val_proc ape_lmo drill_held drill_proc drill_val drill_val_proc drill_lmo}
mkdir -p "$OUT"
rm -f "$OUT/summary.txt"
first=plain # eval's first table is --pnp's mode
[[ " $* " == *" --pnp uncertainty "* || " $* " == *" --pnp=uncertainty "* ]] && first=uncertainty
export DPVL SHARED
for set in $SETS; do
    case $set in
    ape_*) model=${APE:-$REPO/models/ape.safetensors} obj=1 data_obj=ape prefix= ;;
    drill_*) model=${DRILLER:-$REPO/models/driller.safetensors} obj=8 data_obj=driller prefix=drill_ ;;
    *) echo "score_models.sh: no set $set" >&2; exit 2 ;;
    esac
    case $set in
    *_held) data=$ROOT/${prefix}held_upright objects=() made=held ;;
    *_val_proc) data=$ROOT/${prefix}val_proc_upright objects=() made=val_proc ;; # before *_proc
    *_proc) data=$ROOT/${prefix}held_proc_upright objects=() made=held_proc ;;
    *_val) data=$ROOT/${prefix}val_upright objects=() made=val ;;
    *_lmo) data=$SHARED/data/lmo objects=(--objects "$obj") made= ;;
    *) echo "score_models.sh: no set $set" >&2; exit 2 ;;
    esac
    if [ ! -d "$data" ]; then
        [ -n "$made" ] || { echo "score_models.sh: no LM-O at $data (set SHARED)" >&2; exit 1; }
        "$REPO/scripts/make_data.sh" "$data_obj" "$ROOT" upright "$made" > /dev/null
    fi
    log=$OUT/$set.log
    "$DPVL" eval --checkpoint "$model" --dataset "$data" "${objects[@]}" --out "$OUT/$set" \
        --both-pnp "$@" > "$log" 2>&1 || { echo "score_models.sh: $set failed, see $log" >&2; exit 1; }
    # The table's object rows (not the rows by visibility below them): the first for --pnp's mode, the second for the other, which
    # eval names in the line before its table ("the same votes, uncertainty PnP:").
    awk -v s="$set" -v m="$first" '/^the same votes, / {m = $4} /^(ape|driller) +[0-9]+ / {
            printf "%-11s %-12s instances %s, estimated %s, ADD(-S) %s%%, 2D projection %s%%\n", s, m, $2, $3, $4, $5
        }' "$log" | tee -a "$OUT/summary.txt"
done
