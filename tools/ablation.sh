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

EGOALLO=${EGOALLO:-.venv/bin/egoallo}
TORCHRUN=${TORCHRUN:-$(dirname "$EGOALLO")/torchrun}
DATA=${DATA:-runs/bandai_train.h5}
OUT=${OUT:-runs/ablation}
STEPS=${STEPS:-1500}
LR=${LR:-3e-4}
SEED=${SEED:-0}
WINDOWS=${WINDOWS:-64}
export OMP_NUM_THREADS=1 GLOO_SOCKET_IFNAME=lo MASTER_ADDR=127.0.0.1

if [ ! -f "$DATA" ]; then
    echo "ablation: no training set at $DATA (make it with egoallo prepare-data, as cpu_cycle.sh does)" >&2
    exit 2
fi

train() {  # train NAME FLAGS...: the shipped recipe from scratch (two gloo processes of batch 8)
    local name=$1
    shift
    "$TORCHRUN" --standalone --nproc_per_node=2 "$(realpath "$EGOALLO")" train --data "$DATA" \
        --out "$OUT/$name" --batch-size 8 --lr "$LR" --lr-schedule cosine --min-lr-ratio 0.02 \
        --warmup-steps 100 --joint-loss 4 --noise-weighting uniform --steps "$STEPS" \
        --seed "$SEED" --val-every 100000 --checkpoint-every 250 --keep 1 "$@"
}
score() {  # score NAME: both lengths in one file (kept: a rerun scores only what is missing)
    local json="$OUT/eval_$1.json"
    if [ ! -f "$json" ]; then
        "$EGOALLO" evaluate-set --data "$DATA" --split val --lengths 32 128 --windows "$WINDOWS" \
            --seed 0 --checkpoint "$OUT/$1" --out "$json.part" > /dev/null
        mv "$json.part" "$json"
    fi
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
