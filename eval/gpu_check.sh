#!/usr/bin/env bash
# GPU check of the MPPI issue: the test suite's cuda cases, then the MPPI benchmark on cuda.
#   bash eval/gpu_check.sh            # writes into $OUT if set, else eval/results/
# Python: $PYTHON, else .venv/bin/python, else python3. Exits non-zero on the first failure.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
DEST="${OUT:-eval/results}"
mkdir -p "$DEST"
"$PY" -c "import torch; assert torch.cuda.is_available(), 'no CUDA device';
print('torch', torch.__version__, '|', torch.cuda.get_device_name(0))" | tee "$DEST/gpu_device.txt"
# conftest's device fixture adds cuda when it is available: run those cases only.
"$PY" -m pytest tests -q -k cuda -p no:cacheprovider 2>&1 | tee "$DEST/gpu_tests.txt"
"$PY" eval/bench_mppi.py --device cuda --threads default --quick \
  --out "$DEST/bench_mppi_cuda.json" 2>&1 | tee "$DEST/bench_mppi_cuda.md"
