#!/usr/bin/env bash
# On a GPU machine: build edgevr with the CUDA module, check its parity against fp64 and time it.
# Writes bench_kernels_cuda.json to $OUT (or the current directory). Exit status 1 if parity fails.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
# --no-build-isolation --no-deps: works offline when scikit-build-core and pybind11 are installed.
EDGEVR_CUDA=ON "$PY" -m pip install --no-build-isolation --no-deps -e . 2>&1 | tail -n 3
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader || true
"$PY" benchmarks/bench_kernels.py --device cuda --json "${OUT:-.}/bench_kernels_cuda.json"
