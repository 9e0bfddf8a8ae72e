"""Calibration metrics: coverage of ground truth sampled from the predicted Gaussians, NLL against a
direct float64 computation, unavailable cases, and the world-frame pred_covs export."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mtr_kinematic.data.dataset import LOG_STD_CLAMP, RHO_CLAMP, generate_prediction_dicts, prediction_covariances
from mtr_kinematic.evaluation import calibration_metrics
from mtr_kinematic.evaluation.calibration import CALIBRATED_WITHIN_1SIGMA, CALIBRATED_WITHIN_2SIGMA


def random_covs(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random SPD 2x2 covariances ``shape + (2, 2)``: sigmas 0.2-5 m, rho in +-0.8, random rotation."""
    sx, sy = rng.uniform(0.2, 5.0, shape), rng.uniform(0.2, 5.0, shape)
    rho, ang = rng.uniform(-0.8, 0.8, shape), rng.uniform(-np.pi, np.pi, shape)
    cov = np.empty(shape + (2, 2))
    cov[..., 0, 0], cov[..., 1, 1] = sx**2, sy**2
    cov[..., 0, 1] = cov[..., 1, 0] = rho * sx * sy
    c, s = np.cos(ang), np.sin(ang)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return rot @ cov @ np.swapaxes(rot, -1, -2)


def make_objects(rng, n, k=3, sample_from=0, cov_scale_for_gt=1.0, invalid_frac=0.0, types=("TYPE_VEHICLE",)):
    """Objects whose ground truth is drawn from mode ``sample_from``'s Gaussian (other modes 200 m away)."""
    objs = []
    for i in range(n):
        mu = (
            rng.normal(0, 50, (1, 1, 2))
            + np.cumsum(rng.normal(0, 1, (1, 80, 2)), 1)
            + 200.0 * np.arange(k)[:, None, None]
        )
        cov = random_covs(rng, (k, 80))
        chol = np.linalg.cholesky(cov[sample_from] * cov_scale_for_gt)
        gt_xy = mu[sample_from] + np.einsum("tij,tj->ti", chol, rng.normal(size=(80, 2)))
        track = np.zeros((91, 10), np.float32)
        track[11:, 0:2] = gt_xy
        track[:, 9] = 1.0
        if invalid_frac:
            track[11:, 9] = rng.random(80) > invalid_frac
        objs.append(
            {
                "scenario_id": f"s{i // 4}",
                "pred_trajs": mu.astype(np.float32),
                "pred_covs": cov.astype(np.float32),
                "pred_scores": rng.dirichlet(np.ones(k)).astype(np.float32),
                "object_id": i,
                "object_type": types[i % len(types)],
                "gt_trajs": track,
            }
        )
    return objs


def test_sampled_ground_truth_is_calibrated():
    rng = np.random.default_rng(0)
    out = calibration_metrics(make_objects(rng, 2000, types=("TYPE_VEHICLE", "TYPE_PEDESTRIAN")))
    assert out["available"] and out["num_objects"] == 2000 and out["num_points"] == 2000 * 80
    # pooled over 160k points: binomial standard error about 0.0012 / 0.0009
    assert out["within_1sigma_all"] == pytest.approx(CALIBRATED_WITHIN_1SIGMA, abs=0.005)
    assert out["within_2sigma_all"] == pytest.approx(CALIBRATED_WITHIN_2SIGMA, abs=0.004)
    for h in (3, 5, 8):  # 2000 points each: standard error about 0.011 / 0.0076
        assert out[f"within_1sigma_{h}s"] == pytest.approx(CALIBRATED_WITHIN_1SIGMA, abs=0.045)
        assert out[f"within_2sigma_{h}s"] == pytest.approx(CALIBRATED_WITHIN_2SIGMA, abs=0.03)
    assert (
        out["VEHICLE/num_objects"] == 1000
        and out["PEDESTRIAN/num_objects"] == 1000
        and "CYCLIST/num_objects" not in out
    )
    assert out["PEDESTRIAN/within_1sigma_all"] == pytest.approx(CALIBRATED_WITHIN_1SIGMA, abs=0.008)


def test_overconfident_and_underconfident_move_the_coverage():
    rng = np.random.default_rng(1)
    wide_gt = calibration_metrics(make_objects(rng, 400, cov_scale_for_gt=4.0))  # predicted sigma half the true one
    narrow_gt = calibration_metrics(make_objects(rng, 400, cov_scale_for_gt=0.25))
    assert wide_gt["within_1sigma_all"] == pytest.approx(1 - math.exp(-1 / 8), abs=0.01)
    assert narrow_gt["within_1sigma_all"] == pytest.approx(1 - math.exp(-2), abs=0.01)


def direct_nll(objs) -> tuple[float, float]:
    """Per-point mixture and nearest-mode NLL with explicit matrix inverses (float64 loops)."""
    mix, near, n = 0.0, 0.0, 0
    for o in objs:
        mu, cov = o["pred_trajs"].astype(np.float64), o["pred_covs"].astype(np.float64)
        w = o["pred_scores"].astype(np.float64) / o["pred_scores"].astype(np.float64).sum()
        gt, valid = o["gt_trajs"][11:, 0:2].astype(np.float64), o["gt_trajs"][11:, 9] > 0
        if not valid.any():
            continue
        ade = [np.mean([np.linalg.norm(gt[t] - mu[k, t]) for t in range(80) if valid[t]]) for k in range(len(w))]
        best = int(np.argmin(ade))
        for t in range(80):
            if not valid[t]:
                continue
            dens = []
            for k in range(len(w)):
                d = gt[t] - mu[k, t]
                s = cov[k, t]
                dens.append(math.exp(-0.5 * d @ np.linalg.inv(s) @ d) / (2 * math.pi * math.sqrt(np.linalg.det(s))))
            mix -= math.log(sum(wk * dk for wk, dk in zip(w, dens)))
            near -= math.log(dens[best])
            n += 1
    return mix / n, near / n


def test_nll_equals_direct_float64():
    rng = np.random.default_rng(2)
    objs = make_objects(rng, 4, k=3, invalid_frac=0.2)
    for o in objs:  # modes close together so that every mode contributes to the mixture
        o["pred_trajs"] = (o["pred_trajs"] - 199.0 * np.arange(3)[:, None, None]).astype(np.float32)
    out = calibration_metrics([objs[:3], objs[3:]], chunk=3)
    mix, near = direct_nll(objs)
    assert out["nll_mixture"] == pytest.approx(mix, rel=1e-10)
    assert out["nll_nearest_mode"] == pytest.approx(near, rel=1e-10)
    assert out["nll_mixture"] < out["nll_nearest_mode"] + math.log(1 / min(o["pred_scores"].min() for o in objs))


def test_unavailable_cases():
    rng = np.random.default_rng(3)
    objs = make_objects(rng, 3)
    no_covs = [{k: v for k, v in o.items() if k != "pred_covs"} for o in objs]
    out = calibration_metrics(no_covs)
    assert out["available"] is False and "pred_covs" in out["reason"]
    for o in objs:
        o["gt_trajs"][11:] = 0.0
    out = calibration_metrics(objs)
    assert out["available"] is False and "ground truth" in out["reason"]
    bad = make_objects(rng, 1)
    bad[0]["pred_covs"] = bad[0]["pred_covs"][:, :, 0]
    with pytest.raises(ValueError, match=r"pred_covs must be \(3, 80, 2, 2\)"):
        calibration_metrics(bad)


def test_prediction_covariances_world_frame_and_clamps():
    n, k, t = 3, 2, 5
    trajs = torch.zeros(n, k, t, 7)
    trajs[..., 2], trajs[..., 3], trajs[..., 4] = math.log(2.0), math.log(0.5), 0.3
    trajs[1, :, :, 2], trajs[1, :, :, 4] = 9.0, 0.9  # beyond the clamps
    trajs[2, :, :, 3] = -5.0
    heading = torch.tensor([0.0, 1.0, -2.5])
    cov = prediction_covariances(trajs, heading).double()
    assert cov.shape == (n, k, t, 2, 2)
    for i in range(n):
        sx = math.exp(min(max(trajs[i, 0, 0, 2].item(), LOG_STD_CLAMP[0]), LOG_STD_CLAMP[1]))
        sy = math.exp(min(max(trajs[i, 0, 0, 3].item(), LOG_STD_CLAMP[0]), LOG_STD_CLAMP[1]))
        rho = min(max(trajs[i, 0, 0, 4].item(), -RHO_CLAMP), RHO_CLAMP)
        h = heading[i].item()
        u = torch.tensor([math.cos(h), math.sin(h)], dtype=torch.float64)  # the agent's +x in the world
        v = torch.tensor([-math.sin(h), math.cos(h)], dtype=torch.float64)
        c = cov[i, 1, 3]
        tol = 1e-6 * max(sx, sy) ** 2  # float32 rounding of the largest entry
        assert (u @ c @ u).item() == pytest.approx(sx * sx, abs=tol)
        assert (v @ c @ v).item() == pytest.approx(sy * sy, abs=tol)
        assert (u @ c @ v).item() == pytest.approx(rho * sx * sy, abs=tol)


def test_generate_prediction_dicts_exports_covs_on_request():
    n, k = 2, 6
    world = torch.zeros(n, 10)
    world[:, 0:2] = torch.tensor([[10.0, 20.0], [-5.0, 3.0]])
    world[:, 6] = torch.tensor([0.5, -1.0])
    batch = {
        "batch_size": 1,
        "batch_sample_count": [n],
        "input_dict": {
            "center_objects_world": world,
            "scenario_id": np.array(["a", "a"]),
            "center_objects_id": np.array([4, 9]),
            "center_objects_type": np.array(["TYPE_VEHICLE"] * 2),
            "center_gt_trajs_src": torch.zeros(n, 91, 10),
            "track_index_to_predict": torch.tensor([0, 1]),
        },
        "pred_trajs": torch.randn(n, k, 80, 7),
        "pred_scores": torch.rand(n, k),
    }
    plain = generate_prediction_dicts(batch)
    assert "pred_covs" not in plain[0][0]  # upstream's keys unless asked
    with_covs = generate_prediction_dicts(batch, with_covs=True)
    e = with_covs[0][1]
    assert e["pred_covs"].shape == (k, 80, 2, 2) and e["pred_covs"].dtype == np.float32
    np.testing.assert_allclose(e["pred_covs"], prediction_covariances(batch["pred_trajs"], world[:, 6])[1].numpy())
    np.testing.assert_array_equal(e["pred_trajs"], plain[0][1]["pred_trajs"])
