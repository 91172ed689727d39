#!/usr/bin/env bash
# One short device call: the MLLM latency bench (tiny + real 0.5B architecture, random weights)
# on the GPU, results under $OUT (or ./out-gpu). Needs a Python with CUDA torch, transformers,
# tokenizers, safetensors, numpy, pillow, pydantic; nothing is downloaded.
#
#   run: bash bench/gpu/mllm_latency_gpu.sh            (timeout_s ~ 420 leaves room for a rerun)
#   env: FRAMES=5 MAX_NEW_TOKENS=32 BATCH_SIZES=1,4,8 REPEATS=3 DTYPE=auto
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-out-gpu}"
mkdir -p "$OUT"

PY=""
for cand in .venv/bin/python python3 python; do
  if command -v "$cand" >/dev/null 2>&1 && "$cand" - <<'PYEOF' >/dev/null 2>&1
import torch, transformers, tokenizers, safetensors, numpy, PIL, pydantic
assert torch.cuda.is_available()
PYEOF
  then PY="$cand"; break; fi
done
if [ -z "$PY" ]; then
  echo "no Python with CUDA torch + transformers + tokenizers + safetensors + pillow + pydantic" >&2
  for cand in python3 .venv/bin/python; do
    command -v "$cand" >/dev/null 2>&1 && "$cand" -c \
      'import torch, sys; print(sys.executable, torch.__version__, torch.cuda.is_available())' >&2 || true
  done
  exit 3
fi

{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
  "$PY" -c 'import torch, transformers; print("torch", torch.__version__, "transformers", transformers.__version__)'
} | tee "$OUT/machine.txt"

export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" TOKENIZERS_PARALLELISM=false
timeout 400 "$PY" -W ignore bench/mllm_latency.py --arch both --device cuda \
  --dtype "${DTYPE:-auto}" --frames "${FRAMES:-5}" --max-new-tokens "${MAX_NEW_TOKENS:-32}" \
  --batch-sizes "${BATCH_SIZES:-1,4,8}" --repeats "${REPEATS:-3}" --warmup 1 \
  --json "$OUT/mllm_latency_gpu.json" 2> "$OUT/mllm_latency_gpu.log" | tee "$OUT/mllm_latency_gpu.md"
tail -n 5 "$OUT/mllm_latency_gpu.log" >&2
