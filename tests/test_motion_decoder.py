"""Tests of the portable MTR motion decoder, its losses, map collection and NMS.

The decoder is fed random encoder tokens with the masks/positions of a random well-formed batch
(``make_random_batch``), so these tests do not depend on the context encoder.
"""

from __future__ import annotations

import copy
import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from easydict import EasyDict
from torch import nn

from mtr_kinematic.backbone import DECODERS, MTRDecoder, build_motion_decoder, losses, motion_utils
from mtr_kinematic.testing import make_random_batch, write_random_intention_points

TYPES = ["TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"]
FIXTURES = Path(__file__).parent / "fixtures"


# ------------------------------------------------------------------------------------------ helpers
@pytest.fixture
def intention_file(tmp_path: Path) -> Path:
    """A synthetic intention-point pickle with upstream's structure: {type: (64, 2) float64}."""
    return write_random_intention_points(tmp_path / "intention.pkl", seed=7, object_types=TYPES, x_range=(-10, 60))


def decoder_cfg(path: Path, size: str = "2m", **overrides) -> EasyDict:
    """The MOTION_DECODER section: upstream's 100% yaml ('full') or the 2M overrides ('2m')."""
    cfg = EasyDict(
        NAME="MTRDecoder",
        OBJECT_TYPE=list(TYPES),
        CENTER_OFFSET_OF_MAP=[30.0, 0],
        NUM_FUTURE_FRAMES=80,
        NUM_MOTION_MODES=6,
        INTENTION_POINTS_FILE=str(path),
        D_MODEL=512,
        NUM_DECODER_LAYERS=6,
        NUM_ATTN_HEAD=8,
        MAP_D_MODEL=256,
        DROPOUT_OF_ATTN=0.1,
        NUM_BASE_MAP_POLYLINES=256,
        NUM_WAYPOINT_MAP_POLYLINES=128,
        LOSS_WEIGHTS={"cls": 1.0, "reg": 1.0, "vel": 0.5},
        NMS_DIST_THRESH=2.5,
    )
    if size == "2m":
        cfg.update(D_MODEL=128, NUM_DECODER_LAYERS=2, NUM_ATTN_HEAD=2, MAP_D_MODEL=64)
    cfg.update(overrides)
    return cfg


def tiny_cfg(path: Path, **overrides) -> EasyDict:
    """A very small decoder for fast behavioural tests."""
    base = dict(
        D_MODEL=32,
        NUM_DECODER_LAYERS=2,
        NUM_ATTN_HEAD=2,
        MAP_D_MODEL=16,
        NUM_BASE_MAP_POLYLINES=12,
        NUM_WAYPOINT_MAP_POLYLINES=6,
        DROPOUT_OF_ATTN=0.0,
    )
    base.update(overrides)
    return decoder_cfg(path, "2m", **base)


def encoded_batch(in_channels: int, seed: int = 0, **batch_kwargs) -> dict:
    """A batch_dict as the encoder leaves it: random tokens with the batch's masks and positions."""
    kwargs = dict(num_scenes=2, centers_per_scene=(2, 3), num_objects=10, num_polylines=30, seed=seed)
    kwargs.update(batch_kwargs)
    batch = make_random_batch(**kwargs)
    inp = batch["input_dict"]
    g = torch.Generator().manual_seed(seed)
    obj_mask = inp["obj_trajs_mask"].any(dim=-1)
    map_mask = inp["map_polylines_mask"].any(dim=-1)
    n, a = obj_mask.shape
    p = map_mask.shape[1]
    obj_feature = torch.randn(n, a, in_channels, generator=g) * obj_mask[..., None]
    map_feature = torch.randn(n, p, in_channels, generator=g) * map_mask[..., None]
    batch.update(
        obj_feature=obj_feature,
        obj_mask=obj_mask,
        obj_pos=inp["obj_trajs_last_pos"],
        map_feature=map_feature,
        map_mask=map_mask,
        map_pos=inp["map_polylines_center"],
        center_objects_feature=obj_feature[torch.arange(n), inp["track_index_to_predict"]],
    )
    return batch


def count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ------------------------------------------------------------------------------------------ structure
def test_parameter_counts_match_upstream(intention_file):
    assert count(MTRDecoder(256, decoder_cfg(intention_file, "full"))) == 60_662_870
    assert count(MTRDecoder(128, decoder_cfg(intention_file, "2m"))) == 1_694_418


@pytest.mark.parametrize("size,in_channels", [("full", 256), ("2m", 128)])
def test_state_dict_matches_upstream_manifest(intention_file, size, in_channels):
    manifest_path = FIXTURES / f"upstream_manifest_{size}.json"
    if not manifest_path.is_file():
        pytest.skip(f"{manifest_path.name} not written yet (tests/fixtures is H3's)")
    state = json.loads(manifest_path.read_text())["state_dict"]
    expected = {k[len("motion_decoder.") :]: list(v) for k, v in state.items() if k.startswith("motion_decoder.")}
    got = {k: list(v.shape) for k, v in MTRDecoder(in_channels, decoder_cfg(intention_file, size)).state_dict().items()}
    assert got == expected


def test_intention_points_are_non_persistent_buffers(intention_file):
    dec = MTRDecoder(32, tiny_cfg(intention_file))
    assert not any("intention_points" in k for k in dec.state_dict())
    with open(intention_file, "rb") as f:
        table = pickle.load(f)
    for t in TYPES:
        assert torch.equal(dec.intention_points[t], torch.from_numpy(table[t]).float())
    dec = dec.to(torch.float64)
    assert dec.intention_points_table.dtype == torch.float64
    assert dec.intention_points["TYPE_CYCLIST"].dtype == torch.float64


def test_map_d_model_equal_to_d_model_works(intention_file):
    """Upstream crashes with MAP_D_MODEL == D_MODEL (None indexing); here the map branch is unprojected."""
    dec = MTRDecoder(32, tiny_cfg(intention_file, MAP_D_MODEL=32))
    assert dec.map_query_content_mlps is None and dec.map_query_embed_mlps is None
    assert not any(k.startswith("map_query_") for k in dec.state_dict())
    dec.eval()
    out = dec(encoded_batch(32))
    assert out["pred_trajs"].shape[1:] == (6, 80, 7)


# ------------------------------------------------------------------------------------------ config errors
@pytest.mark.parametrize(
    "overrides,exc,words",
    [
        ({"NUM_MOTION_MODE": 6}, KeyError, ["NUM_MOTION_MODE", "allowed keys"]),
        ({"NUM_MOTION_MODES": 65}, ValueError, ["NUM_MOTION_MODES", "64"]),
        ({"USE_PLACE_HOLDER": True}, ValueError, ["USE_PLACE_HOLDER"]),
        ({"LOSS_WEIGHTS": {"cls": 1.0, "regg": 1.0}}, KeyError, ["LOSS_WEIGHTS", "regg"]),
        ({"D_MODEL": 33}, ValueError, ["D_MODEL", "NUM_ATTN_HEAD"]),
        ({"CENTER_OFFSET_OF_MAP": [30.0]}, ValueError, ["CENTER_OFFSET_OF_MAP"]),
        ({"NMS_DIST_THRESH": -1.0}, ValueError, ["NMS_DIST_THRESH"]),
        ({"DROPOUT_OF_ATTN": 1.5}, ValueError, ["DROPOUT_OF_ATTN"]),
        ({"OBJECT_TYPE": ["TYPE_VEHICLE", "TYPE_BUS"]}, ValueError, ["INTENTION_POINTS_FILE", "TYPE_BUS"]),
    ],
)
def test_invalid_config_values_name_the_key(intention_file, overrides, exc, words):
    with pytest.raises(exc) as info:
        MTRDecoder(32, tiny_cfg(intention_file, **overrides))
    for w in words:
        assert w in str(info.value)


def test_missing_intention_file_names_key_and_path(tmp_path):
    missing = tmp_path / "nope.pkl"
    with pytest.raises(FileNotFoundError) as info:
        MTRDecoder(32, tiny_cfg(missing))
    assert "INTENTION_POINTS_FILE" in str(info.value) and str(missing) in str(info.value)


def test_relative_intention_path_resolves_against_repo_root(intention_file, monkeypatch):
    import mtr_kinematic.config as config

    monkeypatch.setattr(config, "ROOT_DIR", intention_file.parent)
    dec = MTRDecoder(32, tiny_cfg(intention_file.name))
    assert dec.intention_points_table.shape == (3, 64, 2)


def test_real_upstream_intention_points(upstream_intention_points_path):
    dec = MTRDecoder(32, tiny_cfg(upstream_intention_points_path))
    vehicle = dec.intention_points["TYPE_VEHICLE"]
    assert vehicle.shape == (64, 2) and vehicle[:, 0].max() > 100.0  # 8 s goals reach far ahead


def test_unknown_center_type_is_reported(intention_file):
    dec = MTRDecoder(32, tiny_cfg(intention_file, OBJECT_TYPE=["TYPE_VEHICLE", "TYPE_CYCLIST"])).eval()
    batch = encoded_batch(32)
    batch["input_dict"]["center_objects_type"][0] = "TYPE_PEDESTRIAN"
    with pytest.raises(KeyError, match="TYPE_PEDESTRIAN.*OBJECT_TYPE"):
        dec(batch)


def test_registry_rejects_duplicates_and_unknown_names(intention_file):
    class Other(MTRDecoder):
        pass

    with pytest.raises(KeyError, match="already registered"):
        DECODERS.register(Other, "MTRDecoder")
    DECODERS.register(MTRDecoder)  # the same class again is a no-op
    with pytest.raises(KeyError, match="MODEL.MOTION_DECODER.NAME.*MTRDecoder"):
        build_motion_decoder(32, tiny_cfg(intention_file, NAME="NoSuchDecoder"))
    assert isinstance(build_motion_decoder(32, tiny_cfg(intention_file)), MTRDecoder)


# ------------------------------------------------------------------------------------------ forward / loss
def test_train_forward_backward_2m_config(intention_file):
    torch.manual_seed(0)
    dec = MTRDecoder(128, decoder_cfg(intention_file, "2m")).train()
    batch = encoded_batch(128, num_polylines=300)  # more polylines than the 256 + 128 collected
    dec(batch)
    loss, tb, disp = dec.get_loss()
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in dec.parameters() if p.grad is not None]
    assert all(torch.isfinite(g).all() for g in grads)
    # all parameters get gradients except the first-layer-only position projections of layers >= 1
    no_grad = {n for n, p in dec.named_parameters() if p.grad is None}
    assert no_grad == {
        f"{kind}_decoder_layers.1.ca_qpos_proj.{w}" for kind in ("obj", "map") for w in ("weight", "bias")
    }

    expected_tb = {"loss", "loss_dense_prediction"}
    for layer in range(2):
        expected_tb |= {
            f"loss_layer{layer}",
            f"loss_layer{layer}_reg_gmm",
            f"loss_layer{layer}_reg_vel",
            f"loss_layer{layer}_cls",
        }
    ade = {f"ade_{t}_layer_1" for t in TYPES}
    assert set(tb) == expected_tb | ade
    assert set(disp) == ade | {"loss"}
    assert all(isinstance(v, float) for v in list(tb.values()) + list(disp.values()))
    assert math.isclose(tb["loss"], loss.item())


def _reference_decoder_loss(dec: MTRDecoder, w_cls: float, w_reg: float, w_vel: float) -> torch.Tensor:
    """Decoder + dense loss recomputed with torch.distributions (independent of losses.py)."""
    r = dec.forward_ret_dict
    gt, mask = r["center_gt_trajs"].double(), r["center_gt_trajs_mask"].double()
    n = gt.shape[0]
    goal = gt[torch.arange(n), r["center_gt_final_valid_idx"].long(), 0:2]
    positive = torch.cdist(goal[:, None], r["intention_points"].double()).squeeze(1).argmin(-1)

    def gauss_nll(traj5, target, valid):
        mu = traj5[..., 0:2]
        sx, sy = traj5[..., 2].clamp(-1.609, 5.0).exp(), traj5[..., 3].clamp(-1.609, 5.0).exp()
        rho = traj5[..., 4].clamp(-0.5, 0.5)
        cov = torch.stack([torch.stack([sx * sx, rho * sx * sy], -1), torch.stack([rho * sx * sy, sy * sy], -1)], -2)
        logp = torch.distributions.MultivariateNormal(mu, covariance_matrix=cov).log_prob(target)
        return ((-logp - math.log(2 * math.pi)) * valid).sum(-1)

    total = 0.0
    for logits, trajs in r["pred_list"]:
        trajs, logits = trajs.double(), logits.double()
        chosen = trajs[torch.arange(n), positive]
        nll = gauss_nll(chosen[..., 0:5], gt[..., 0:2], mask)
        vel = ((chosen[..., 5:7] - gt[..., 2:4]).abs().sum(-1) * mask).sum(-1)
        ce = -torch.log_softmax(logits, -1)[torch.arange(n), positive]
        total = total + (w_reg * nll + w_vel * vel).mean() + w_cls * ce.sum()  # CE summed over centres
    decoder_loss = total / len(r["pred_list"])

    dense = r["pred_dense_trajs"].double()
    fut, fmask = r["obj_trajs_future_state"].double(), r["obj_trajs_future_mask"].double()
    per_obj = gauss_nll(dense[..., 0:5], fut[..., 0:2], fmask) + (
        (dense[..., 5:7] - fut[..., 2:4]).abs().sum(-1) * fmask
    ).sum(-1)
    has = (fmask.sum(-1) > 0).double()
    dense_loss = ((per_obj * has).sum(-1) / has.sum(-1).clamp_min(1)).mean()
    return decoder_loss + dense_loss


def test_loss_matches_independent_reference(intention_file):
    torch.manual_seed(1)
    dec = MTRDecoder(32, tiny_cfg(intention_file, LOSS_WEIGHTS={"cls": 0.7, "reg": 1.3})).train()
    dec(encoded_batch(32, seed=3))
    loss, _, _ = dec.get_loss()
    ref = _reference_decoder_loss(dec, w_cls=0.7, w_reg=1.3, w_vel=0.2)  # vel falls back to 0.2
    assert torch.allclose(loss.double(), ref, rtol=1e-5), (loss.item(), ref.item())


def test_eval_output_contract(intention_file):
    torch.manual_seed(2)
    dec = MTRDecoder(32, tiny_cfg(intention_file)).eval()
    with torch.no_grad():
        out = dec(encoded_batch(32, seed=4))
    n = out["obj_feature"].shape[0]
    scores, trajs = out["pred_scores"], out["pred_trajs"]
    assert trajs.shape == (n, 6, 80, 7) and scores.shape == (n, 6)
    assert torch.isfinite(trajs).all() and torch.isfinite(scores).all()
    assert (scores > 0).all() and (scores.sum(-1) < 1).all()  # softmax over 64, not renormalised
    logits, last = dec.forward_ret_dict["pred_list"][-1]
    probs = logits.softmax(-1)
    for i in range(n):  # every returned mode is one of the 64 queries, with its own probability
        for k in range(6):
            j = int(((last[i] - trajs[i, k]).abs().amax(dim=(-1, -2)) == 0).nonzero()[0])
            assert scores[i, k] == probs[i, j]
    assert set(dec.forward_ret_dict) >= {"pred_list", "pred_dense_trajs", "intention_points"}
    assert dec.forward_ret_dict["pred_dense_trajs"].shape == (n, out["obj_feature"].shape[1], 80, 7)


def test_all_64_modes_returned_when_num_modes_equals_queries(intention_file):
    dec = MTRDecoder(32, tiny_cfg(intention_file, NUM_MOTION_MODES=64)).eval()
    with torch.no_grad():
        out = dec(encoded_batch(32))
    logits, last = dec.forward_ret_dict["pred_list"][-1]
    assert torch.equal(out["pred_trajs"], last) and torch.allclose(out["pred_scores"].sum(-1), torch.ones(len(last)))


def test_float64_model_runs_and_gt_follows_dtype(intention_file):
    dec = MTRDecoder(32, tiny_cfg(intention_file)).to(torch.float64).train()
    batch = encoded_batch(32)
    for k in ("obj_feature", "map_feature", "center_objects_feature", "obj_pos", "map_pos"):
        batch[k] = batch[k].double()
    dec(batch)
    loss, _, _ = dec.get_loss()
    assert loss.dtype == torch.float64 and torch.isfinite(loss)


def test_reg_head_output_goes_through_module_and_view(intention_file):
    """A kinematic adapter replaces motion_reg_heads[l]; its (N*Q, F*7) output must be viewed as (N, Q, F, 7)."""
    dec = MTRDecoder(32, tiny_cfg(intention_file)).eval()
    seen = {}

    class Adapter(nn.Module):
        def forward(self, x):  # (N*Q, F*4) -> (N*Q, F*7): 4 raw channels + 3 zeros, rows centre-major
            seen["rows"] = x.shape[0]
            raw = x.view(x.shape[0], 80, 4)
            return torch.cat([raw, torch.zeros_like(raw[..., :3])], -1).flatten(1)

    for layer in range(2):
        mlp = copy.deepcopy(dec.motion_reg_heads[layer])
        mlp[-1] = nn.Linear(mlp[-1].in_features, 80 * 4)
        dec.motion_reg_heads[layer] = nn.Sequential(mlp, Adapter())
    with torch.no_grad():
        out = dec(encoded_batch(32))
    n = out["obj_feature"].shape[0]
    assert seen["rows"] == n * 64
    last = dec.forward_ret_dict["pred_list"][-1][1]
    assert last.shape == (n, 64, 80, 7) and (last[..., 4:] == 0).all()


# ------------------------------------------------------------------------------------------ map collection
@pytest.mark.parametrize("t", [7, 12])  # the elementwise and the expanded (matrix-product) ranking
def test_dynamic_map_collection_matches_brute_force(intention_file, t):
    dec = MTRDecoder(32, tiny_cfg(intention_file))
    g = torch.Generator().manual_seed(5)
    n, q, p = 3, 4, 25
    map_pos = torch.randn(n, p, 3, generator=g) * 40
    map_mask = torch.rand(n, p, generator=g) > 0.3
    map_mask[2, 5:] = False  # only 5 valid polylines: fewer than both k's
    waypoints = torch.randn(n, q, t, 2, generator=g) * 40
    nb, nw = 8, 6
    got, base = dec.apply_dynamic_map_collection(map_pos, map_mask, waypoints, [30.0, 0.0], q, nw, nb)
    assert got.shape == (n, q, nb + nw) and got.dtype == torch.int32 and base.shape == (n, q, nb)
    for i in range(n):
        valid = [j for j in range(p) if map_mask[i, j]]
        d_base = {j: math.dist(map_pos[i, j, :2].tolist(), [30.0, 0.0]) for j in valid}
        base_set = set(sorted(valid, key=d_base.get)[:nb])
        for k in range(q):
            d_dyn = {j: min(math.dist(map_pos[i, j, :2].tolist(), w) for w in waypoints[i, k].tolist()) for j in valid}
            want = base_set | set(sorted(valid, key=d_dyn.get)[:nw])
            row = got[i, k].tolist()
            kept = [j for j in row if j >= 0]
            assert kept == sorted(kept)  # sorted; repeats were replaced by -1 in place
            assert {j for j in row if j >= 0} == want
            assert len([j for j in row if j >= 0]) == len(want)  # no repeats
    # base indices are reused as given
    again, base2 = dec.apply_dynamic_map_collection(
        map_pos, map_mask, waypoints, [1e3, 1e3], q, nw, nb, base_map_idxs=base
    )
    assert torch.equal(base2, base) and torch.equal(again, got)


def _sort_and_mask_repeats(x):
    """The definition: sort, then every value equal to the one before it becomes -1."""
    c = x.sort(dim=-1).values
    repeated = torch.zeros_like(c, dtype=torch.bool)
    repeated[..., 1:] = c[..., 1:] == c[..., :-1]
    return c.masked_fill(repeated, -1)


@pytest.mark.parametrize("lead", [(), (5,), (3, 4)])
def test_sorted_union_equals_sort_and_masked_repeats(lead):
    from mtr_kinematic.backbone.motion_decoder import sorted_union

    g = torch.Generator().manual_seed(11)
    p, length = 9, 14  # more entries than values: repeats of up to several copies
    x = torch.randint(-1, p, (*lead, length), generator=g)
    got = sorted_union(x, p)
    assert got.shape == x.shape and got.dtype == x.dtype
    assert torch.equal(got, _sort_and_mask_repeats(x))
    # the decoder's case: two sets without repeats of their own, -1 padded; rows of only -1, and of every value
    base = torch.stack([torch.randperm(30, generator=g)[:12] for _ in range(8)])
    dyn = torch.stack([torch.randperm(30, generator=g)[:10] for _ in range(8)])
    dyn[2:4, 6:] = -1
    both = torch.cat([base, dyn], dim=-1)
    both[5] = -1
    both[6] = torch.cat([torch.arange(30), torch.arange(30)[:-8]]).flip(0)[:22]
    assert torch.equal(sorted_union(both, 30), _sort_and_mask_repeats(both))
    assert torch.equal(sorted_union(x.int(), p), _sort_and_mask_repeats(x.int()))  # int32 kept


# ------------------------------------------------------------------------------------------ losses
def test_nll_matches_multivariate_normal_and_clips():
    g = torch.Generator().manual_seed(0)
    b, m, t = 5, 3, 9
    pred = torch.randn(b, m, t, 5, generator=g, dtype=torch.float64)
    pred[..., 2:4] = pred[..., 2:4].clamp(-1.5, 4.0)
    pred[..., 4] = pred[..., 4].clamp(-0.45, 0.45)
    gt = torch.randn(b, t, 2, generator=g, dtype=torch.float64)
    mask = (torch.rand(b, t, generator=g) > 0.2).double()
    loss, idx = losses.nll_loss_gmm_direct(torch.zeros(b, m, dtype=torch.float64), pred, gt, mask)
    # nearest mode = smallest masked sum of displacements
    disp = ((pred[..., 0:2] - gt[:, None]).norm(dim=-1) * mask[:, None]).sum(-1)
    assert torch.equal(idx, disp.argmin(-1))
    chosen = pred[torch.arange(b), idx]
    sx, sy, rho = chosen[..., 2].exp(), chosen[..., 3].exp(), chosen[..., 4]
    cov = torch.stack([torch.stack([sx**2, rho * sx * sy], -1), torch.stack([rho * sx * sy, sy**2], -1)], -2)
    ref = (
        (-torch.distributions.MultivariateNormal(chosen[..., 0:2], cov).log_prob(gt) - math.log(2 * math.pi)) * mask
    ).sum(-1)
    assert torch.allclose(loss, ref, rtol=1e-10)
    # out-of-range log sigma and rho are clipped before use
    wild = pred.clone()
    wild[..., 2], wild[..., 3], wild[..., 4] = 9.0, -7.0, 0.99
    clipped = wild.clone()
    clipped[..., 2], clipped[..., 3], clipped[..., 4] = 5.0, -1.609, 0.5
    fixed = torch.zeros(b, dtype=torch.long)
    a, _ = losses.nll_loss_gmm_direct(torch.zeros(b, m), wild, gt, mask, pre_nearest_mode_idxs=fixed)
    c, _ = losses.nll_loss_gmm_direct(torch.zeros(b, m), clipped, gt, mask, pre_nearest_mode_idxs=fixed)
    assert torch.allclose(a, c)


def test_square_gmm_is_isotropic():
    g = torch.Generator().manual_seed(1)
    pred3 = torch.randn(4, 2, 6, 3, generator=g, dtype=torch.float64)
    gt = torch.randn(4, 6, 2, generator=g, dtype=torch.float64)
    mask = torch.ones(4, 6, dtype=torch.float64)
    pred5 = torch.cat([pred3, pred3[..., 2:3], torch.zeros_like(pred3[..., :1])], -1)
    idx = torch.tensor([0, 1, 1, 0])
    a, _ = losses.nll_loss_gmm_direct(torch.zeros(4, 2), pred3, gt, mask, idx, use_square_gmm=True)
    b, _ = losses.nll_loss_gmm_direct(torch.zeros(4, 2), pred5, gt, mask, idx)
    assert torch.allclose(a, b)
    with pytest.raises(ValueError, match="use_square_gmm"):
        losses.nll_loss_gmm_direct(torch.zeros(4, 2), pred5, gt, mask, idx, use_square_gmm=True)


# ------------------------------------------------------------------------------------------ NMS / ADE
def _reference_nms(trajs, scores, thresh, k):
    """Upstream's greedy NMS restated with Python lists (including the covered-mode fallback)."""
    out_idx = []
    for b in range(scores.shape[0]):
        order = sorted(range(scores.shape[1]), key=lambda j: (-float(scores[b, j]), j))
        goals = [trajs[b, j, -1, 0:2].tolist() for j in order]
        value = [float(scores[b, j]) for j in order]
        selected, picks = [False] * len(order), []
        for _ in range(k):
            best = max(range(len(order)), key=lambda i: (value[i], -i))
            picks.append(order[best])
            for i in range(len(order)):
                if math.dist(goals[best], goals[i]) < thresh:
                    value[i] = 0.0
            selected[best] = True
            value = [-1.0 if selected[i] else value[i] for i in range(len(order))]
        out_idx.append(picks)
    return torch.tensor(out_idx)


@pytest.mark.parametrize("spread", [0.5, 3.0, 30.0])  # heavy overlap (fallback), mixed, well separated
def test_batch_nms_matches_reference(spread):
    g = torch.Generator().manual_seed(int(spread * 10))
    b, m, t, k = 6, 20, 5, 6
    trajs = torch.randn(b, m, t, 7, generator=g) * spread
    scores = torch.randn(b, m, generator=g).softmax(-1)
    ret_trajs, ret_scores, ret_idx = motion_utils.batch_nms(trajs, scores, 2.5, k)
    ref = _reference_nms(trajs, scores, 2.5, k)
    assert torch.equal(ret_idx, ref)
    assert torch.equal(ret_scores, torch.gather(scores, 1, ref))
    assert torch.equal(ret_trajs, trajs[torch.arange(b)[:, None], ref])
    assert len(set(ret_idx[0].tolist())) == k  # never the same mode twice


def test_batch_nms_fallback_is_not_sorted():
    """Two clusters, 4 modes requested: after both cluster heads the highest covered mode comes next."""
    goals = torch.tensor([[0.0, 0], [0.1, 0], [50, 0], [0.2, 0], [50.1, 0]])
    trajs = goals[None, :, None, :].repeat(1, 1, 3, 1)
    scores = torch.tensor([[0.3, 0.25, 0.1, 0.2, 0.15]])
    _, ret_scores, idx = motion_utils.batch_nms(trajs, scores, 2.5, 4)
    assert idx.tolist() == [[0, 4, 1, 3]]
    assert ret_scores.tolist() == [[0.30000001192092896, 0.15000000596046448, 0.25, 0.20000000298023224]]
    with pytest.raises(ValueError, match="num_ret_modes"):
        motion_utils.batch_nms(trajs, scores, 2.5, 6)


def test_ade_of_each_category_against_loop():
    g = torch.Generator().manual_seed(3)
    pred = torch.randn(5, 3, 80, 2, generator=g)
    gt = torch.randn(5, 80, 2, generator=g)
    mask = (torch.rand(5, 80, generator=g) > 0.1).float()
    types = np.array(["TYPE_VEHICLE", "TYPE_CYCLIST", "TYPE_VEHICLE", "TYPE_CYCLIST", "TYPE_VEHICLE"])
    out = motion_utils.get_ade_of_each_category(pred, gt, mask, types, TYPES, post_tag="_x", pre_tag="p/")
    assert out["p/ade_TYPE_PEDESTRIAN_x"] == 0.0
    for t in ("TYPE_VEHICLE", "TYPE_CYCLIST"):
        rows = [i for i in range(5) if types[i] == t]
        horizons = []
        for h in (5, 9, 15):
            steps = [4 + 5 * s for s in range(h + 1)]
            per_row = []
            for i in rows:
                cnt = max(1.0, sum(float(mask[i, s]) for s in steps))
                per_row.append(
                    min(
                        sum(float((pred[i, m, s] - gt[i, s]).norm()) * float(mask[i, s]) for s in steps) / cnt
                        for m in range(3)
                    )
                )
            horizons.append(sum(per_row) / len(per_row))
        assert out[f"p/ade_{t}_x"] == pytest.approx(sum(horizons) / 3, rel=1e-5)


def test_subclass_declares_extra_config_keys_along_the_mro(intention_file):
    """A mixin declares only what it adds; the plain decoder rejects the extra block."""

    class ExtraMixin:
        CONFIG_KEYS = frozenset({"KINEMATICS"})
        LOSS_WEIGHT_KEYS = frozenset({"kin"})

    class Extended(ExtraMixin, MTRDecoder):
        pass

    cfg = tiny_cfg(intention_file, KINEMATICS={"FORMULATION": "F1"}, LOSS_WEIGHTS={"cls": 1.0, "kin": 0.5})
    assert isinstance(Extended(32, cfg), MTRDecoder)
    with pytest.raises(KeyError, match=r"unknown key\(s\) \['KINEMATICS'\].*CONFIG_KEYS"):
        MTRDecoder(32, cfg)


def test_centre_without_any_map_polyline_stays_finite(intention_file):
    """A row whose map is empty: every collected index is -1; outputs, loss and gradients stay finite."""
    torch.manual_seed(3)
    dec = MTRDecoder(32, tiny_cfg(intention_file)).train()
    batch = encoded_batch(32, seed=6)
    batch["map_mask"][0] = False
    batch["map_feature"][0] = 0.0
    dec(batch)
    loss, _, _ = dec.get_loss()
    loss.backward()
    assert torch.isfinite(loss)
    assert all(torch.isfinite(p.grad).all() for p in dec.parameters() if p.grad is not None)
    dec.eval()
    with torch.no_grad():
        out = dec(batch)
    assert torch.isfinite(out["pred_trajs"]).all() and torch.isfinite(out["pred_scores"]).all()
