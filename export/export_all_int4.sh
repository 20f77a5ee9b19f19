#!/usr/bin/env bash
# int4 artifacts (MatMulNBits, block 32; vision fp32) for every backbone from local checkpoint directories.
#
#   export/export_all_int4.sh OUT_DIR [NAME=CHECKPOINT_DIR ...]
#
# Without NAME=DIR pairs it exports the three public backbones from $QWEN_DIR, $GEMMA_DIR and $OV_DIR.
# The reasoner for NAME is $REASONER_ROOT/NAME when that directory exists, else random:0 (a smoke test only).
# Extra flags per backbone come from export/configs/NAME.flags (one line), then from $EXPORT_FLAGS.
# $EDGEVR is the command to run (default: edgevr).
set -euo pipefail

out=${1:?usage: export/export_all_int4.sh OUT_DIR [NAME=CHECKPOINT_DIR ...]}
shift
if [ $# -eq 0 ]; then
  set -- "qwen2.5-vl-7b=${QWEN_DIR:?set QWEN_DIR or pass NAME=DIR}" \
         "gemma3-4b=${GEMMA_DIR:?set GEMMA_DIR or pass NAME=DIR}" \
         "llava-ov-1.5-4b=${OV_DIR:?set OV_DIR or pass NAME=DIR}"
fi
here=$(cd "$(dirname "$0")" && pwd)
read -r -a edgevr <<< "${EDGEVR:-edgevr}"
mkdir -p "$out"

for spec in "$@"; do
  name=${spec%%=*}
  model=${spec#*=}
  reasoner=random:0
  if [ -n "${REASONER_ROOT:-}" ] && [ -d "$REASONER_ROOT/$name" ]; then reasoner=$REASONER_ROOT/$name; fi
  flags=()
  if [ -f "$here/configs/$name.flags" ]; then read -r -a flags < "$here/configs/$name.flags"; fi
  read -r -a extra <<< "${EXPORT_FLAGS:-}"
  echo "== $name: $model (reasoner $reasoner) -> $out/$name-int4" >&2
  "${edgevr[@]}" export --model "$model" --reasoner "$reasoner" --out "$out/$name-int4" --force \
    --quant int4 --int4-block 32 ${flags[@]+"${flags[@]}"} ${extra[@]+"${extra[@]}"}
done
