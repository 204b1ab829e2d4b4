#!/usr/bin/env bash
# On the GPU machine (see ../shared/device/README.md), after Warp and Taichi are in /tmp/site:
#   bash bench/device_check.sh [pytest -k expression] [bench ops...]
# installs unilion into /tmp/proj, runs the CUDA tests, then the GPU benchmarks; logs and JSON go to $OUT.
set -uo pipefail
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1
python3 -m pip install -q --no-deps --no-build-isolation --no-index --target /tmp/proj . || exit 1
export PYTHONPATH=/tmp/proj:$PYTHONPATH
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
selection=${1:-cuda}
shift || true
python3 -m pytest -q -p no:cacheprovider tests -k "$selection" 2>&1 | tee "$OUT/tests.log" | tail -25
ops=()
[ "$#" -gt 0 ] && ops=(--ops "$@")
python3 bench/gpu.py --out "$OUT/bench.json" "${ops[@]}" 2>&1 | tee "$OUT/bench.log" | tail -40
