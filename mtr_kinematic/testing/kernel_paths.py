"""Helpers of the kernel-path tests (tests/test_kernels.py, tests/test_cuda.py): one model run per path, compared.

:func:`run_model` returns everything that is compared: the eval outputs (final predictions, every decoder layer,
dense futures, encoder features), the training loss and ``tb_dict``, every parameter gradient and the floating
buffers (BatchNorm statistics) after one training step. :func:`assert_matches` compares two such results: outputs
relative to their own largest entry, gradients relative to the largest gradient entry of the step (some gradients
are 0 in exact arithmetic and hold rounding noise only).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Dict, Tuple

import torch

from mtr_kinematic.backbone import MotionTransformer
from mtr_kinematic.backbone.kernels import set_kernels
from mtr_kinematic.config import ROOT_DIR, load_config
from mtr_kinematic.testing import make_random_batch, write_random_intention_points


def model_and_batch(
    tmp_path: Path, method: str = "base", dropout: float = 0.1, kernels_value: str = "auto"
) -> Tuple[MotionTransformer, dict]:
    """The 2M config's model with the ``method`` decoder (``cfgs/waymo/mtr_{method}_100pct.yaml``), random intention
    points and weights (seed 0), and a small random batch (2 scenes, 3 centre rows, 12 agents, 40 polylines)."""
    cfg = load_config(ROOT_DIR / "cfgs" / "waymo" / f"mtr_{method}_100pct.yaml").MODEL
    cfg.MOTION_DECODER.INTENTION_POINTS_FILE = str(write_random_intention_points(tmp_path / "ip.pkl"))
    cfg.CONTEXT_ENCODER.DROPOUT_OF_ATTN = cfg.MOTION_DECODER.DROPOUT_OF_ATTN = dropout
    cfg.KERNELS = kernels_value
    torch.manual_seed(0)
    batch = make_random_batch(num_scenes=2, centers_per_scene=(2, 1), num_objects=12, num_polylines=40, seed=3)
    return MotionTransformer(cfg), batch


def run_model(
    model: MotionTransformer, batch: dict, path: str, device: str = "cpu", dtype: torch.dtype = torch.float64
) -> Dict[str, Any]:
    """A copy of ``model`` on ``device`` in ``dtype`` on the kernels ``path`` (:func:`set_kernels`): an eval forward,
    then one training step; results on the CPU (the batch stays on the CPU, as a DataLoader gives it)."""
    model = set_kernels(copy.deepcopy(model).to(device=device, dtype=dtype), path)
    model.eval()
    with torch.no_grad():
        out = model(copy.deepcopy(batch))
    ret = model.motion_decoder.forward_ret_dict
    result: Dict[str, Any] = {
        f"eval {k}": out[k].detach().cpu()
        for k in ("pred_trajs", "pred_scores", "obj_feature", "map_feature", "center_objects_feature")
    }
    result["eval pred_dense_trajs"] = ret["pred_dense_trajs"].detach().cpu()
    for layer, (scores, trajs) in enumerate(ret["pred_list"]):
        result[f"eval layer {layer} scores"] = scores.detach().cpu()
        result[f"eval layer {layer} trajs"] = trajs.detach().cpu()
    model.train()
    loss, tb_dict, _ = model(copy.deepcopy(batch))
    loss.backward()
    result["loss"] = loss.detach().cpu()
    result["tb"] = tb_dict
    result["grads"] = {n: p.grad.detach().cpu() for n, p in model.named_parameters() if p.grad is not None}
    result["buffers"] = {n: b.detach().cpu() for n, b in model.named_buffers() if b.is_floating_point()}
    return result


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b| (in float64)."""
    a, b = a.double(), b.double()
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-300)).item()


def assert_matches(
    got: Dict[str, Any], ref: Dict[str, Any], eval_tol: float, loss_tol: float, grad_tol: float, buffer_tol: float
) -> Dict[str, float]:
    """Assert ``got`` matches ``ref`` at the tolerances; returns the worst error of each kind."""
    worst = {"eval": 0.0, "loss": rel(got["loss"], ref["loss"]), "grad": 0.0, "buffers": 0.0}
    for key in [k for k in ref if k.startswith("eval")]:
        err = rel(got[key], ref[key])
        worst["eval"] = max(worst["eval"], err)
        assert err <= eval_tol, f"{key}: relative error {err:.2e} > {eval_tol:.0e}"
    assert worst["loss"] <= loss_tol, f"loss: relative error {worst['loss']:.2e} > {loss_tol:.0e}"
    assert set(got["tb"]) == set(ref["tb"])
    assert set(got["grads"]) == set(ref["grads"])  # all but the unused ca_qpos_proj of layers > 0 (as upstream)
    scale = max(g.abs().max().item() for g in ref["grads"].values())
    for name, g in ref["grads"].items():
        err = (got["grads"][name].double() - g.double()).abs().max().item() / scale
        worst["grad"] = max(worst["grad"], err)
        assert err <= grad_tol, f"gradient of {name}: {err:.2e} of the largest gradient entry > {grad_tol:.0e}"
    for name, b in ref["buffers"].items():
        err = rel(got["buffers"][name], b)
        worst["buffers"] = max(worst["buffers"], err)
        assert err <= buffer_tol, f"buffer {name}: relative error {err:.2e} > {buffer_tol:.0e}"
    return worst
