#!/usr/bin/env bash
# Data-parallel training through torchrun (NCCL on GPUs, gloo on CPU):
#   bash tools/dist_train.sh NUM_PROCESSES --cfg_file cfgs/waymo/mtr_f3_100pct.yaml [train.py ARGS...]
# --batch_size is the total batch over all processes. Multi-node: NNODES, NODE_RANK, MASTER_ADDR, MASTER_PORT.
# A dead worker restarts the group (torchrun --max-restarts=$MAX_RESTARTS, default 3), which resumes from the
# newest checkpoint; SIGTERM / SIGUSR1 save a checkpoint and stop (exit code 75), see docs/engine.md "Faults".
exec bash "$(dirname "${BASH_SOURCE[0]}")/_dist_launch.sh" train.py "$@"
