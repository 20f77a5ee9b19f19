#!/usr/bin/env bash
# CLI smoke checks of the base install (no torch, no matplotlib): every command works or prints ONE line naming
# the extra it needs, exit 2, never a traceback.
#   tests/smoke_notorch.sh [VENV] [ARTIFACT]
# VENV (default .venv-notorch) is created with `pip install .` (the base dependencies only) unless it already
# has edgevr; it must not have torch. ARTIFACT, an `edgevr export` directory, also runs the deploy path.
set -uo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-.venv-notorch}
ART=${2:-}
export HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false PIP_DISABLE_PIP_VERSION_CHECK=1
if [ ! -x "$VENV/bin/edgevr" ]; then
  python3 -m venv "$VENV" && "$VENV/bin/pip" install -q . || { echo "smoke: cannot build $VENV"; exit 1; }
fi
PY="$VENV/bin/python"
EDGEVR="$VENV/bin/edgevr"
if "$PY" -c "import torch" 2>/dev/null || "$PY" -c "import matplotlib" 2>/dev/null; then
  echo "smoke: $VENV has torch or matplotlib; it must be the base install"; exit 1
fi
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
"$PY" -c "from PIL import Image; Image.new('RGB', (96, 64), (40, 80, 120)).save('$TMP/f.png')"
fails=0

# expect RC NEEDLE CMD...: exit code RC, no traceback, and (RC 2) exactly one stderr line containing NEEDLE
expect() {
  local rc=$1 needle=$2; shift 2
  "$@" >"$TMP/out" 2>"$TMP/err"
  local got=$? lines
  lines=$(grep -c . "$TMP/err")
  if [ "$got" != "$rc" ] || grep -q Traceback "$TMP/err" || ! grep -qF -- "$needle" "$TMP/err" "$TMP/out" \
      || { [ "$rc" = 2 ] && [ "$lines" != 1 ] && [ "$needle" != "usage:" ]; }; then
    echo "FAIL (exit $got, want $rc; want '$needle'): ${*#$VENV/bin/}"; sed 's/^/    /' "$TMP/err" | tail -5
    fails=$((fails + 1))
  else
    echo "ok   ${*#$VENV/bin/}"
  fi
}

expect 0 "usage:" "$EDGEVR" --help
expect 2 "usage:" "$EDGEVR"
expect 2 "usage:" "$PY" -m edgevr
expect 0 "usage:" "$PY" -m edgevr --help
# the base install answers out of the box: the onnx backend with the shipped model's int8 artifact
expect 0 "the onnx backend answers with the shipped" "$EDGEVR" run --image "$TMP/f.png" --prompt "Who waits?" \
  --max-new-tokens 4
expect 2 "edgevr[torch]" "$EDGEVR" run --backend torch --image "$TMP/f.png" --prompt "Who waits?"
expect 2 "edgevr[torch]" "$EDGEVR" export --out "$TMP/art"
expect 2 "edgevr[torch]" "$EDGEVR" train --out "$TMP/run"
expect 0 "usage:" "$EDGEVR" sweep --help
expect 0 "usage:" "$EDGEVR" train --help
expect 0 "usage:" "$EDGEVR" export --help
expect 0 "usage:" "$EDGEVR" report --help
expect 2 "edgevr[torch]" "$EDGEVR" bench
expect 2 "edgevr[torch]" "$EDGEVR" bench --plot "$TMP/b.png"
expect 2 "edgevr[torch]" "$EDGEVR" report --runs "$TMP" --out "$TMP/report"
expect 0 "usage:" "$EDGEVR" eval --help
expect 0 "wrote 2 images" "$EDGEVR" data synth --out "$TMP/synth" --n 2
[ -e "$TMP/art" ] || [ -e "$TMP/run" ] || [ -e "$TMP/report" ] && { echo "FAIL: a refused command wrote output"; fails=$((fails + 1)); }
if [ -n "$ART" ]; then
  expect 0 '"answer"' "$EDGEVR" run --backend onnx --artifact "$ART" --image "$TMP/f.png" --prompt "Who waits?" \
    --max-new-tokens 3 --json
  expect 2 "not a directory" "$EDGEVR" run --backend onnx --artifact "$TMP/nope" --image "$TMP/f.png" --prompt "Q"
fi
if [ "$fails" != 0 ]; then echo "smoke: $fails failed"; exit 1; fi
echo "smoke: all passed"
