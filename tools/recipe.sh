# Copyright 2026 egoallo_ros developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

# The shipped CPU training recipe and the val scoring, defined once for the scripts that
# source this file (tools/cpu_cycle.sh, tools/ablation.sh) from the repository root.
#   env: DATA LR WINDOWS EGOALLO TORCHRUN

EGOALLO=${EGOALLO:-.venv/bin/egoallo}
TORCHRUN=${TORCHRUN:-$(dirname "$EGOALLO")/torchrun}
DATA=${DATA:-runs/bandai_train.h5}
LR=${LR:-3e-4}
WINDOWS=${WINDOWS:-64}
export OMP_NUM_THREADS=1 GLOO_SOCKET_IFNAME=lo MASTER_ADDR=127.0.0.1

recipe_train() {  # recipe_train FLAGS...: two gloo processes of batch 8 on loopback
    "$TORCHRUN" --standalone --nproc_per_node=2 "$(realpath "$EGOALLO")" train --data "$DATA" \
        --batch-size 8 --lr "$LR" --lr-schedule cosine --min-lr-ratio 0.02 --joint-loss 4 \
        --noise-weighting uniform --val-every 100000 "$@"
}
score_val() {  # score_val JSON CHECKPOINT SEED LENGTH...: a kept JSON is not scored again
    local json=$1 checkpoint=$2 seed=$3
    shift 3
    if [ ! -f "$json" ]; then
        "$EGOALLO" evaluate-set --data "$DATA" --split val --lengths "$@" --windows "$WINDOWS" \
            --seed "$seed" --checkpoint "$checkpoint" --out "$json.part" > /dev/null
        mv "$json.part" "$json"
    fi
}
