#!/usr/bin/env bash
# One session's training cycle of the motion prior on this project's 2-core CPU machines, from
# the shipped weights (or INIT, e.g. an earlier cycle's end that is still on disk) to a shipping
# decision. `runs/` does not survive from one session to the
# next here, so a cycle has to be trained, scored and judged inside one session:
#   1. the training set, if DATA is missing (4-9 minutes);
#   2. a 30-step probe, then one cosine cycle that ends inside TRAIN_MINUTES at the speed this
#      machine has today (it has differed 3-4x between sessions): the shipped recipe, two gloo
#      processes of batch 8 on loopback;
#   3. the shipped prior, the cycle's last checkpoint and the soup (`tools/soup.py`: the mean
#      of the shipped weights, the cycle's end and SOUP_WITH) scored on the same 64 val windows
#      (one file per sampler seed in SEEDS), and `egoallo compare` for each candidate. The
#      shipped prior is scored at nice 19 beside the training, on what its two processes leave
#      idle (9-35 % of a core, 30-35 minutes per seed); its files from an earlier cycle on the
#      same DATA, copied into OUT, are kept instead. The candidates' seeds are left for the
#      end, all at once (3 minutes each on a quiet machine).
# Ship a candidate only where its compare says a_beats_b_by_2_se (README: how to ship).
# Run it in the background; rerun the same command to resume (the plan is kept in $OUT).
#
#   nohup tools/cpu_cycle.sh > runs/cycle.log 2>&1 &
#   env: DATA OUT INIT TRAIN_MINUTES LR SEEDS WINDOWS EGOALLO TRAIN_ARGS (extra train flags)
#   SOUP_WITH (checkpoints the soup also averages); KEEP, CHECKPOINT_EVERY (how many of the
#   cycle's checkpoints stay, 0: all, e.g. for a soup along the cycle; every how many steps);
#   the recipe and the scoring are tools/recipe.sh's
set -euo pipefail
cd "$(dirname "$0")/.."

. tools/recipe.sh
OUT=${OUT:-runs/cycle}
TRAIN_MINUTES=${TRAIN_MINUTES:-80}
SEEDS=${SEEDS:-0 1}
KEEP=${KEEP:-2}
CHECKPOINT_EVERY=${CHECKPOINT_EVERY:-200}
SHIPPED=egoallo_ros/assets/motion_prior
INIT=${INIT:-$SHIPPED}
BANDAI=${BANDAI:-../shared/data/motion/bandai}
read -r -a EXTRA <<< "${TRAIN_ARGS:-}"

if [ ! -f "$DATA" ]; then
    "$EGOALLO" prepare-data --bvh "$BANDAI/dataset-1" "$BANDAI/dataset-2" --out "$DATA.part" \
        --seed 0 --augment-shapes 4
    mv "$DATA.part" "$DATA"
    mv "$DATA.part.stats.json" "$DATA.stats.json"
fi

score() {  # score NAME CHECKPOINT SEED
    score_val "$OUT/eval_$1_s$3.json" "$2" "$3" 128
}
train() {
    recipe_train --init "$INIT" --ema 0.999 ${EXTRA[@]+"${EXTRA[@]}"} "$@"
}
latest() {  # the latest checkpoints_<step> folder of an experiment dir
    "$(dirname "$EGOALLO")/python" -c "import sys
from egoallo_ros.model.checkpoint import resolve_checkpoint_dir
print(resolve_checkpoint_dir(sys.argv[1]))" "$1"
}
ORIGIN=$(latest "$INIT" | sed 's/.*_//')
mkdir -p "$OUT"
(   # the shipped prior's scores, in the training's idle time (children inherit the nice)
    renice -n 19 -p "$BASHPID" > /dev/null
    for seed in $SEEDS; do score shipped "$SHIPPED" "$seed"; done
) &
if [ ! -f "$OUT/planned_steps" ]; then
    rm -rf "$OUT/probe"
    train --out "$OUT/probe" --warmup-steps 10 --steps "$((ORIGIN + 30))" \
        --checkpoint-every 100000
    python3 tools/plan_steps.py "$OUT/probe/trainlog.csv" "$TRAIN_MINUTES" > "$OUT/planned_steps"
    rm -rf "$OUT/probe"
fi
STEPS=$(cat "$OUT/planned_steps")
echo "cpu_cycle: $STEPS steps from step $ORIGIN, at most $TRAIN_MINUTES min ($(date -u +%H:%M))"
train --out "$OUT" --warmup-steps 100 --steps "$((ORIGIN + STEPS))" --minutes "$TRAIN_MINUTES" \
    --checkpoint-every "$CHECKPOINT_EVERY" --keep "$KEEP"

CANDIDATE=$(latest "$OUT")
NAME=$(basename "$CANDIDATE")
# The second candidate: the mean of the shipped weights, the cycle's end and SOUP_WITH (e.g.
# earlier cycles' ends still on disk); such soups scored better than the cycle's end alone.
if [ ! -d "$OUT/soup" ]; then
    rm -rf "$OUT/soup.part"
    "$(dirname "$EGOALLO")/python" tools/soup.py --out "$OUT/soup.part" "$SHIPPED" \
        "$CANDIDATE" ${SOUP_WITH:-}
    mv "$OUT/soup.part" "$OUT/soup"
fi
for seed in $SEEDS; do
    score "$NAME" "$CANDIDATE" "$seed" &
    score soup "$OUT/soup" "$seed" &
done
wait  # the candidates' seeds and the shipped prior's
for name in "$NAME" soup; do
    "$EGOALLO" compare --a $(for s in $SEEDS; do echo "$OUT/eval_${name}_s$s.json"; done) \
        --b $(for s in $SEEDS; do echo "$OUT/eval_shipped_s$s.json"; done) \
        --out "$OUT/compare_$name.json"
done
echo "cpu_cycle: $CANDIDATE and $OUT/soup against $SHIPPED in $OUT/compare_*.json" \
    "($(date -u +%H:%M))"
