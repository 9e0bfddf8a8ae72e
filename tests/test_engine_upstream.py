"""The engine with upstream MTR's model (``--backend upstream``) and checkpoints in both directions.

Needs MTR_ROOT (an upstream work tree); upstream's compiled ops are replaced by the test harness's
pure-torch stand-ins, and ``.cuda()`` is a no-op inside the harness.
"""

from __future__ import annotations

import importlib.util
import logging
import math

import pytest
import torch

from mtr_kinematic.engine import checkpoint as ck
from mtr_kinematic.engine.commands.train import train_main
from mtr_kinematic.testing.launchers import load_ckpt, make_workspace, run_dir, train_args
from mtr_kinematic.testing.upstream import import_upstream_mtr

pytestmark = pytest.mark.upstream


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return make_workspace(tmp_path_factory.mktemp("ws_up"), num_train=2, num_val=1)


def _upstream_train_utils(mtr_root):
    spec = importlib.util.spec_from_file_location(
        "mtr_upstream_train_utils", mtr_root / "tools" / "train_utils" / "train_utils.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_train_py_backend_upstream_and_checkpoints_both_ways(mtr_root, ws, tmp_path, monkeypatch):
    monkeypatch.setenv("MTR_ROOT", str(mtr_root))
    args = train_args(
        ws,
        tmp_path,
        "up",
        "--backend",
        "upstream",
        "--batch_size",
        "2",
        "--epochs",
        "1",
        "--not_eval_with_train",
        "--seed",
        "1",
        "--ckpt_save_interval",
        "1",
    )
    with import_upstream_mtr(mtr_root, ws.intention_points) as up:
        seen = []
        assert train_main(args, hook=lambda s: seen.append(s.last_losses["loss"])) == 0
        assert len(seen) == 1 and math.isfinite(seen[0])  # one iteration (2 scenes, batch 2)
        ours = run_dir(tmp_path, "up") / "ckpt" / "checkpoint_epoch_1.pth"
        assert load_ckpt(ours)["it"] == 1

        from mtr_kinematic.config import load_config

        cfg = load_config(run_dir(tmp_path, "up") / "config_merged.yaml")
        model = up.MotionTransformer(cfg.MODEL)
        assert type(model.motion_decoder).__name__ == "KinematicMTRDecoder"
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        # upstream's own loader reads our checkpoint (strict model state, optimizer state)
        it, epoch = model.load_params_with_optimizer(
            str(ours), to_cpu=True, optimizer=opt, logger=logging.getLogger("upstream")
        )
        assert (it, epoch) == (1, 1)
        state = load_ckpt(ours)["model_state"]
        assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())

        # and we read upstream's checkpoints: upstream's checkpoint_state/save_checkpoint, then resume from it
        tu = _upstream_train_utils(mtr_root)
        tu.save_checkpoint(tu.checkpoint_state(model, opt, 1, 1), filename=str(tmp_path / "upstream_written"))
        assert ck.load_params_with_optimizer(model, tmp_path / "upstream_written.pth", opt)[:2] == (1, 1)
        resumed = []
        assert (
            train_main(
                train_args(
                    ws,
                    tmp_path,
                    "up2",
                    "--backend",
                    "upstream",
                    "--batch_size",
                    "2",
                    "--epochs",
                    "2",
                    "--not_eval_with_train",
                    "--ckpt",
                    str(tmp_path / "upstream_written.pth"),
                ),
                hook=lambda s: resumed.append(s.accumulated_iter),
            )
            == 0
        )
        assert resumed == [2]  # epoch 2 only
