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
# --silhouette-no-leave-one-out, to compare with the search before it). Environment: DPVL (the
# binary, default target/release/dpvl), SHARED (default ../shared next to the repo), SETS (a
# subset of: ape_held ape_proc ape_lmo drill_held drill_proc drill_lmo).
set -euo pipefail
[ $# -ge 2 ] || { sed -n 2,13p "$0"; exit 2; }
ROOT=$1 OUT=$2
shift 2
REPO=$(cd "$(dirname "$0")/.." && pwd)
DPVL=${DPVL:-$REPO/target/release/dpvl}
SHARED=${SHARED:-$REPO/../shared}
SETS=${SETS:-ape_held ape_proc ape_lmo drill_held drill_proc drill_lmo}
mkdir -p "$OUT"
export DPVL SHARED
for set in $SETS; do
    case $set in
    ape_*) model=$REPO/models/ape.safetensors obj=1 data_obj=ape prefix= ;;
    drill_*) model=$REPO/models/driller.safetensors obj=8 data_obj=driller prefix=drill_ ;;
    *) echo "score_models.sh: no set $set" >&2; exit 2 ;;
    esac
    case $set in
    *_held) data=$ROOT/${prefix}held_upright objects=() ;;
    *_proc) data=$ROOT/${prefix}held_proc_upright objects=() ;;
    *_lmo) data=$SHARED/data/lmo objects=(--objects "$obj") ;;
    esac
    if [ ! -d "$data" ]; then
        "$REPO/scripts/make_data.sh" "$data_obj" "$ROOT" upright "${set#*_}" > /dev/null
    fi
    log=$OUT/$set.log
    "$DPVL" eval --checkpoint "$model" --dataset "$data" "${objects[@]}" --out "$OUT/$set" \
        --both-pnp "$@" > "$log" 2>&1 || { echo "score_models.sh: $set failed, see $log" >&2; exit 1; }
    # The table's object rows: the first for plain PnP, the second for uncertainty.
    grep -E '^(ape|driller) ' "$log" | awk -v s="$set" 'NR == 1 {m = "plain"} NR == 2 {m = "uncertainty"}
        {printf "%-11s %-12s instances %s, estimated %s, ADD(-S) %s%%, 2D projection %s%%\n", s, m, $2, $3, $4, $5}' \
        | tee -a "$OUT/summary.txt"
done
