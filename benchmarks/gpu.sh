#!/usr/bin/env bash
# GPU check, under 5 minutes: the sweep's chunk at 1e5 and 1e6 scenarios (PID and FBL, 5 s
# each, `benchmarks/bench_gpu.py`) and a 1e5-scenario `avss sweep` end to end
# (configs/sweep_random.toml, PID and FBL, full 5 s horizon). Needs jax with its CUDA plugin (`pip install -U "jax[cuda12]"`
# in the same range as pyproject.toml). Results go to ${OUT:-results/gpu}/.
#
#     bash benchmarks/gpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-results/gpu}"
mkdir -p "$OUT"
python -c "import jax; d = jax.devices(); print('devices:', d); assert d[0].platform == 'gpu', 'no GPU'"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
# 1. chunk throughput (the CPU figure is printed beside it)
timeout 200 python -m benchmarks.bench_gpu 100000,1000000 --json "$OUT/batch.json"
# 2. the 1e5-scenario sweep, chunks of 16384 (a chunk stores no trajectory: its memory is small)
start=$(date +%s)
timeout 150 avss sweep configs/sweep_random.toml --set sweep.n=100000 --chunk-size 16384 \
    --out "$OUT/sweep" --fresh --no-figures 2>&1 | tail -n 8
echo "sweep wall: $(( $(date +%s) - start )) s"
