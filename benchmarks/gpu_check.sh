#!/usr/bin/env bash
# The GPU check in one call (<= 8 minutes on one H100), offline: builds edgevr._C_cuda, checks the kernel's parity
# for every shape x fp32/bf16 and times it against cuBLAS through torch, runs `edgevr bench --device cuda --dtype
# bf16` on the public Qwen2.5-VL-7B shapes with seeded random weights made on the GPU (one 360p frame; baseline /
# naive / loop p50, samples/s, peak memory, the paper's Table 3 beside it) and decodes with and without a CUDA graph.
# Writes one JSON: $OUT/gpu_check.json (or benchmarks/results/gpu_check.json), with the GPU's name and what it lacked.
#
#   bash benchmarks/gpu_check.sh                       # on the GPU machine (carry .whl/: benchmarks/fetch_gpu_wheels.sh)
#   EDGEVR_GPU_CHECK_DRY=1 bash benchmarks/gpu_check.sh   # every step at toy size on the CPU (tests/test_speed.py)
#
# Pure-Python packages newer than the machine's (transformers >= 5.25, its hub, peft, ...) install from the wheels in
# .whl/ into a venv that sees the system's torch; nothing is downloaded. Each step has its own time limit and its
# own record, so a failing step leaves the others' numbers. Exit status: 0 when every step passed.
set -uo pipefail
cd "$(dirname "$0")/.."
DRY=${EDGEVR_GPU_CHECK_DRY:-0}
[ "$DRY" = "0" ] && DRY=""
DEST=${OUT:-benchmarks/results}
mkdir -p "$DEST"
WORK=$(mktemp -d /tmp/edgevr-gpu-check.XXXXXX)
PY=${PYTHON:-python3}
log() { echo "[gpu_check $(date +%H:%M:%S)] $*" >&2; }
SECONDS=0

if [ -z "$DRY" ]; then
  # a venv over the system site-packages (torch+CUDA, onnx, pybind11, scikit-build-core stay the machine's)
  "$PY" -m venv --system-site-packages "$WORK/venv" && PY="$WORK/venv/bin/python"
  if ls .whl/*.whl >/dev/null 2>&1; then
    log "installing $(ls .whl/*.whl | wc -l) carried wheels (no index, no deps)"
    "$PY" -m pip install -q --no-index --no-deps .whl/*.whl 2>&1 | tail -n 5 >&2 || log "some carried wheels failed to install"
  else
    log "no .whl/ folder: using the machine's packages as they are (transformers may be too old)"
  fi
  log "building edgevr with the CUDA module"
  EDGEVR_CUDA=ON timeout 150 "$PY" -m pip install -q --no-build-isolation --no-deps -e . >"$WORK/build.log" 2>&1
  echo "{\"step\": \"build\", \"ok\": $([ $? -eq 0 ] && echo true || echo false), \"log_tail\": $("$PY" -c 'import json,sys; print(json.dumps(open(sys.argv[1]).read()[-3000:]))' "$WORK/build.log")}" >"$WORK/build.json"
else
  log "dry run: toy sizes on the CPU, nothing installed or built"
  echo '{"step": "build", "ok": true, "skipped": "dry run"}' >"$WORK/build.json"
fi
export HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false

run_step() {  # name, time limit (s)
  log "step $1 (limit $2 s, elapsed ${SECONDS} s)"
  timeout "$2" "$PY" benchmarks/gpu_check.py "$1" --out "$WORK/$1.json" --tmp "$WORK"
  local rc=$?
  if [ ! -s "$WORK/$1.json" ]; then
    echo "{\"step\": \"$1\", \"ok\": false, \"error\": \"exit status $rc (124: the step ran past its $2 s limit)\"}" >"$WORK/$1.json"
  fi
  return $rc
}
status=0
run_step env 60 || status=1
run_step kernels 90 || status=1
run_step bench 210 || status=1
run_step graphs 100 || status=1
NAME=gpu_check.json
[ -n "$DRY" ] && NAME=gpu_check_dry.json
"$PY" benchmarks/gpu_check.py merge "$WORK/env.json" "$WORK/build.json" "$WORK/kernels.json" "$WORK/bench.json" \
  "$WORK/graphs.json" --out "$DEST/$NAME" || status=1
log "wrote $DEST/$NAME in ${SECONDS} s (status $status)"
rm -rf "$WORK"
exit $status
