#!/usr/bin/env bash
# The GPU checks as one run on a machine with a CUDA device (about 5-8 minutes on one GPU): the CUDA tests against the
# CPU float64 reference, tools/train.py (float32 and bf16, 20 iterations) and tools/test.py on synthetic data, and the
# training-step benchmark (it/s, peak memory) of the portable model against upstream MTR with its real CUDA ops (set
# MTR_ROOT to an upstream checkout; its extensions are built on the spot when nvcc is there). Writes
# output/gpu_checks/gpu_checks.json and prints a table; see scripts/gpu_checks.py for the steps.
#
#   bash scripts/gpu_checks.sh              # on the GPU box, after scripts/setup_env.sh (--into-current with a CUDA torch)
#   bash scripts/gpu_checks.sh --dry-run    # the same steps on the CPU with the device kernels forced (toy sizes)
#   bash scripts/gpu_checks.sh --out DIR    # another output folder
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
py="${PYTHON:-.venv/bin/python}"
[ -x "$py" ] || py="$(command -v python3)"
exec "$py" scripts/gpu_checks.py --python "$py" "$@"
