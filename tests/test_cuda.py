"""The portable model on CUDA against the CPU float64 reference (skipped without a GPU; ``scripts/gpu_checks.sh``).

The device under test is ``$MTR_KINEMATIC_TEST_DEVICE`` (default ``cuda``); ``scripts/gpu_checks.sh --dry-run`` sets it
to ``cpu`` (with ``MTR_KINEMATIC_KERNELS=device``) so that these tests run, and cannot rot, on any machine.

For the base, F3 and F4 decoders of the 2M config and the ``device`` and ``reference`` kernel paths: a CUDA copy of
the model runs an eval forward and a training step (dropout off) and every output, the loss, every parameter gradient
and the BatchNorm statistics are compared with the same computation on the CPU in float64 with the ``reference``
kernels (the definition; see tests/test_kernels.py for the CPU paths). In float64 on the GPU only the summation order
differs (cuBLAS, atomics in ``index_add_``); in float32 the tolerances are those of the CPU float32 paths, wider for the
gradients (train-mode BatchNorm over a small batch amplifies rounding of random weights). Plus bf16 / fp16 autocast
training steps that stay finite and close to float32.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

import pytest
import torch

from mtr_kinematic.testing.kernel_paths import assert_matches, model_and_batch, run_model

DEVICE = os.environ.get("MTR_KINEMATIC_TEST_DEVICE", "cuda")
pytestmark = pytest.mark.skipif(DEVICE.startswith("cuda") and not torch.cuda.is_available(), reason="no CUDA device")

_REFERENCE: dict = {}


def _cpu_reference(method: str, tmp_path: Path):
    if method not in _REFERENCE:
        model, batch = model_and_batch(tmp_path, method, dropout=0.0)
        _REFERENCE[method] = (model, batch, run_model(model, batch, "reference", device="cpu", dtype=torch.float64))
    return _REFERENCE[method]


#: (eval, loss, gradient / largest gradient entry, buffers) tolerances against the CPU float64 reference
TOLERANCES = {torch.float64: (1e-10, 1e-10, 1e-10, 1e-10), torch.float32: (1e-4, 1e-4, 1e-2, 1e-4)}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("method", ["base", "f3", "f4"])
@pytest.mark.parametrize("path", ["device", "reference"])
def test_cuda_equals_the_cpu_float64_reference(path, method, dtype, tmp_path: Path):
    model, batch, ref = _cpu_reference(method, tmp_path)
    got = run_model(model, batch, path, device=DEVICE, dtype=dtype)
    eval_tol, loss_tol, grad_tol, buffer_tol = TOLERANCES[dtype]
    worst = assert_matches(got, ref, eval_tol=eval_tol, loss_tol=loss_tol, grad_tol=grad_tol, buffer_tol=buffer_tol)
    print(f"\n[{DEVICE} {dtype} {path} {method}] worst: " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))


def test_auto_is_the_device_path_on_cuda(tmp_path: Path, monkeypatch):
    """``MODEL.KERNELS: auto`` picks the device kernels for a CUDA model: no cpu kernel is called (on the CPU the
    dry run forces the device kernels with the environment variable instead)."""
    from mtr_kinematic.backbone import kernels

    model, batch = model_and_batch(tmp_path, "f3")
    for op in kernels.registered_forms():
        monkeypatch.setitem(
            kernels._FORMS, (op, "cpu"), lambda *a, **k: (_ for _ in ()).throw(AssertionError("cpu kernel on CUDA"))
        )
    model = model.to(DEVICE).train()
    assert model.motion_decoder.intention_points_table.device == torch.device(DEVICE)
    loss, _, _ = model(copy.deepcopy(batch))
    loss.backward()
    assert torch.isfinite(loss)


@pytest.mark.parametrize("amp", ["bf16", "fp16"])
def test_cuda_autocast_training_step(amp, tmp_path: Path):
    """bf16 / fp16 autocast (fp16 with the GradScaler): a finite training step, eval close to float32."""
    from mtr_kinematic.backbone import acceleration as acc

    model, batch = model_and_batch(tmp_path, "base")
    model = model.to(DEVICE).eval()
    with torch.no_grad():
        ref = model(copy.deepcopy(batch))["pred_trajs"].float()
        with acc.autocast(amp, DEVICE):
            out = model(copy.deepcopy(batch))["pred_trajs"].float()
    assert ((out - ref).abs().max() / ref.abs().max()).item() < 0.05
    model.train()
    scaler = acc.make_grad_scaler(amp, DEVICE)
    with acc.autocast(amp, DEVICE):
        loss, _, _ = model(copy.deepcopy(batch))
    (scaler.scale(loss) if scaler is not None else loss).backward()
    assert torch.isfinite(loss)
