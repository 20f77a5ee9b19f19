#!/usr/bin/env bash
# The paper's learning-rate sweep on Qwen2.5-VL-7B under torchrun (one node, NPROC GPUs), then top-2 merge.
#   MODEL   local checkpoint directory            (default checkpoints/Qwen2.5-VL-7B-Instruct)
#   DATA    training JSONL (Visual-CoT / generic)  (default data/visual_cot/train.jsonl)
#   VAL     validation JSONL                       (default data/visual_cot/val.jsonl)
#   IMAGES  image root of the JSONL rows           (default data/visual_cot/images)
#   OUT     output directory                       (default runs/qwen7b-sweep)
#   NPROC   processes (GPUs) on this node          (default: all visible GPUs, else 1)
#   CONFIG  sweep config                           (default training/configs/sweep.json)
# Extra arguments go to `edgevr sweep` and override the config (e.g. --stage 1, --n-lrs 3, --steps 100).
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${MODEL:-checkpoints/Qwen2.5-VL-7B-Instruct}
DATA=${DATA:-data/visual_cot/train.jsonl}
VAL=${VAL:-data/visual_cot/val.jsonl}
IMAGES=${IMAGES:-data/visual_cot/images}
OUT=${OUT:-runs/qwen7b-sweep}
CONFIG=${CONFIG:-training/configs/sweep.json}
if [ -z "${NPROC:-}" ]; then
  NPROC=$(python -c "import torch; print(max(1, torch.cuda.device_count()))")
fi
PYTHON=${PYTHON:-python}
exec "$PYTHON" -m torch.distributed.run --standalone --nproc_per_node "$NPROC" -m edgevr sweep \
  --config "$CONFIG" --model "$MODEL" --data "$DATA" --val-data "$VAL" --image-root "$IMAGES" --out "$OUT" "$@"
