#!/usr/bin/env bash
# The GPU figures of issue 17 and the GPU training checks of issue 15, as one prepared run of at most 10 minutes
# (the `device` tool's machine):
#   bash scripts/gpu_bench.sh OUT_DIR
# Writes the device tests' result and the two benchmarks' tables and JSON into OUT_DIR; nothing depends on it.
# It needs a PyTorch built with CUDA there (the pinned CPU wheel has none): PYTHON=/path/to/python points at one.
set -euo pipefail
out=${1:?usage: scripts/gpu_bench.sh OUT_DIR}
mkdir -p "$out"
python=${PYTHON:-.venv/bin/python}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1 || true
timeout 90 "$python" -m pytest -q tests/test_device.py > "$out/test_device.txt" 2>&1 || true
# Training on the GPU (single process; nccl over two processes runs only where there are two GPUs).
timeout 90 "$python" -m pytest -q tests/test_distributed.py -k "gpu or nccl" > "$out/test_train_gpu.txt" 2>&1 || true
timeout 220 "$python" -m bench.plan_latency --device cuda --sections flops --json "$out/plan_latency-cuda.json" \
    > "$out/plan_latency-cuda.txt" 2>&1 || true
timeout 170 "$python" -m bench.throughput --device cuda --model pointmaze-large-stitch --plan composed \
    --clients 1 8 --seconds 10 --json "$out/throughput-cuda.json" > "$out/throughput-cuda.txt" 2>&1 || true
