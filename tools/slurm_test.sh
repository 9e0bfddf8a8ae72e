#!/usr/bin/env bash
# Evaluation on a Slurm cluster, in OpenPCDet's (MTR's parent) argument order; submits a batch job:
#   bash tools/slurm_test.sh PARTITION JOB_NAME NUM_GPUS --cfg_file CFG --ckpt CKPT [test.py ARGS...]
# One task per GPU (srun python tools/test.py --launcher slurm); every scene is predicted once whatever the count.
# Settings: see tools/_slurm_launch.sh.
exec bash "$(dirname "${BASH_SOURCE[0]}")/_slurm_launch.sh" test.py "$@"
