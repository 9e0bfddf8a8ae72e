#!/usr/bin/env python
"""Train a model with upstream MTR's flags, e.g.

    python tools/train.py --cfg_file cfgs/waymo/mtr_f3_100pct.yaml [--batch_size 10] [--epochs 30] [--set KEY VALUE ...]
    bash tools/dist_train.sh 8 --cfg_file cfgs/waymo/mtr_f3_100pct.yaml

Outputs go to output/<group>/<tag>/<extra_tag>/ under the repository root; see ``--help`` and the README.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))

from mtr_kinematic.engine.commands.train import train_main  # noqa: E402

if __name__ == "__main__":
    sys.exit(train_main())
