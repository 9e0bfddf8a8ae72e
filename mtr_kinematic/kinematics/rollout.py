"""The public entry point: Gaussian rollout of one formulation under one variance mode.

The formulation (:func:`~.formulation.get_formulation`) supplies the mean path and, for the propagating
modes, the position moments; the DKM modes ``uniform`` and ``learnable`` are the same for every formulation.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor

from .formulation import Formulation, check_variance_for, get_formulation
from .params import (
    DEFAULT_DT,
    MIN_LENGTH,
    POSITION_STD_FLOOR,
    PROPAGATING_MODES,
    RHO_MAX,
    UNIFORM_LOG_STD,
    check_variance,
)
from .state import InitLike, RolloutResult, TensorInit, resolve_init


def _check_pair(name: str, t: object, formulation: Formulation) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (..., T, 2), got {type(t).__name__}")
    if t.dim() < 2 or t.shape[-1] != 2:
        q = ", ".join(formulation.quantities)
        raise ValueError(
            f"{name} must have shape (..., T, 2) with the last axis = ({q}) for {formulation.name}; "
            f"got {tuple(t.shape)}"
        )
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a float32 or float64 tensor, got {t.dtype}")


def check_dt(dt: object) -> float:
    """Return ``dt`` (s) if it is a positive finite number, else raise ``ValueError``."""
    if isinstance(dt, bool) or not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds (WOMD: 0.1), got {dt!r}")
    return float(dt)


def gaussian_from_moments(var: Tensor, cov_xy: Optional[Tensor]) -> tuple[Tensor, Tensor]:
    """``(log_std (..., T, 2), rho (..., T))`` from ``var`` ``(..., T, 2)`` and ``cov_xy`` ``(..., T)`` (m^2).

    ``POSITION_STD_FLOOR`` is added in quadrature to both sigmas; ``cov_xy=None`` gives rho = 0.
    """
    v = torch.clamp(var, min=0.0) + POSITION_STD_FLOOR * POSITION_STD_FLOOR
    log_std = 0.5 * torch.log(v)
    if cov_xy is None:
        rho = torch.zeros_like(v[..., 0])
    else:
        rho = torch.clamp(cov_xy * torch.rsqrt(v[..., 0] * v[..., 1]), -RHO_MAX, RHO_MAX)
    return log_std, rho


def _learned_gaussian(learned: Optional[tuple[Tensor, Tensor]], mu: Tensor) -> tuple[Tensor, Tensor]:
    if learned is None or len(learned) != 2:
        raise ValueError(
            "variance='learnable' needs learned=(log_std (..., T, 2), rho (..., T)), the directly predicted "
            "log sigma_x, log sigma_y and rho"
        )
    log_std, rho = learned
    if tuple(log_std.shape) != tuple(mu.shape) or tuple(rho.shape) != tuple(mu.shape[:-1]):
        raise ValueError(
            f"learned=(log_std, rho) must have shapes {tuple(mu.shape)} and {tuple(mu.shape[:-1])}, "
            f"got {tuple(log_std.shape)} and {tuple(rho.shape)}"
        )
    return log_std.to(mu), rho.to(mu)


def rollout_resolved(
    formulation: Formulation,
    mean: Tensor,
    std: Optional[Tensor],
    init: TensorInit,
    dt: float,
    variance: str,
    learned: Optional[tuple[Tensor, Tensor]] = None,
) -> RolloutResult:
    """:func:`rollout` after validation, from an initial state already resolved to ``mean``'s batch shape."""
    path = formulation.mean_path(mean, init, dt)
    mu, vel = path.pos, path.vel
    if variance in PROPAGATING_MODES:
        if std is None:
            raise ValueError(
                f"variance={variance!r} propagates the per-step std: pass std of shape {tuple(mean.shape)}"
            )
        _check_pair("std", std, formulation)
        if std.shape != mean.shape:
            raise ValueError(f"std must have the shape of mean {tuple(mean.shape)}, got {tuple(std.shape)}")
        log_std, rho = gaussian_from_moments(*formulation.position_moments(variance, std, path, init, dt))
    elif variance == "uniform":
        log_std = torch.full_like(mu, UNIFORM_LOG_STD)
        rho = torch.zeros_like(mu[..., 0])
    else:
        log_std, rho = _learned_gaussian(learned, mu)
    return RolloutResult(mu=mu, log_std=log_std, rho=rho, vel=vel)


def rollout(
    formulation: "str | Formulation",
    mean: Tensor,
    std: Optional[Tensor],
    init: InitLike,
    dt: float = DEFAULT_DT,
    variance: str = "paper",
    *,
    learned: Optional[tuple[Tensor, Tensor]] = None,
    min_length: float = MIN_LENGTH,
) -> RolloutResult:
    """Roll the per-step Gaussians of a kinematic formulation forward into position Gaussians.

    Args:
        formulation: a registered name (``"F1"`` (vx, vy m/s), ``"F2"`` (ax, ay m/s^2), ``"F3"`` (speed m/s,
            heading rad relative to ``init.heading0``), ``"F4"`` (acceleration m/s^2, steering rad;
            |steering| < pi/2), or one added with :func:`~.formulation.register_formulation`) or a
            :class:`~.formulation.Formulation`.
        mean: ``(..., T, 2)`` per-step means of the two quantities, agent frame; step ``k`` covers the
            interval ending at ``(k + 1) * dt``. float32 or float64, any device; outputs follow it.
        std: ``(..., T, 2)`` per-step standard deviations (>= 0), independent across quantities and steps.
            Required for ``paper``, ``independent``, ``ekf``; ignored (may be ``None``) for ``uniform`` and
            ``learnable``.
        init: :class:`InitialState` or a dict with ``vx0``, ``vy0`` (m/s), ``heading0`` (rad), ``length``
            (m), each ``(...)`` or broadcastable to it. Position starts at (0, 0) with zero variance.
        dt: Euler step, s (> 0).
        variance: ``"paper"``, ``"independent"``, ``"ekf"``, ``"uniform"`` or ``"learnable"``.
        learned: for ``learnable`` only, ``(log_std (..., T, 2), rho (..., T))`` predicted directly; passed
            through unchanged (clamp them first, e.g. with :func:`decode_raw`).
        min_length: floor of the bicycle length, m.

    Returns:
        :class:`RolloutResult` with ``mu``, ``log_std`` ``(..., T, 2)``, ``rho`` ``(..., T)``, ``vel``
        ``(..., T, 2)``; ``.to_mtr()`` gives ``(..., T, 7)``.
    """
    form = get_formulation(formulation)
    check_variance(variance)
    check_variance_for(form, variance)
    dt = check_dt(dt)
    _check_pair("mean", mean, form)
    tinit = resolve_init(init, mean.shape[:-2], mean, min_length=min_length)
    return rollout_resolved(form, mean, std, tinit, dt, variance, learned)
