#!/usr/bin/env bash
# Run here (with network/registry access) before a GPU call: the pure-Python (and abi3) wheels edgevr needs that the
# offline GPU machine (Python 3.12, transformers 5.17) lacks, into the git-ignored .whl/ (about 30 MiB; carry it).
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .whl
python -m pip download -q --no-deps --dest .whl --python-version 3.12 --only-binary=:all: \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 \
  transformers==5.27.1 huggingface_hub==2.7.0 tokenizers==0.23.3 safetensors==0.8.0 peft==0.22.0 \
  accelerate==1.16.0 kernels==0.19.1 typer==0.29.3 httpx2==2.18.1 scipy-openblas32==0.3.34.481.6
du -sh .whl
