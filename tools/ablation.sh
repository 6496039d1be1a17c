#!/usr/bin/env bash
# The paper's Table 1/2 experiment on this data: the same small model trained from scratch with
# the shipped recipe and the same number of optimizer steps three ways (the invariant
# conditioning, sequence canonicalization, NoShape), each scored on the same val windows at
# L = 32 and 128, and ours compared window by window against each ablation (`egoallo compare`,
# paired, with standard errors). Equal budgets are equal steps, so load from other jobs changes
# only how long it takes. Run it in the background; rerun the same command to resume (training
# resumes from each run's last checkpoint, finished scores are kept).
#
#   nohup tools/ablation.sh > runs/ablation.log 2>&1 &
#   env: DATA OUT STEPS LR SEED WINDOWS EGOALLO
set -euo pipefail
cd "$(dirname "$0")/.."

. tools/recipe.sh
OUT=${OUT:-runs/ablation}
STEPS=${STEPS:-1500}
SEED=${SEED:-0}

if [ ! -f "$DATA" ]; then
    echo "ablation: no training set at $DATA (make it with egoallo prepare-data, as cpu_cycle.sh does)" >&2
    exit 2
fi

train() {  # train NAME FLAGS...: the shipped recipe from scratch
    local name=$1
    shift
    recipe_train --out "$OUT/$name" --warmup-steps 100 --steps "$STEPS" --seed "$SEED" \
        --checkpoint-every 250 --keep 1 "$@"
}
score() {  # score NAME: both lengths in one file
    score_val "$OUT/eval_$1.json" "$OUT/$1" 0 32 128
}

mkdir -p "$OUT"
train ours --config small
score ours &
train canonicalized --config small-canonicalized
score canonicalized &
train noshape --config small --no-shape
score noshape
wait
for name in canonicalized noshape; do
    for length in 32 128; do
        "$EGOALLO" compare --a "$OUT/eval_ours.json" --b "$OUT/eval_$name.json" \
            --length "$length" --out "$OUT/compare_${name}_L$length.json" > /dev/null
    done
done
echo "ablation: scores in $OUT/eval_*.json, ours against each in $OUT/compare_*.json ($(date -u +%H:%M))"
