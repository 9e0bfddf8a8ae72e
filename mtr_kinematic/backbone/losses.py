"""Loss terms of the MTR decoder: the "direct" bivariate-Gaussian NLL and the masked L1 velocity loss.

Both are pure functions of tensors. The numerics (clip ranges, the omitted ``log(2*pi)`` constant, the
hard mode assignment) are those upstream MTR trains with, because a checkpoint's loss curve and a
config's loss weights depend on them.

Channel layout of a Gaussian trajectory (``pred_trajs[..., c]``), agent frame of the row's centre object:
``0, 1`` mean x, y (m); ``2, 3`` raw log sigma x, y; ``4`` raw correlation rho.
The isotropic variant (``use_square_gmm``) has 3 channels: x, y, one raw log sigma.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
from torch import Tensor

#: Clip range of log sigma (sigma from 0.2 m to about 148 m).
DEFAULT_LOG_STD_RANGE: Tuple[float, float] = (-1.609, 5.0)
#: Clip bound of |rho|.
DEFAULT_RHO_LIMIT: float = 0.5


def nearest_mode_by_displacement(pred_xy: Tensor, gt_xy: Tensor, gt_valid_mask: Tensor) -> Tensor:
    """Index of the mode whose masked sum of L2 displacements to the ground truth is smallest.

    Args:
        pred_xy: ``(B, M, T, 2)`` predicted positions.
        gt_xy: ``(B, T, 2)`` ground-truth positions, same frame.
        gt_valid_mask: ``(B, T)`` validity (bool or float).

    Returns:
        ``(B,)`` int64 mode indices.
    """
    displacement = torch.linalg.vector_norm(pred_xy - gt_xy[:, None], dim=-1)  # (B, M, T)
    masked_sum = (displacement * gt_valid_mask[:, None, :].to(displacement.dtype)).sum(dim=-1)
    return masked_sum.argmin(dim=-1)


def nll_loss_gmm_direct(
    pred_scores: Tensor,
    pred_trajs: Tensor,
    gt_trajs: Tensor,
    gt_valid_mask: Tensor,
    pre_nearest_mode_idxs: Optional[Tensor] = None,
    timestamp_loss_weight: Optional[Tensor] = None,
    use_square_gmm: bool = False,
    log_std_range: Sequence[float] = DEFAULT_LOG_STD_RANGE,
    rho_limit: float = DEFAULT_RHO_LIMIT,
) -> Tuple[Tensor, Tensor]:
    """Negative log-likelihood of the ground truth under ONE mode of a Gaussian mixture (hard assignment).

    The mode is ``pre_nearest_mode_idxs`` when given, else the mode nearest to the ground truth
    (:func:`nearest_mode_by_displacement`). No log-sum-exp over the mixture, no mixture weight: the
    scores are only used for their batch size and dtype. Per step the loss is
    ``log sx + log sy + 0.5 log(1 - rho^2) + (zx^2 + zy^2 - 2 rho zx zy) / (2 (1 - rho^2))`` with
    ``z = residual / sigma`` (``log 2 pi`` omitted), log sigma clipped to ``log_std_range`` and rho to
    ``[-rho_limit, rho_limit]``; steps are masked (and optionally weighted) and summed over T.

    Args:
        pred_scores: ``(B, M)`` mode scores (only batch size and dtype are used).
        pred_trajs: ``(B, M, T, 5)`` (or ``(B, M, T, 3)`` with ``use_square_gmm``), channel layout above.
        gt_trajs: ``(B, T, 2)`` ground-truth x, y (m), same frame as the predictions.
        gt_valid_mask: ``(B, T)`` validity, bool or float.
        pre_nearest_mode_idxs: optional ``(B,)`` int64 mode to score per row.
        timestamp_loss_weight: optional ``(T,)`` per-step weight.
        use_square_gmm: isotropic Gaussian with one log sigma and rho = 0.
        log_std_range: ``(min, max)`` clip of log sigma.
        rho_limit: clip bound of |rho|.

    Returns:
        ``(loss (B,), mode_idx (B,) int64)``.
    """
    num_channels = 3 if use_square_gmm else 5
    if pred_trajs.dim() != 4 or pred_trajs.shape[-1] != num_channels:
        raise ValueError(
            f"nll_loss_gmm_direct: pred_trajs must be (B, M, T, {num_channels}) with use_square_gmm="
            f"{use_square_gmm}; got shape {tuple(pred_trajs.shape)}"
        )
    batch_size = pred_scores.shape[0]
    if pre_nearest_mode_idxs is None:
        mode_idx = nearest_mode_by_displacement(pred_trajs[..., 0:2], gt_trajs, gt_valid_mask)
    else:
        mode_idx = pre_nearest_mode_idxs.to(device=pred_trajs.device, dtype=torch.long)

    rows = torch.arange(batch_size, device=pred_trajs.device)
    chosen = pred_trajs[rows, mode_idx]  # (B, T, C)
    residual = gt_trajs - chosen[..., 0:2]

    lo, hi = float(log_std_range[0]), float(log_std_range[1])
    log_sx = chosen[..., 2].clamp(lo, hi)
    if use_square_gmm:
        log_sy = log_sx
        rho = torch.zeros_like(log_sx)
    else:
        log_sy = chosen[..., 3].clamp(lo, hi)
        rho = chosen[..., 4].clamp(-rho_limit, rho_limit)

    zx = residual[..., 0] * torch.exp(-log_sx)
    zy = residual[..., 1] * torch.exp(-log_sy)
    one_minus_rho2 = 1.0 - rho * rho
    log_normaliser = log_sx + log_sy + 0.5 * torch.log(one_minus_rho2)
    mahalanobis_half = (zx * zx + zy * zy - 2.0 * rho * zx * zy) / (2.0 * one_minus_rho2)

    weight = gt_valid_mask.to(pred_scores.dtype)
    if timestamp_loss_weight is not None:
        weight = weight * timestamp_loss_weight[None, :]
    loss = ((log_normaliser + mahalanobis_half) * weight).sum(dim=-1)
    return loss, mode_idx


def masked_l1_velocity_loss(pred_vel: Tensor, gt_vel: Tensor, gt_valid_mask: Tensor) -> Tensor:
    """L1 distance of velocities, masked per step and summed over steps and both channels.

    Args:
        pred_vel: ``(..., T, 2)`` predicted vx, vy (m/s, agent frame).
        gt_vel: ``(..., T, 2)`` ground-truth vx, vy.
        gt_valid_mask: ``(..., T)`` validity (bool or float).

    Returns:
        ``(...)`` summed loss per row.
    """
    abs_err = (pred_vel - gt_vel).abs()
    return (abs_err * gt_valid_mask[..., None].to(abs_err.dtype)).sum(dim=(-1, -2))
