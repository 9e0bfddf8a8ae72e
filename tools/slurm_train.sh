#!/usr/bin/env bash
# Training on a Slurm cluster, in OpenPCDet's (MTR's parent) argument order; submits a batch job:
#   bash tools/slurm_train.sh PARTITION JOB_NAME NUM_GPUS --cfg_file cfgs/waymo/mtr_f3_100pct.yaml [train.py ARGS...]
# One task per GPU (srun python tools/train.py --launcher slurm). Slurm signals the job SIGNAL_LEAD_S (300) seconds
# before its time limit (--signal=B:USR1@300); the tasks then write a checkpoint and stop (exit code 75) and the job
# requeues itself (--requeue), resuming from the newest checkpoint. Settings: see tools/_slurm_launch.sh.
exec bash "$(dirname "${BASH_SOURCE[0]}")/_slurm_launch.sh" train.py "$@"
