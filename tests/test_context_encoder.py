"""MTREncoder: parameter counts, forward/backward, local vs global paths, validation, upstream parity."""

from __future__ import annotations

import copy
import json
import sys
import types
from pathlib import Path

import pytest
import torch
from easydict import EasyDict

from mtr_kinematic.backbone.context_encoder import ENCODER_CONFIG_KEYS, MTREncoder
from mtr_kinematic.backbone.kernels import set_kernels
from mtr_kinematic.testing import make_random_batch

FIXTURES = Path(__file__).resolve().parent / "fixtures"

FULL = dict(
    NAME="MTREncoder",
    NUM_OF_ATTN_NEIGHBORS=16,
    NUM_INPUT_ATTR_AGENT=29,
    NUM_INPUT_ATTR_MAP=9,
    NUM_CHANNEL_IN_MLP_AGENT=256,
    NUM_CHANNEL_IN_MLP_MAP=64,
    NUM_LAYER_IN_MLP_AGENT=3,
    NUM_LAYER_IN_MLP_MAP=5,
    NUM_LAYER_IN_PRE_MLP_MAP=3,
    D_MODEL=256,
    NUM_ATTN_LAYERS=6,
    NUM_ATTN_HEAD=8,
    DROPOUT_OF_ATTN=0.1,
    USE_LOCAL_ATTN=True,
)
SMALL_2M = dict(FULL, D_MODEL=128, NUM_ATTN_LAYERS=2, NUM_ATTN_HEAD=2, NUM_CHANNEL_IN_MLP_AGENT=128)
CONFIGS = {"full": (FULL, 5_118_464), "2M": (SMALL_2M, 517_504)}
OUT_KEYS = ("center_objects_feature", "obj_feature", "map_feature", "obj_mask", "map_mask", "obj_pos", "map_pos")


def cfg(base, **overrides):
    return EasyDict(dict(base, **overrides))


def small_batch(seed=0, **kw):
    kw.setdefault("num_objects", 10)
    kw.setdefault("num_polylines", 24)
    kw.setdefault("num_points", 6)
    return make_random_batch(num_scenes=2, centers_per_scene=(2, 1), seed=seed, **kw)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_parameter_count_is_exact(name):
    config, expected = CONFIGS[name]
    assert sum(p.numel() for p in MTREncoder(cfg(config)).parameters()) == expected


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_forward_backward_contract(name):
    config, _ = CONFIGS[name]
    torch.manual_seed(0)
    enc = MTREncoder(cfg(config)).train()
    batch = small_batch()
    inp = batch["input_dict"]
    out = enc(batch)
    n, a = inp["obj_trajs"].shape[:2]
    p = inp["map_polylines"].shape[1]
    d = config["D_MODEL"]
    assert out["obj_feature"].shape == (n, a, d) and out["map_feature"].shape == (n, p, d)
    assert out["center_objects_feature"].shape == (n, d)
    torch.testing.assert_close(
        out["center_objects_feature"], out["obj_feature"][torch.arange(n), inp["track_index_to_predict"]]
    )
    torch.testing.assert_close(out["obj_mask"], inp["obj_trajs_mask"].any(-1))
    torch.testing.assert_close(out["map_mask"], inp["map_polylines_mask"].any(-1))
    assert (out["obj_feature"][~out["obj_mask"]] == 0).all() and (out["map_feature"][~out["map_mask"]] == 0).all()
    assert (~out["obj_mask"]).any() and (~out["map_mask"]).any()  # the batch really has padding
    loss = out["obj_feature"].pow(2).mean() + out["map_feature"].pow(2).mean()
    loss.backward()
    for pname, prm in enc.named_parameters():
        assert prm.grad is not None and torch.isfinite(prm.grad).all(), pname
        assert prm.grad.abs().sum() > 0, pname


def test_local_attention_with_k_covering_every_token_equals_global_attention():
    """With k >= tokens per sample the kNN lists every token (-1 padded), so local == dense attention.

    The two variants have the same state_dict keys, so one set of weights serves both.
    """
    torch.manual_seed(0)
    batch = small_batch(num_objects=6, num_polylines=10)
    tokens = batch["input_dict"]["obj_trajs"].shape[1] + batch["input_dict"]["map_polylines"].shape[1]
    local = MTREncoder(cfg(SMALL_2M, NUM_OF_ATTN_NEIGHBORS=tokens + 3)).eval()
    dense = MTREncoder(cfg(SMALL_2M, USE_LOCAL_ATTN=False)).eval()
    dense.load_state_dict(local.state_dict(), strict=True)
    with torch.no_grad():
        a = local(copy.deepcopy(batch))
        b = dense(copy.deepcopy(batch))
    for k in ("obj_feature", "map_feature", "center_objects_feature"):
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)
    # and a small k really restricts the attention
    narrow = MTREncoder(cfg(SMALL_2M, NUM_OF_ATTN_NEIGHBORS=2)).eval()
    narrow.load_state_dict(local.state_dict())
    with torch.no_grad():
        c = narrow(copy.deepcopy(batch))
    assert (c["map_feature"] - a["map_feature"]).abs().max() > 1e-3


def test_permuting_agents_permutes_features():
    torch.manual_seed(0)
    enc = MTREncoder(cfg(SMALL_2M)).eval()
    batch = small_batch()
    inp = batch["input_dict"]
    perm = torch.randperm(inp["obj_trajs"].shape[1])
    pb = copy.deepcopy(batch)
    for k in ("obj_trajs", "obj_trajs_mask", "obj_trajs_last_pos"):
        pb["input_dict"][k] = inp[k][:, perm]
    pb["input_dict"]["track_index_to_predict"] = torch.argsort(perm)[inp["track_index_to_predict"]]
    with torch.no_grad():
        a, b = enc(copy.deepcopy(batch)), enc(pb)
    torch.testing.assert_close(b["obj_feature"], a["obj_feature"][:, perm], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(b["center_objects_feature"], a["center_objects_feature"], rtol=1e-4, atol=1e-5)


def test_inputs_follow_the_model_dtype_and_device():
    enc = MTREncoder(cfg(SMALL_2M)).double().eval()
    out = enc(small_batch())  # float32 CPU inputs are moved/cast to the parameters
    assert out["obj_feature"].dtype == torch.float64
    assert out["obj_feature"].device == next(enc.parameters()).device


@pytest.mark.parametrize("kernel", ["gather", "dense", "auto"])
def test_local_attention_kernels_agree(kernel):
    torch.manual_seed(0)
    ref = MTREncoder(cfg(SMALL_2M, LOCAL_ATTN_KERNEL="gather")).eval()
    other = MTREncoder(cfg(SMALL_2M, LOCAL_ATTN_KERNEL=kernel)).eval()
    other.load_state_dict(ref.state_dict())
    batch = small_batch()
    with torch.no_grad():
        torch.testing.assert_close(
            other(copy.deepcopy(batch))["obj_feature"], ref(copy.deepcopy(batch))["obj_feature"], rtol=1e-4, atol=1e-5
        )


@pytest.mark.parametrize(
    "overrides, exc, match",
    [
        ({"NUM_ATTN_HEADS": 8}, KeyError, "unknown key.*NUM_ATTN_HEADS"),
        ({"D_MODEL": None}, ValueError, "D_MODEL must be a positive integer"),
        ({"NUM_ATTN_HEAD": 3}, ValueError, "D_MODEL=256 must be a multiple of NUM_ATTN_HEAD=3"),
        ({"USE_LOCAL_ATTN": "yes"}, TypeError, "USE_LOCAL_ATTN must be true or false"),
        ({"DROPOUT_OF_ATTN": 1.5}, ValueError, "DROPOUT_OF_ATTN"),
        ({"NUM_LAYER_IN_PRE_MLP_MAP": 5}, ValueError, "NUM_LAYER_IN_PRE_MLP_MAP=5 must be smaller"),
        ({"NUM_OF_ATTN_NEIGHBORS": 0}, ValueError, "NUM_OF_ATTN_NEIGHBORS"),
        ({"LOCAL_ATTN_KERNEL": "cuda"}, ValueError, "LOCAL_ATTN_KERNEL"),
    ],
)
def test_config_errors_name_the_key(overrides, exc, match):
    with pytest.raises(exc, match=match):
        MTREncoder(cfg(FULL, **overrides))


def test_config_missing_keys_and_defaults():
    c = dict(FULL)
    del c["D_MODEL"]
    with pytest.raises(KeyError, match="D_MODEL"):
        MTREncoder(EasyDict(c))
    c = dict(SMALL_2M)
    del c["NUM_OF_ATTN_NEIGHBORS"]
    with pytest.raises(KeyError, match="NUM_OF_ATTN_NEIGHBORS is required"):
        MTREncoder(EasyDict(c))
    for k in ("USE_LOCAL_ATTN", "NUM_OF_ATTN_NEIGHBORS", "DROPOUT_OF_ATTN"):
        c.pop(k, None)
    enc = MTREncoder(EasyDict(c))  # upstream defaults: global attention, dropout 0.1
    assert not enc.use_local_attn and enc.self_attn_layers[0].dropout.p == 0.1
    assert set(FULL) <= set(ENCODER_CONFIG_KEYS)


def test_input_errors_name_the_field():
    enc = MTREncoder(cfg(SMALL_2M))
    batch = small_batch()
    bad = copy.deepcopy(batch)
    bad["input_dict"]["obj_trajs_mask"] = bad["input_dict"]["obj_trajs_mask"].float()
    with pytest.raises(TypeError, match="obj_trajs_mask"):
        enc(bad)
    bad = copy.deepcopy(batch)
    bad["input_dict"]["map_polylines"] = bad["input_dict"]["map_polylines"][..., :7]
    with pytest.raises(ValueError, match="map_polylines.*NUM_INPUT_ATTR_MAP"):
        enc(bad)
    bad = copy.deepcopy(batch)
    del bad["input_dict"]["map_polylines_center"]
    with pytest.raises(KeyError, match="map_polylines_center"):
        enc(bad)
    bad = copy.deepcopy(batch)
    bad["input_dict"]["obj_trajs_mask"][0] = False
    bad["input_dict"]["map_polylines_mask"][0] = False
    with pytest.raises(ValueError, match=r"rows \[0\] have no valid"):
        enc(bad)
    with pytest.raises(RuntimeError, match="have no valid"):  # a device assert, no sync
        set_kernels(enc, "device")(bad)


@pytest.mark.parametrize("name, stem", [("full", "full"), ("2M", "2m")])
def test_state_dict_matches_upstream_manifest(name, stem):
    """Keys and shapes equal upstream's (manifest of upstream's own model); built from its own config."""
    manifest = FIXTURES / f"upstream_manifest_{stem}.json"
    if not manifest.is_file():
        pytest.skip(f"{manifest.name} not present")
    data = json.loads(manifest.read_text())
    prefix = "context_encoder."
    expected = {k[len(prefix) :]: tuple(v) for k, v in data["state_dict"].items() if k.startswith(prefix)}
    enc = MTREncoder(EasyDict(data["model_config"]["CONTEXT_ENCODER"]))
    assert {k: tuple(v.shape) for k, v in enc.state_dict().items()} == expected
    assert sum(p.numel() for p in enc.parameters()) == data["num_parameters"]["context_encoder"]
    assert data["num_parameters"]["context_encoder"] == CONFIGS[name][1]


# ----------------------------------------------------------------------------- upstream (MTR_ROOT)
def _ref_knn(xyz, query_xyz, batch_idxs, offsets, k):
    """Reference stand-in for knn_cuda: per sample, argsort of 3-D squared distances, -1 padded."""
    out = torch.full((xyz.shape[0], k), -1, dtype=torch.int32)
    for b in range(offsets.numel() - 1):
        rows = (batch_idxs == b).nonzero().flatten()
        base = query_xyz[int(offsets[b]) : int(offsets[b + 1])]
        d = ((xyz[rows][:, None, :] - base[None, :, :]) ** 2).sum(-1)
        order = torch.argsort(d, dim=1)[:, :k]
        out[rows, : order.shape[1]] = order.int()
    return out


def _ref_offsets(key_batch_cnt, index_pair_batch, index_pair):
    starts = torch.cumsum(key_batch_cnt.long(), 0) - key_batch_cnt.long()
    absolute = starts[index_pair_batch.long()][:, None] + index_pair.long()
    valid = index_pair >= 0
    return torch.where(valid, absolute, torch.zeros_like(absolute)), valid


def _ref_attn_weight(query_batch_cnt, key_batch_cnt, index_pair_batch, index_pair, q, k):
    idx, valid = _ref_offsets(key_batch_cnt, index_pair_batch, index_pair)
    w = (q[:, None] * k[idx]).sum(-1)
    return w * valid[..., None]


def _ref_attn_value(query_batch_cnt, key_batch_cnt, index_pair_batch, index_pair, w, v):
    idx, valid = _ref_offsets(key_batch_cnt, index_pair_batch, index_pair)
    w = torch.where(valid[..., None], w, torch.zeros_like(w))
    return (w[..., None] * v[idx]).sum(1)


@pytest.fixture
def upstream_encoder_module(mtr_root, monkeypatch):
    """Upstream's mtr_encoder module on CPU: compiled ops replaced by the references above."""
    for name in ("mtr.ops.knn.knn_cuda", "mtr.ops.attention.attention_cuda"):
        if name not in sys.modules:
            monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    monkeypatch.syspath_prepend(str(mtr_root))
    from mtr.models.context_encoder import mtr_encoder
    from mtr.ops.attention import attention_utils_v2
    from mtr.ops.knn import knn_utils

    monkeypatch.setattr(knn_utils, "knn_batch_mlogk", _ref_knn)
    monkeypatch.setattr(attention_utils_v2, "attention_weight_computation", _ref_attn_weight)
    monkeypatch.setattr(attention_utils_v2, "attention_value_computation", _ref_attn_value)
    monkeypatch.setattr(torch.Tensor, "cuda", lambda self, *a, **k: self)
    return mtr_encoder


@pytest.mark.upstream
@pytest.mark.parametrize("name", ["2M", pytest.param("full", marks=pytest.mark.slow)])
def test_state_dict_and_outputs_match_upstream(upstream_encoder_module, name):
    config = cfg(CONFIGS[name][0], DROPOUT_OF_ATTN=0.0)
    torch.manual_seed(0)
    theirs = upstream_encoder_module.MTREncoder(config)
    ours = MTREncoder(config)
    assert {k: v.shape for k, v in ours.state_dict().items()} == {k: v.shape for k, v in theirs.state_dict().items()}
    theirs.load_state_dict(ours.state_dict(), strict=True)
    batch = small_batch(seed=3)
    for mode in ("eval", "train"):
        getattr(ours, mode)()
        getattr(theirs, mode)()
        a, b = ours(copy.deepcopy(batch)), theirs(copy.deepcopy(batch))
        for k in OUT_KEYS:
            torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=f"{mode} {k}")
        ga = torch.autograd.grad(a["obj_feature"].sum() + a["map_feature"].sum(), list(ours.parameters()))
        gb = torch.autograd.grad(b["obj_feature"].sum() + b["map_feature"].sum(), list(theirs.parameters()))
        for (pname, _), x, y in zip(ours.named_parameters(), ga, gb):
            torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-4, msg=f"{mode} grad {pname}")


def _dense_polyline_reference(enc, polylines, mask):
    """The PointNet encoder as upstream writes it: zero-filled dense layouts, MLPs on ``x[mask]``, concat, max."""

    def on_valid(mlp, x, m):
        out = x.new_zeros(*m.shape, [l for l in mlp if isinstance(l, torch.nn.Linear)][-1].out_features)
        out[m] = mlp(x[m])
        return out

    n = polylines.shape[2]
    feat = on_valid(enc.pre_mlps, polylines, mask)
    pooled = feat.max(dim=2).values
    feat = on_valid(enc.mlps, torch.cat([feat, pooled[:, :, None].expand(-1, -1, n, -1)], dim=-1), mask)
    poly = feat.max(dim=2).values
    return poly if enc.out_mlps is None else on_valid(enc.out_mlps, poly, mask.any(dim=-1))


@pytest.mark.parametrize("train", [True, False])
def test_compact_polyline_encoder_equals_the_dense_formulation(train, kernels="auto"):
    """The compact-layout encoder (valid points only, split first post-pooling Linear, segment max) gives the
    dense zero-filled formulation's output and gradients in float64, BatchNorm statistics included, with
    partly valid polylines, polylines without a valid point and a row without any."""
    from mtr_kinematic.backbone.layers import PointNetPolylineEncoder

    torch.manual_seed(0)
    enc = PointNetPolylineEncoder(in_channels=5, hidden_dim=8, num_layers=4, num_pre_layers=2, out_channels=6).double()
    set_kernels(enc, kernels)
    ref = copy.deepcopy(enc)
    enc.train(train), ref.train(train)
    polylines = torch.randn(3, 7, 5, 5, dtype=torch.float64)
    mask = torch.rand(3, 7, 5) < 0.6
    mask[1, 2] = False  # a polyline without points
    mask[2] = False  # a row without any
    mask[0, 0] = True
    x1, x2 = polylines.clone().requires_grad_(), polylines.clone().requires_grad_()
    out, want = enc(x1, mask), _dense_polyline_reference(ref, x2, mask)
    torch.testing.assert_close(out, want, rtol=1e-12, atol=1e-12)
    assert (out[2] == 0).all() and (out[1, 2] == 0).all()
    g = torch.randn_like(out)
    (out * g).sum().backward()
    (want * g).sum().backward()
    torch.testing.assert_close(x1.grad, x2.grad, rtol=1e-10, atol=1e-12)
    for (name, p), q in zip(enc.named_parameters(), ref.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-10, atol=1e-12, msg=name)
    for b1, b2 in zip(enc.buffers(), ref.buffers()):
        torch.testing.assert_close(b1, b2, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("path", ["cpu", "reference", "device"])
def test_compact_polyline_encoder_every_kernel_path(path):

    test_compact_polyline_encoder_equals_the_dense_formulation(train=True, kernels=path)


def _polyline_encoder_pair(seed: int, gamma: str = "positive", layers: tuple = (5, 3)):
    from mtr_kinematic.backbone.layers import PointNetPolylineEncoder

    torch.manual_seed(seed)
    enc = PointNetPolylineEncoder(in_channels=6, hidden_dim=5, num_layers=layers[0], num_pre_layers=layers[1])
    enc = enc.double().train()
    with torch.no_grad():
        for m in enc.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.weight.uniform_(0.5, 2.0)
                m.bias.uniform_(-1.0, 1.0)
                m.running_mean.uniform_(-1.0, 1.0)
                m.running_var.uniform_(0.5, 2.0)
                if gamma == "negative":
                    m.weight[::2].neg_()
                elif gamma == "zero":
                    m.weight[1] = 0.0
    return enc, copy.deepcopy(enc)


def _tied_polylines(shape=(4, 6, 7, 6), seed: int = 5):
    """Random polylines whose points 1 and 3 are the same (a tied maximum in every channel, up to the rounding
    of matrix products, which may differ between two equal rows: compare their gradients with
    :func:`_merge_tied`)."""
    torch.manual_seed(seed)
    polylines = torch.randn(*shape, dtype=torch.float64)
    polylines[:, :, 3] = polylines[:, :, 1]
    mask = torch.rand(*shape[:3]) < 0.7
    mask[:, :, 1] = mask[:, :, 3] = True
    mask[0, 1] = False  # a polyline without points
    mask[2, 4:] = False  # two in a row, at the end of a row
    return polylines, mask


def _merge_tied(grad: torch.Tensor) -> torch.Tensor:
    """The input gradient with the two equal points' rows summed into the first."""
    merged = grad.clone()
    merged[:, :, 1] += merged[:, :, 3]
    merged[:, :, 3] = 0.0
    return merged


# (num_layers, num_pre_layers): the configs' layout (two blocks after the pooling); one block after it (the last
# block is the one that reads the pooled features); two blocks in all (the last block reads the first one's output)
_POINT_LAYOUTS = [(5, 3), (4, 3), (2, 1)]


@pytest.mark.parametrize("layers", _POINT_LAYOUTS)
@pytest.mark.parametrize("chunk_rows", [4096, 6, 11])
@pytest.mark.parametrize("gamma", ["positive", "negative", "zero"])
def test_fused_point_path_equals_the_module_path(monkeypatch, gamma, chunk_rows, layers):
    """The streamed training path (one autograd node, Linear outputs kept, BatchNorm statistics combined over
    chunks of whole polylines, the output pooling from per-polyline extremes) equals the reference path
    in float64: output, input and parameter gradients, running statistics and num_batches_tracked; BatchNorm
    weights away from their initial values (negative and zero ones too), tied maxima, polylines without
    points, one chunk or many (6 rows: shorter than a polyline), three block layouts."""
    import mtr_kinematic.backbone.kernels.cpu.point_mlp as pm

    monkeypatch.setattr(pm, "CHUNK_ROWS", chunk_rows)
    enc, ref = _polyline_encoder_pair(3, gamma, layers)
    polylines, mask = _tied_polylines()
    x1, x2 = polylines.clone().requires_grad_(), polylines.clone().requires_grad_()
    assert pm.fused_path_applies(enc.pre_mlps, enc.mlps, x1.reshape(-1, 6))
    for _ in range(2):  # the second step runs on updated running statistics
        out = enc(x1, mask)
        want = set_kernels(ref, "reference")(x2, mask)
        torch.testing.assert_close(out, want, rtol=1e-12, atol=1e-12)
        g = torch.randn_like(out)
        (out * g).sum().backward()
        (want * g).sum().backward()
        torch.testing.assert_close(_merge_tied(x1.grad), _merge_tied(x2.grad), rtol=1e-10, atol=1e-12)
        for (name, p), q in zip(enc.named_parameters(), ref.parameters()):
            torch.testing.assert_close(p.grad, q.grad, rtol=1e-10, atol=1e-12, msg=name)
        for b1, b2 in zip(enc.buffers(), ref.buffers()):
            torch.testing.assert_close(b1, b2, rtol=1e-12, atol=1e-12)
    if chunk_rows == 6:
        rows = int(mask.sum())
        chunks = pm._Chunks(mask.reshape(-1).nonzero().squeeze(1) // 7, 4 * 6, chunk_rows)
        assert len(chunks.ranges) > rows // 7  # many chunks, each of whole polylines
        assert chunks.ranges[0][0] == 0 and chunks.ranges[-1][1] == rows and chunks.ranges[-1][3] == 4 * 6


@pytest.mark.parametrize("layers", _POINT_LAYOUTS)
def test_fused_point_path_keeps_only_the_inner_linear_outputs(layers):
    """For backward the node keeps each block's Linear output (as one ``(rows, H)`` tensor per chunk of whole
    polylines, ``M`` rows in all) but the first block's (recomputed from the input points) and the last one's
    (recomputed from the block below; the forward pools from its per-polyline extremes)."""
    from mtr_kinematic.backbone.kernels.cpu.point_mlp import fused_point_path

    enc, _ = _polyline_encoder_pair(5, "negative", layers)
    polylines, mask = _tied_polylines(seed=9)
    rows = mask.reshape(-1).nonzero().squeeze(1)
    points = polylines.reshape(-1, 6)[rows].clone().requires_grad_()
    out = fused_point_path(enc.pre_mlps, enc.mlps, points, rows // 7, 24)
    kept = out.grad_fn.ys
    assert len(kept) == layers[0] and kept[0] is None and kept[-1] is None
    for y in kept[1:-1]:
        assert y is not None and all(part.shape[1] == 5 for part in y)
        assert sum(part.shape[0] for part in y) == rows.numel()
    big = [t for t in out.grad_fn.saved_tensors if t.dim() == 2 and t.shape[0] == rows.numel()]
    assert [t.shape for t in big] == [points.shape]  # of the per-row tensors only the input points are saved
    out.sum().backward()
    assert out.grad_fn.ys is None  # released by backward


@pytest.mark.parametrize("chunk_rows", [4096, 6])
def test_streamed_eval_equals_the_module_path(monkeypatch, chunk_rows):
    """In eval without autograd the point stages run a chunk of whole polylines through every layer (BatchNorm
    folded): same output as the modules and as upstream's dense formulation (float64), ties and empty
    polylines included."""
    import mtr_kinematic.backbone.kernels.cpu.point_mlp as pm
    import mtr_kinematic.backbone.kernels.cpu.polyline as pe

    monkeypatch.setattr(pm, "CHUNK_ROWS", chunk_rows)
    enc, ref = _polyline_encoder_pair(4, "negative")
    enc.eval(), ref.eval()
    polylines, mask = _tied_polylines(seed=6)
    calls = []
    monkeypatch.setattr(pe, "streamed_point_stages", lambda *a: calls.append(1) or pm.streamed_point_stages(*a))
    with torch.no_grad():
        out = enc(polylines, mask)
        want = set_kernels(ref, "reference")(polylines, mask)
        dense = _dense_polyline_reference(ref, polylines, mask)
    assert calls == [1]
    torch.testing.assert_close(out, want, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out, dense, rtol=1e-12, atol=1e-12)


def test_point_paths_sort_rows_not_grouped_by_polyline():
    """Rows of ``point_of`` in any order: the same pooled features, and each row's gradient as in the grouped
    order (a stable sort keeps the first row of a tie the first)."""
    from mtr_kinematic.backbone.kernels.cpu.point_mlp import fused_point_path, streamed_point_stages

    enc, _ = _polyline_encoder_pair(5)
    polylines, mask = _tied_polylines(seed=7)
    rows = mask.reshape(-1).nonzero().squeeze(1)
    points, point_of = polylines.reshape(-1, 6)[rows], rows // 7
    perm = torch.randperm(rows.numel())
    a = points.clone().requires_grad_()
    b = points[perm].clone().requires_grad_()
    out_a = fused_point_path(enc.pre_mlps, enc.mlps, a, point_of, 24)
    out_b = fused_point_path(enc.pre_mlps, enc.mlps, b, point_of[perm], 24)
    torch.testing.assert_close(out_a, out_b, rtol=1e-12, atol=1e-12)
    g = torch.randn_like(out_a)
    (out_a * g).sum().backward()
    (out_b * g).sum().backward()
    grouped = torch.zeros_like(a.grad)
    grouped[perm] = b.grad
    # ties: the shuffled order may make another tied row the first one; compare per polyline and channel
    for seg in range(24):
        sel = point_of == seg
        torch.testing.assert_close(a.grad[sel].sum(0), grouped[sel].sum(0), rtol=1e-9, atol=1e-12)
    enc.eval()
    with torch.no_grad():
        torch.testing.assert_close(
            streamed_point_stages(enc.pre_mlps, enc.mlps, points, point_of, 24),
            streamed_point_stages(enc.pre_mlps, enc.mlps, points[perm], point_of[perm], 24),
            rtol=1e-12,
            atol=1e-12,
        )


def test_point_paths_do_not_depend_on_the_thread_count(monkeypatch):
    """Per-chunk partial sums are reduced in chunk order: 1 and 2 threads give bit-identical float32 results."""
    import mtr_kinematic.backbone.kernels.cpu.point_mlp as pm
    from mtr_kinematic.backbone.layers import PointNetPolylineEncoder

    monkeypatch.setattr(pm, "CHUNK_ROWS", 256)
    torch.manual_seed(8)
    enc = PointNetPolylineEncoder(in_channels=9, hidden_dim=16, num_layers=5, num_pre_layers=3)
    polylines = torch.randn(6, 40, 20, 9)
    mask = torch.rand(6, 40, 20) < 0.8
    results = []
    previous = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            model = copy.deepcopy(enc).train()
            x = polylines.clone().requires_grad_()
            out = model(x, mask)
            out.square().sum().backward()
            with torch.no_grad():
                evaluated = model.eval()(polylines, mask)
            results.append([out, x.grad, evaluated, *[p.grad for p in model.parameters()], *model.buffers()])
    finally:
        torch.set_num_threads(previous)
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_fused_point_path_applies_only_where_exact():
    from mtr_kinematic.backbone.kernels.cpu.point_mlp import fused_path_applies, streamed_eval_applies
    from mtr_kinematic.backbone.layers.mlp import build_mlps

    enc, _ = _polyline_encoder_pair(0)
    x = torch.randn(40, 6, dtype=torch.float64)
    assert fused_path_applies(enc.pre_mlps, enc.mlps, x)
    assert not streamed_eval_applies(enc.pre_mlps, enc.mlps, x)  # training mode
    assert not fused_path_applies(enc.pre_mlps, enc.mlps, x[:1])
    with torch.no_grad():
        assert not fused_path_applies(enc.pre_mlps, enc.mlps, x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not fused_path_applies(enc.pre_mlps, enc.mlps, x)
    enc.eval()
    assert not fused_path_applies(enc.pre_mlps, enc.mlps, x)
    assert not streamed_eval_applies(enc.pre_mlps, enc.mlps, x)  # autograd on
    with torch.no_grad():
        assert streamed_eval_applies(enc.pre_mlps, enc.mlps, x[:1])
        assert not streamed_eval_applies(enc.pre_mlps, enc.mlps, x[:0])
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert not streamed_eval_applies(enc.pre_mlps, enc.mlps, x)
    enc.train()
    no_norm = build_mlps(c_in=6, mlp_channels=[5, 5], without_norm=True).train()
    assert not fused_path_applies(no_norm, enc.mlps, x.float())
    narrow = build_mlps(c_in=6, mlp_channels=[4, 4]).double().train()  # mlps expect [5 | 5]
    assert not fused_path_applies(narrow, enc.mlps, x)
    mixed = build_mlps(c_in=6, mlp_channels=[4, 5]).double().train()  # [5 | 5] into mlps, but widths 4 and 5
    assert not fused_path_applies(mixed, enc.mlps, x)
    with_bias = copy.deepcopy(enc)
    with_bias.pre_mlps[0] = torch.nn.Linear(6, 5).double()
    assert not fused_path_applies(with_bias.pre_mlps, with_bias.mlps, x)


def test_eval_batchnorm_folding_equals_the_modules():
    """In eval mode run_mlp folds each BatchNorm into its Linear: same output as the modules (float64)."""
    from mtr_kinematic.backbone.kernels.cpu.polyline import run_mlp
    from mtr_kinematic.backbone.layers.mlp import build_mlps

    torch.manual_seed(4)
    mlp = build_mlps(c_in=6, mlp_channels=[5, 4, 3], ret_before_act=True).double()
    for m in mlp.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-1, 1), m.running_var.uniform_(0.5, 2), m.weight.data.uniform_(-2, 2)
            m.bias.data.uniform_(-1, 1)
    mlp.eval()
    x = torch.randn(30, 6, dtype=torch.float64)
    torch.testing.assert_close(run_mlp(mlp, x.clone()), mlp(x), rtol=1e-12, atol=1e-12)
    deep = build_mlps(c_in=6, mlp_channels=[6] * 5).double().eval()  # no grad: outputs written two layers back
    for m in deep.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-1, 1), m.running_var.uniform_(0.5, 2)
    with torch.no_grad():
        want = deep(x)
        kept = x.clone()
        torch.testing.assert_close(run_mlp(deep, kept), want, rtol=1e-12, atol=1e-12)
        assert torch.equal(kept, x)  # the input is overwritten only with consume_input=True
        torch.testing.assert_close(run_mlp(deep, x.clone(), consume_input=True), want, rtol=1e-12, atol=1e-12)
    pooled, index = torch.randn(4, 2, dtype=torch.float64), torch.randint(0, 4, (30,))
    mlp2 = build_mlps(c_in=8, mlp_channels=[5, 4]).double().eval()
    mlp2[1].running_var.uniform_(0.5, 2)
    torch.testing.assert_close(
        run_mlp(mlp2, x.clone(), pooled=pooled, pooled_index=index),
        mlp2(torch.cat([x, pooled[index]], dim=1)),
        rtol=1e-12,
        atol=1e-12,
    )
