#!/usr/bin/env bash
# The GPU checks, as one short script for a machine with a CUDA device (about 5-8 minutes on one GPU):
# the CUDA tests, then the CUDA benchmarks (portable float32 / bf16 / fp16 / torch.compile side by side).
# Run from the repository root after scripts/setup_env.sh (on a GPU box: install a CUDA torch first,
# then `bash scripts/setup_env.sh --into-current`). Set MTR_ROOT to also time upstream on the CPU harness.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
py="${PYTHON:-.venv/bin/python}"
"$py" -c 'import torch; assert torch.cuda.is_available(), "no CUDA device"; print(torch.cuda.get_device_name(0))'
"$py" -m pytest -q tests/test_cuda.py tests/test_kinematics_robustness.py -k cuda
"$py" benchmarks/bench_kinematics.py --device cuda --repeats 5
"$py" benchmarks/bench_backbone.py --device cuda --steps 10 --variants portable,bf16,fp16 --no-data
"$py" benchmarks/bench_backbone.py --device cuda --steps 5 --variants portable,compile --no-data
"$py" benchmarks/bench_heads.py --device cuda --repeats 5
"$py" benchmarks/bench_local_attention.py --device cuda
