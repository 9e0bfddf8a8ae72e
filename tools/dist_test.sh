#!/usr/bin/env bash
# Data-parallel evaluation through torchrun; every scene is predicted exactly once whatever the count:
#   bash tools/dist_test.sh NUM_PROCESSES --cfg_file CFG --ckpt CKPT [test.py ARGS...]
exec bash "$(dirname "${BASH_SOURCE[0]}")/_dist_launch.sh" test.py "$@"
