"""The kernel switch (``MODEL.KERNELS``): its rules, every CPU fast path behind it, and each path against ``reference``.

- ``cpu`` and ``device`` equal ``reference`` for the 2M config with the base, F3 and F4 decoders: eval outputs (final
  predictions, every decoder layer, dense futures, encoder features), the training loss, every parameter gradient of a
  training step and the BatchNorm statistics, in float64 to 1e-12 and in float32 at the tolerances below;
- under ``reference`` and ``device`` none of the ``cpu`` kernels runs (each is replaced by a function that fails),
  under ``auto`` on CPU tensors each of them does;
- ``MODEL.KERNELS`` (or the environment variable over it) picks the path when the model is built, ``set_kernels`` later;
  every op has its three forms in the registry, the cpu and device ones apart from the reference.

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

from mtr_kinematic.backbone import MotionTransformer, kernels
from mtr_kinematic.backbone.kernels import ENV_VAR, UsesKernels, requested_kernels, resolve_path, set_kernels
from mtr_kinematic.config import ROOT_DIR, cfg_from_list, load_config
from mtr_kinematic.testing import write_random_intention_points
from mtr_kinematic.testing.kernel_paths import assert_matches, model_and_batch, run_model

#: float32 tolerances (measured on this batch: eval <= 6e-7, loss <= 5e-6, gradients <= 5e-4 G; train-mode BatchNorm
#: over the few rows of a small batch amplifies the rounding of random weights in the gradients)
F32_EVAL, F32_LOSS, F32_GRAD = 1e-5, 5e-5, 5e-3
F64 = 1e-12


# ----------------------------------------------------------------------------------------------- the switch
def test_paths_resolve_by_device_and_request():
    assert kernels.KERNELS == ("auto", "cpu", "device", "reference")
    cpu, meta = torch.zeros(1), torch.zeros(1, device="meta")
    assert resolve_path("auto", cpu) == "cpu" and resolve_path("auto", meta) == "device"
    assert resolve_path("auto", "meta") == "device"
    for name in ("reference", "device"):
        assert resolve_path(name, cpu) == resolve_path(name, meta) == name
    assert resolve_path("cpu", cpu) == "cpu"
    with pytest.raises(ValueError, match="CPU tensors only"):
        resolve_path("cpu", meta)
    with pytest.raises(ValueError, match="kernels='fast' is invalid"):
        resolve_path("fast", cpu)


def test_the_environment_overrides_the_config_when_the_model_is_built(tmp_path: Path, monkeypatch):
    """The path is fixed at construction: ``MODEL.KERNELS``, or the environment variable over it; changing the
    environment later changes nothing; :func:`set_kernels` changes every module that runs an op."""
    monkeypatch.delenv(ENV_VAR, raising=False)
    assert requested_kernels() == "auto" and requested_kernels("reference") == "reference"
    model, _ = model_and_batch(tmp_path, kernels_value="reference")
    users = [m for m in model.modules() if isinstance(m, UsesKernels)]
    kinds = {type(m).__name__ for m in users}
    assert {"MotionTransformer", "MTREncoder", "MTRDecoder", "PointNetPolylineEncoder", "Dropout"} <= kinds
    assert {"MultiheadAttentionLocal", "TransformerEncoderLayer", "TransformerDecoderLayer"} <= kinds
    assert {m.kernels for m in users} == {"reference"}
    monkeypatch.setenv(ENV_VAR, "device")
    assert requested_kernels("reference") == "device"
    assert {m.kernels for m in users} == {"reference"}  # built before: unchanged
    built_under_env, _ = model_and_batch(tmp_path, kernels_value="reference")
    assert {m.kernels for m in built_under_env.modules() if isinstance(m, UsesKernels)} == {"device"}
    assert set_kernels(model, "cpu") is model
    assert {m.kernels for m in users} == {"cpu"}


def test_bad_values_name_the_setting(monkeypatch):
    with pytest.raises(
        ValueError, match=r"MODEL.KERNELS='gpu' is invalid; allowed values: auto, cpu, device, reference"
    ):
        kernels.check_kernels("gpu")
    with pytest.raises(ValueError, match=r"set_kernels\(name\)='fast' is invalid"):
        set_kernels(torch.nn.Linear(1, 1), "fast")
    monkeypatch.setenv(ENV_VAR, "cuda")
    with pytest.raises(ValueError, match=f"environment variable {ENV_VAR}='cuda' is invalid"):
        requested_kernels()


def test_every_op_has_its_three_forms_and_the_registry_refuses_a_second():
    forms = kernels.registered_forms()
    assert len(forms) >= 16
    for op, by_path in forms.items():
        assert set(by_path) == set(kernels.PATHS), f"{op}: forms {sorted(by_path)}"
        where = {path: fn.__module__ for path, fn in by_path.items()}
        # cpu and device forms live apart from the reference code, in their own packages (or are the reference)
        assert where["cpu"].startswith("mtr_kinematic.backbone.kernels.cpu.") or by_path["cpu"] is by_path["reference"]
        assert (
            where["device"].startswith("mtr_kinematic.backbone.kernels.device.")
            or by_path["device"] is by_path["reference"]
        )
        assert not where["reference"].startswith("mtr_kinematic.backbone.kernels."), op
    with pytest.raises(ValueError, match="'knn' / 'cpu' is already registered"):
        kernels.register_form("knn", "cpu")(lambda *a: None)
    with pytest.raises(ValueError, match="path must be one of reference, cpu, device"):
        kernels.register_form("knn", "gpu")
    with pytest.raises(KeyError, match="no 'cpu' form of kernel op 'knm'; registered ops: apply_to_valid"):
        kernels.form("knm", "cpu")
    assert kernels.form("knn", "cpu") is forms["knn"]["cpu"]


def test_no_module_holds_kernel_state():
    """Nothing in the backbone keeps the choice at module level: the kernels package has no mutable state but the
    forms' registry (filled at import), and the modules' choice is their own attribute."""
    import mtr_kinematic.backbone.kernels as package

    mutable = {
        name
        for name, value in vars(package).items()
        if not name.startswith("__") and isinstance(value, (list, dict, set)) and name != "_FORMS"
    }
    assert mutable == set()
    a, b = model_and_batch_pair()
    set_kernels(a, "reference")
    assert {m.kernels for m in b.modules() if isinstance(m, UsesKernels)} == {"auto"}


def model_and_batch_pair():
    from mtr_kinematic.backbone.layers import PointNetPolylineEncoder

    return PointNetPolylineEncoder(4, 8), PointNetPolylineEncoder(4, 8)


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
#: The ops the model runs through the registry (the others: the op functions' own, e.g. ``min_waypoint_distance``).
MODEL_OPS = {
    "apply_to_valid",
    "check_rows_have_tokens",
    "dropout",
    "feed_forward",
    "knn",
    "local_attention",
    "nearest_set_to_waypoints",
    "point_stages",
    "polyline_out_mlps",
    "put_rows",
    "relu_dropout",
    "sorted_union",
}


def _cpu_internals():
    """(owner, attribute) of the entry points inside the ``cpu`` forms, where the code that calls them looks them up."""
    from mtr_kinematic.backbone.kernels.cpu import (
        dropout,
        feed_forward,
        knn,
        local_attention,
        point_distance,
        point_mlp,
        polyline,
        rows,
    )

    return [
        (polyline, "fused_point_path"),
        (polyline, "streamed_point_stages"),
        (polyline, "run_mlp"),
        (local_attention._BlockedGather, "apply"),
        (local_attention, "_Layout"),
        (local_attention, "masked_dense_attention"),
        (point_distance, "_ranked"),
        (local_attention, "draw_drop_mask"),
        (feed_forward, "draw_drop_mask"),
        (feed_forward._RecomputedFeedForward, "apply"),
        (feed_forward, "_forward_rows"),
        (rows._PutRows, "apply"),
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


def _refusing(what: str):
    def refuse(*args, **kwargs):
        raise AssertionError(f"{what} ran")

    return refuse


@pytest.mark.parametrize("path", ["reference", "device"])
def test_no_cpu_kernel_runs_on_the_other_paths(path, tmp_path: Path, monkeypatch):
    """A training step (dropout on) and an eval forward with every registered cpu form and every entry point inside
    them replaced by a failing stand-in."""
    model, batch = model_and_batch(tmp_path)
    for op in kernels.registered_forms():
        monkeypatch.setitem(kernels._FORMS, (op, "cpu"), _refusing(f"the cpu form of {op} (kernels {path!r})"))
    for owner, name in _cpu_internals():
        monkeypatch.setattr(owner, name, _refusing(f"cpu kernel {name} (kernels {path!r})"))
    _train_and_eval(set_kernels(model, path), batch)


def test_every_cpu_kernel_runs_on_cpu_tensors_by_default(tmp_path: Path, monkeypatch):
    """The same step under ``auto`` with the cpu forms and their entry points wrapped: each of them is reached (so the
    lists above are the ones the model uses), and the dropout masks are the cpu kernels' own."""
    monkeypatch.delenv(ENV_VAR, raising=False)
    model, batch = model_and_batch(tmp_path)
    calls = {}

    def spy_on(real, key):
        def spy(*args, **kwargs):
            calls[key] = calls.get(key, 0) + 1
            return real(*args, **kwargs)

        return spy

    for op, by_path in kernels.registered_forms().items():
        monkeypatch.setitem(kernels._FORMS, (op, "cpu"), spy_on(by_path["cpu"], f"form {op}"))
    for owner, name in _cpu_internals():
        monkeypatch.setattr(owner, name, spy_on(getattr(owner, name), f"{getattr(owner, '__name__', owner)}.{name}"))
    threads = torch.get_num_threads()
    torch.set_num_threads(max(2, threads))  # the blocked loops spread over the threads
    try:
        _train_and_eval(model, batch)
    finally:
        torch.set_num_threads(threads)
    reached_forms = {key[len("form ") :] for key in calls if key.startswith("form ")}
    assert reached_forms == MODEL_OPS
    expected = {f"{getattr(owner, '__name__', owner)}.{name}" for owner, name in _cpu_internals()}
    assert expected - set(calls) == set(), f"cpu kernels not reached: {sorted(expected - set(calls))}"


def test_config_and_environment_choose_the_path(tmp_path: Path, monkeypatch):
    """``MODEL.KERNELS: reference`` runs no cpu form; the environment variable at construction overrides it."""
    monkeypatch.setenv(ENV_VAR, "cpu")  # the environment wins over MODEL.KERNELS: the cpu point stages run
    model, batch = model_and_batch(tmp_path, kernels_value="reference")
    with monkeypatch.context() as m:
        m.setitem(kernels._FORMS, ("point_stages", "reference"), _refusing("the reference point stages"))
        _train_and_eval(model, batch)
    monkeypatch.delenv(ENV_VAR)
    model, batch = model_and_batch(tmp_path, kernels_value="reference")
    monkeypatch.setitem(kernels._FORMS, ("point_stages", "cpu"), _refusing("the cpu point stages"))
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
    from mtr_kinematic.backbone.kernels.cpu import feed_forward, knn, local_attention, point_distance, point_mlp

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
    set_kernels(model, path)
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


@pytest.mark.parametrize("path", ["cpu", "device"])
def test_the_op_functions_the_model_does_not_call_equal_reference_on_every_path(path):
    """The registered ops outside :data:`MODEL_OPS` (the waypoint distances, the two local-attention products) on
    each path against their reference, in float64: values, index sets and gradients."""
    from mtr_kinematic.backbone.ops import (
        local_attention_values,
        local_attention_weights,
        min_waypoint_distance,
        nearest_to_waypoints,
    )

    g = torch.Generator().manual_seed(5)
    waypoints = torch.randn(2, 5, 8, 2, generator=g, dtype=torch.float64) * 10
    points = torch.randn(2, 30, 2, generator=g, dtype=torch.float64) * 10
    want = min_waypoint_distance(waypoints, points, kernels="reference")
    torch.testing.assert_close(min_waypoint_distance(waypoints, points, kernels=path), want, rtol=1e-12, atol=1e-12)
    dist, idx = nearest_to_waypoints(waypoints, points, 4, kernels=path)
    ref_dist, ref_idx = nearest_to_waypoints(waypoints, points, 4, kernels="reference")
    assert torch.equal(idx.sort(-1).values, ref_idx.sort(-1).values)
    torch.testing.assert_close(dist, ref_dist, rtol=1e-12, atol=1e-12)

    counts = torch.tensor([7, 5])
    batch = torch.tensor([0, 0, 0, 1, 1])
    index_pair = torch.randint(-1, 5, (5, 4), generator=g)
    q = torch.randn(5, 2, 3, generator=g, dtype=torch.float64, requires_grad=True)
    k = torch.randn(12, 2, 3, generator=g, dtype=torch.float64, requires_grad=True)
    v = torch.randn(12, 2, 4, generator=g, dtype=torch.float64, requires_grad=True)
    results = {}
    for name in ("reference", path):
        w = local_attention_weights(q, k, index_pair, batch, counts, kernels=name)
        out = local_attention_values(w.softmax(dim=1), v, index_pair, batch, counts, kernels=name)
        grads = torch.autograd.grad((out * torch.arange(out.numel()).view_as(out)).sum(), (q, k, v))
        results[name] = (w, out, *grads)
    for got, ref in zip(results[path], results["reference"]):
        torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
