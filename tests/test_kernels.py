"""The kernel switch (``MODEL.KERNELS``): its rules, every CPU fast path behind it, and each path against ``reference``.

- ``cpu`` and ``device`` equal ``reference`` for the 2M config with the base, F3 and F4 decoders: eval outputs (final
  predictions, every decoder layer, dense futures, encoder features), the training loss, every parameter gradient of a
  training step and the BatchNorm statistics, in float64 to 1e-12 and in float32 at the tolerances below;
- under ``reference`` and ``device`` none of the ``cpu`` kernels runs (each is replaced by a function that fails),
  under ``auto`` on CPU tensors each of them does;
- ``MODEL.KERNELS``, the environment variable and ``use_kernels`` pick the path, in that order of precedence upwards.

Gradients are compared relative to the largest gradient entry of the step (``G``): some gradients are 0 in exact
arithmetic (the cls heads' last bias under a softmax, the first map-decoder layer's self-attention projections, whose
values are all equal) and hold rounding noise only. Dropout is off in the comparisons (the ``cpu`` kernels draw their
masks differently: the same distribution, other bits); a training step with dropout on runs on every path.
"""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from kernel_support import assert_matches, model_and_batch, run_model

from mtr_kinematic.backbone import MotionTransformer, kernels
from mtr_kinematic.backbone.kernels import ENV_VAR, configured_kernels, kernel_path, requested_kernels, use_kernels
from mtr_kinematic.config import ROOT_DIR, cfg_from_list, load_config
from mtr_kinematic.testing import write_random_intention_points

#: float32 tolerances (measured on this batch: eval <= 6e-7, loss <= 5e-6, gradients <= 5e-4 G; train-mode BatchNorm
#: over the few rows of a small batch amplifies the rounding of random weights in the gradients)
F32_EVAL, F32_LOSS, F32_GRAD = 1e-5, 5e-5, 5e-3
F64 = 1e-12


# ----------------------------------------------------------------------------------------------- the switch
def test_paths_resolve_by_device_and_request(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    assert kernels.KERNELS == ("auto", "cpu", "device", "reference")
    cpu, meta = torch.zeros(1), torch.zeros(1, device="meta")
    assert requested_kernels() == "auto"
    assert kernel_path(cpu) == "cpu" and kernel_path(meta) == "device" and kernel_path("meta") == "device"
    for name in ("reference", "device"):
        with use_kernels(name):
            assert kernel_path(cpu) == kernel_path(meta) == name
    with use_kernels("cpu"):
        assert kernel_path(cpu) == "cpu"
        with pytest.raises(ValueError, match="CPU tensors only"):
            kernel_path(meta)
    assert requested_kernels() == "auto"  # restored


def test_precedence_context_over_environment_over_config(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    with configured_kernels("reference"):
        assert requested_kernels() == "reference"
        monkeypatch.setenv(ENV_VAR, "device")
        assert requested_kernels() == "device"
        with use_kernels("cpu"):
            assert requested_kernels() == "cpu"
            with use_kernels("reference"):
                assert requested_kernels() == "reference"
            assert requested_kernels() == "cpu"
        assert requested_kernels() == "device"
    monkeypatch.delenv(ENV_VAR)
    with configured_kernels(None):
        assert requested_kernels() == "auto"


def test_bad_values_name_the_setting(monkeypatch):
    with pytest.raises(
        ValueError, match=r"MODEL.KERNELS='gpu' is invalid; allowed values: auto, cpu, device, reference"
    ):
        kernels.check_kernels("gpu")
    with pytest.raises(ValueError, match="use_kernels"):
        with use_kernels("fast"):
            pass
    monkeypatch.setenv(ENV_VAR, "cuda")
    with pytest.raises(ValueError, match=f"environment variable {ENV_VAR}='cuda' is invalid"):
        requested_kernels()


def test_config_key_is_in_every_config_and_settable(tmp_path: Path):
    cfg = load_config(ROOT_DIR / "cfgs" / "waymo" / "mtr_f3_100pct.yaml")
    assert cfg.MODEL.KERNELS == "auto"
    cfg_from_list(["MODEL.KERNELS", "device"], cfg)
    assert cfg.MODEL.KERNELS == "device"
    cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = str(write_random_intention_points(tmp_path / "ip.pkl"))
    cfg.MODEL.KERNELS = "fast"
    with pytest.raises(ValueError, match="MODEL.KERNELS='fast'"):
        MotionTransformer(cfg.MODEL)


# ------------------------------------------------------------------------------------------ the cpu kernels
def _cpu_only_functions():
    """(owner, attribute) of every entry point of the ``cpu`` kernels, where the code that calls it looks it up."""
    from mtr_kinematic.backbone.layers import attention, dropout, feed_forward, masked_rows, point_mlp, polyline_encoder
    from mtr_kinematic.backbone.ops import knn, local_attention, point_distance

    return [
        (polyline_encoder, "fused_point_path"),
        (polyline_encoder, "streamed_point_stages"),
        (polyline_encoder, "run_mlp"),
        (knn, "_knn_padded"),
        (local_attention._BlockedGather, "apply"),
        (local_attention, "_Layout"),
        (attention, "masked_dense_attention"),
        (point_distance, "_ranked"),
        (dropout, "draw_drop_mask"),
        (attention, "draw_drop_mask"),
        (feed_forward, "draw_drop_mask"),
        (feed_forward._RecomputedFeedForward, "apply"),
        (feed_forward, "_forward_rows"),
        (masked_rows._PutRows, "apply"),
        (knn, "spread_blocks"),
        (local_attention, "spread_blocks"),
        (point_distance, "spread_blocks"),
        (point_mlp, "spread_blocks"),
        (dropout, "spread_blocks"),
        (dropout, "masked_scale"),
        (feed_forward, "masked_scale"),
        (local_attention, "masked_scale"),
    ]


def _train_and_eval(model: MotionTransformer, batch: dict) -> None:
    model.train()
    loss, _, _ = model(copy.deepcopy(batch))
    loss.backward()
    assert torch.isfinite(loss)
    model.eval()
    with torch.no_grad():
        assert torch.isfinite(model(copy.deepcopy(batch))["pred_trajs"]).all()


@pytest.mark.parametrize("path", ["reference", "device"])
def test_no_cpu_kernel_runs_on_the_other_paths(path, tmp_path: Path, monkeypatch):
    """A training step (dropout on) and an eval forward with every cpu kernel replaced by a failing stand-in."""
    model, batch = model_and_batch(tmp_path)
    for owner, name in _cpu_only_functions():

        def refuse(*args, _name=name, **kwargs):
            raise AssertionError(f"cpu kernel {_name} ran under kernels {path!r}")

        monkeypatch.setattr(owner, name, refuse)
    with use_kernels(path):
        _train_and_eval(model, batch)


def test_every_cpu_kernel_runs_on_cpu_tensors_by_default(tmp_path: Path, monkeypatch):
    """The same step under ``auto`` with the cpu kernels wrapped: each of them is reached (so the list above is
    the one the model uses), and the dropout masks are the cpu kernels' own."""
    monkeypatch.delenv(ENV_VAR, raising=False)
    model, batch = model_and_batch(tmp_path)
    calls = {}
    for owner, name in _cpu_only_functions():
        real = getattr(owner, name)

        def spy(*args, _real=real, _key=f"{getattr(owner, '__name__', owner)}.{name}", **kwargs):  # noqa: B008
            calls[_key] = calls.get(_key, 0) + 1
            return _real(*args, **kwargs)

        monkeypatch.setattr(owner, name, spy)
    threads = torch.get_num_threads()
    torch.set_num_threads(max(2, threads))  # the blocked loops spread over the threads
    try:
        _train_and_eval(model, batch)
    finally:
        torch.set_num_threads(threads)
    expected = {f"{getattr(owner, '__name__', owner)}.{name}" for owner, name in _cpu_only_functions()}
    assert expected - set(calls) == set(), f"cpu kernels not reached: {sorted(expected - set(calls))}"


def test_config_and_environment_choose_the_path(tmp_path: Path, monkeypatch):
    """``MODEL.KERNELS: reference`` runs no cpu kernel; the environment variable overrides the config."""
    monkeypatch.delenv(ENV_VAR, raising=False)
    model, batch = model_and_batch(tmp_path, kernels_value="reference")
    with monkeypatch.context() as m:
        m.setattr(
            model.context_encoder.map_polyline_encoder.__class__,
            "_point_stages_plain",
            lambda *a, **k: (_ for _ in ()).throw(AssertionError("reference point stages ran")),
        )
        m.setenv(ENV_VAR, "cpu")  # the environment wins over MODEL.KERNELS: the cpu point stages run
        _train_and_eval(model, batch)
    from mtr_kinematic.backbone.layers import polyline_encoder

    monkeypatch.setattr(
        polyline_encoder,
        "fused_point_path",
        lambda *a, **k: (_ for _ in ()).throw(AssertionError("cpu point stages ran")),
    )
    monkeypatch.setattr(
        polyline_encoder,
        "streamed_point_stages",
        lambda *a, **k: (_ for _ in ()).throw(AssertionError("cpu point stages ran")),
    )
    _train_and_eval(model, batch)  # MODEL.KERNELS: reference


# -------------------------------------------------------------------------- every path against reference
_REFERENCE: dict = {}


def _reference(method: str, dtype: torch.dtype, tmp_path: Path):
    """The model, batch and reference result of ``method`` in ``dtype`` (dropout off), computed once per session."""
    key = (method, dtype)
    if key not in _REFERENCE:
        model, batch = model_and_batch(tmp_path, method, dropout=0.0)
        _REFERENCE[key] = (model, batch, run_model(model, batch, "reference", dtype=dtype))
    return _REFERENCE[key]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("method", ["base", "f3", "f4"])
@pytest.mark.parametrize("path", ["cpu", "device"])
def test_path_equals_reference(path, method, dtype, tmp_path: Path):
    model, batch, ref = _reference(method, dtype, tmp_path)
    got = run_model(model, batch, path, dtype=dtype)
    if dtype == torch.float64:
        assert_matches(got, ref, eval_tol=F64, loss_tol=F64, grad_tol=F64, buffer_tol=F64)
    else:
        assert_matches(got, ref, eval_tol=F32_EVAL, loss_tol=F32_LOSS, grad_tol=F32_GRAD, buffer_tol=F32_EVAL)


def test_cpu_kernels_in_many_blocks_equal_reference(tmp_path: Path, monkeypatch):
    """The cpu kernels' cache-sized blocks and thread parts, made tiny so that every loop runs many trips in the
    whole model: still the reference numbers (float64, base decoder)."""
    from mtr_kinematic.backbone.layers import feed_forward, point_mlp
    from mtr_kinematic.backbone.ops import knn, local_attention, point_distance

    model, batch, ref = _reference("base", torch.float64, tmp_path)
    for owner, name, value in (
        (knn, "_BLOCK_ELEMS", 512),
        (local_attention, "_GATHER_BLOCK_ELEMS", 4096),
        (point_distance, "_BLOCK_ELEMS", 256),
        (point_mlp, "CHUNK_ROWS", 64),
        (feed_forward, "CHUNK_ROWS", 16),
    ):
        monkeypatch.setattr(owner, name, value)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        got = run_model(model, batch, "cpu")
    finally:
        torch.set_num_threads(threads)
    assert_matches(got, ref, eval_tol=F64, loss_tol=F64, grad_tol=F64, buffer_tol=F64)


@pytest.mark.parametrize("path", ["cpu", "reference", "device"])
def test_training_step_with_dropout_runs_on_every_path(path, tmp_path: Path):
    model, batch = model_and_batch(tmp_path, "f3", dropout=0.1)
    with use_kernels(path):
        model.train()
        torch.manual_seed(1)
        loss_a, _, _ = model(copy.deepcopy(batch))
        torch.manual_seed(1)
        loss_b, _, _ = model(copy.deepcopy(batch))
        loss_a.backward()
    assert torch.isfinite(loss_a) and loss_a.item() == loss_b.item()  # the same masks for the same seed
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_launchers_refuse_bad_kernel_settings_in_one_line(capsys, monkeypatch):
    from mtr_kinematic.engine.commands.test import test_main
    from mtr_kinematic.engine.commands.train import train_main

    cfg_file = str(ROOT_DIR / "cfgs" / "waymo" / "mtr_f3_100pct.yaml")
    monkeypatch.delenv(ENV_VAR, raising=False)
    assert train_main(["--cfg_file", cfg_file, "--set", "MODEL.KERNELS", "gpu"]) == 2
    assert "MODEL.KERNELS='gpu' is invalid; allowed values: auto, cpu, device, reference" in capsys.readouterr().err
    monkeypatch.setenv(ENV_VAR, "fast")
    assert test_main(["--cfg_file", cfg_file, "--ckpt", cfg_file]) == 2
    assert f"environment variable {ENV_VAR}='fast' is invalid" in capsys.readouterr().err
    monkeypatch.setenv(ENV_VAR, "cpu")
    assert train_main(["--cfg_file", cfg_file, "--device", "cuda"]) == 2
    assert "runs CPU tensors only, but --device cuda" in capsys.readouterr().err
