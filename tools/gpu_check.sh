#!/usr/bin/env bash
# The GPU check of issue 14 (tools/gpu_check.py): one table of training step (eager/compile x AC off/selective/full,
# 8 of 30 full-width layers, paper micro-batch), attention core, full-size inference chunk (eager/compiled/CUDA
# graphs), host syncs per step and the float8 loss parity, on one H100/H200 in under 8 minutes.
#
#     make setup && bash tools/gpu_check.sh [--only ROW] [--json FILE]
#     bash tools/gpu_check.sh --cpu-smoke          # the same pieces at toy size on the CPU
#
# float8 needs torchao (the `gpu` extra: .venv/bin/pip install -e '.[gpu]'); without it that row says so.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
export PYTHONUNBUFFERED=1 TORCHINDUCTOR_CACHE_DIR=${TORCHINDUCTOR_CACHE_DIR:-/tmp/awam_inductor_cache}
"$PY" -c "import torchao" 2>/dev/null || "$PY" -m pip install --quiet -e '.[gpu]' 2>/dev/null \
    || echo "gpu_check: torchao is not installed and could not be installed; the float8 row will fail" >&2
exec "$PY" tools/gpu_check.py "$@"
