#!/usr/bin/env bash
# The best use of a short GPU lease: continue the shipped prior (small config, 7.5 M parameters)
# with this project's CPU recipe scaled up — a cosine learning-rate cycle that ends inside the
# budget, EMA kept beside it — at a GPU's batch size, data-parallel over every GPU, bf16 autocast;
# then fp16 exports of the weights and of their EMA to bring back and evaluate on the CPU.
# A cosine cycle must know its length in steps, so a 40-step probe measures this GPU's speed
# first and the main run gets the steps that fit the budget.
# CONFIG=official INIT= trains the 50 M-parameter official size from scratch instead (only worth
# it for many hours).
#
# Needs: python with torch (CUDA build) and this package installed (`pip install -e .` and
# requirements.txt), ../shared/data/motion/bandai beside the checkout (or DATA already built).
#
#   MINUTES=6 OUT=$OUT/gpu tools/gpu_train.sh      # inside a 15-minute lease
# Preparing the data when DATA is missing takes about 5 minutes of the lease (one process):
# count it in.
#   env: DATA OUT MINUTES BATCH LR CONFIG INIT EGOALLO DEVICE (cpu: a smoke test of the script)
set -euo pipefail
cd "$(dirname "$0")/.."

EGOALLO=${EGOALLO:-egoallo}
DATA=${DATA:-runs/bandai_train.h5}
OUT=${OUT:-runs/gpu}
MINUTES=${MINUTES:-6}
BATCH=${BATCH:-256}
LR=${LR:-4e-4}
CONFIG=${CONFIG:-small}
INIT=${INIT-egoallo_ros/assets/motion_prior}
BANDAI=${BANDAI:-../shared/data/motion/bandai}
DEVICE=${DEVICE:-cuda}

if [ "$DEVICE" = cuda ]; then
    python3 -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA GPU')"
    NGPU=$(python3 -c "import torch; print(torch.cuda.device_count())")
else
    NGPU=1
fi
echo "gpu_train: $NGPU GPU(s), budget $MINUTES min, config $CONFIG, batch $BATCH, out $OUT"

if [ ! -f "$DATA" ]; then
    "$EGOALLO" prepare-data --bvh "$BANDAI/dataset-1" "$BANDAI/dataset-2" --out "$DATA" \
        --seed 0 --augment-shapes 4
fi

run_train() {
    if [ "$NGPU" -gt 1 ]; then
        torchrun --standalone --nproc_per_node="$NGPU" "$(command -v "$EGOALLO")" train "$@"
    else
        "$EGOALLO" train "$@"
    fi
}
COMMON=(--data "$DATA" --config "$CONFIG" --device "$DEVICE" --batch-size "$((BATCH / NGPU))"
        --lr "$LR" --lr-schedule cosine --min-lr-ratio 0.02 --ema 0.999
        --joint-loss 4 --noise-weighting uniform)  # the shipped prior's recipe
[ -n "$INIT" ] && COMMON+=(--init "$INIT")
ORIGIN=$(python3 - "$INIT" <<'PY'
import sys
from pathlib import Path
from egoallo_ros.model.checkpoint import resolve_checkpoint_dir
print(int(resolve_checkpoint_dir(sys.argv[1]).name.split("_")[-1]) if sys.argv[1] else 0)
PY
)

# The probe: 40 steps; its log's elapsed time (after start-up) gives seconds per step.
rm -rf "$OUT/probe"
run_train "${COMMON[@]}" --out "$OUT/probe" --warmup-steps 10 --steps "$((ORIGIN + 40))" \
    --checkpoint-every 100000 --val-every 100000
# A tenth of the budget (at most 3 min) is left for the evaluation and the export.
TRAIN_MINUTES=$(python3 -c "print(max(1.0, $MINUTES - min(3.0, 0.1 * $MINUTES)))")
STEPS=$(python3 tools/plan_steps.py "$OUT/probe/trainlog.csv" "$TRAIN_MINUTES")
rm -rf "$OUT/probe"
echo "gpu_train: $STEPS steps from step $ORIGIN in at most $TRAIN_MINUTES min"
run_train "${COMMON[@]}" --out "$OUT" --warmup-steps 100 --steps "$((ORIGIN + STEPS))" \
    --minutes "$TRAIN_MINUTES" --checkpoint-every 1000 --keep 2 --val-every 1000

# Both exports come back through $OUT; evaluate them on the CPU (`egoallo evaluate-set`, as the
# README's table) and ship one only if it beats the shipped prior by two standard errors.
"$EGOALLO" export-checkpoint "$OUT" --out "$OUT/export_fp16"
"$EGOALLO" export-checkpoint "$OUT/ema" --out "$OUT/export_ema_fp16"
echo "gpu_train: done; $OUT/export_fp16 and $OUT/export_ema_fp16 are ready to evaluate"
