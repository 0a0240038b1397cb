#!/usr/bin/env bash
# The prepared GPU check (benchmarks/gpu_check.py): the CPU/CUDA agreement test, the streaming latency eager and
# compiled, and a timed 200-step paper-config training run, in one JSON. Under 5 minutes on one GPU.
#   benchmarks/gpu_check.sh [OUT]        (default OUT: gpu-check; on the device tool's machine: "$OUT")
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || make install >/dev/null
exec .venv/bin/python benchmarks/gpu_check.py --device cuda --out "${1:-gpu-check}"
