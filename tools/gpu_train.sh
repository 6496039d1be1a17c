#!/usr/bin/env bash
# The largest useful training run on a CUDA machine, in one go: the official-size denoiser
# (50 M parameters) on the prepared Bandai set, bf16 autocast, data-parallel over every GPU,
# the official optimizer settings (AdamW lr 1e-4, 1000 warm-up steps, effective batch 256),
# for a wall-clock budget; then the held-out evaluation and an fp16 export.
#
# Needs: python with torch (CUDA build) and this package installed (`pip install -e .` and
# requirements.txt), ../shared/data/motion/bandai beside the checkout (or DATA already built).
# Resumable: run it again with the same OUT and it continues from the newest checkpoint.
#
#   MINUTES=600 tools/gpu_train.sh                 # ~10 h; env: DATA OUT MINUTES BATCH EGOALLO
#   MINUTES=8 OUT=runs/gpu_smoke tools/gpu_train.sh    # a smoke run inside a 15-minute lease
set -euo pipefail
cd "$(dirname "$0")/.."

EGOALLO=${EGOALLO:-egoallo}
DATA=${DATA:-runs/bandai_train.h5}
OUT=${OUT:-runs/official_gpu}
MINUTES=${MINUTES:-600}
BATCH=${BATCH:-256}
BANDAI=${BANDAI:-../shared/data/motion/bandai}

python3 -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA GPU')"
NGPU=$(python3 -c "import torch; print(torch.cuda.device_count())")
echo "gpu_train: $NGPU GPU(s), budget $MINUTES min, batch $BATCH, out $OUT"

if [ ! -f "$DATA" ]; then
    "$EGOALLO" prepare-data --bvh "$BANDAI/dataset-1" "$BANDAI/dataset-2" --out "$DATA" \
        --seed 0 --augment-shapes 4
fi

# Leave a tenth of the budget (at most 15 min) for the evaluation and the export.
TRAIN_MINUTES=$(python3 -c "print(max(1.0, $MINUTES - min(15.0, 0.1 * $MINUTES)))")
ARGS=(train --data "$DATA" --out "$OUT" --config official --device cuda
      --batch-size "$BATCH" --lr 1e-4 --warmup-steps 1000 --steps 3000000
      --minutes "$TRAIN_MINUTES" --checkpoint-every 5000 --val-every 1000)
if [ "$NGPU" -gt 1 ]; then
    torchrun --standalone --nproc_per_node="$NGPU" "$(command -v "$EGOALLO")" "${ARGS[@]}"
else
    "$EGOALLO" "${ARGS[@]}"
fi

"$EGOALLO" evaluate-set --data "$DATA" --lengths 32 128 --windows 16 --checkpoint "$OUT" \
    --out "$OUT/evaluate_set.json"
"$EGOALLO" export-checkpoint "$OUT" --out "$OUT/export_fp16"
echo "gpu_train: done; compare $OUT/evaluate_set.json with the README before shipping"
