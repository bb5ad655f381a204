#!/usr/bin/env bash
# Check bevkit on a CUDA machine in under 10 minutes: CarFormer (paper preset, AMP), DDP over
# NCCL, SAVi extraction frames/s and the closed-loop agent step's latency, as a table; exits
# non-zero naming the step that failed. --cpu: the same steps at tiny sizes on the CPU.
# Options: bench/gpu_check.py --help. Uses .venv when there is one (scripts/test.sh makes it).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -x .venv/bin/python ]; then
  . .venv/bin/activate
fi
exec python bench/gpu_check.py "$@"
