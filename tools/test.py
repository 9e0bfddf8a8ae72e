#!/usr/bin/env python
"""Evaluate checkpoints with upstream MTR's flags, e.g.

    python tools/test.py --cfg_file cfgs/waymo/mtr_f3_100pct.yaml --ckpt output/.../ckpt/checkpoint_epoch_30.pth
    python tools/test.py --cfg_file ... --eval_all [--ckpt_dir DIR]
    bash tools/dist_test.sh 8 --cfg_file ... --ckpt ...

Writes result.pkl and eval_metrics.json under output/<group>/<tag>/<extra_tag>/eval/; see ``--help``.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))

from mtr_kinematic.engine.commands.test import test_main  # noqa: E402

if __name__ == "__main__":
    sys.exit(test_main())
