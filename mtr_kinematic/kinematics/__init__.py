"""Stochastic kinematic rollouts: per-step Gaussians of kinematic quantities -> Gaussian positions.

Pure tensor math (no model code, no MTR import), differentiable, float32/float64, CPU/CUDA, vectorised
over time with cumulative sums (no Python loop over agents, modes or steps; only :func:`inverse`'s bounded
F2 / F4 fits recurse over the steps, vectorised over everything else). Agent frame (the centre
agent at the origin, facing +x), metres, m/s, rad; output step ``k`` is ``(k + 1) * dt`` after now.

Formulations: ``F1`` (vx, vy), ``F2`` (ax, ay), ``F3`` (speed, heading), ``F4`` (acceleration, steering;
bicycle model with the agent length), one :class:`Formulation` object per module (:mod:`.f1_velocity`,
:mod:`.f2_acceleration`, :mod:`.f3_speed_heading`, :mod:`.f4_bicycle`) in one registry
(:func:`get_formulation`, :func:`register_formulation`; see :mod:`.formulation`). Everything below takes a
registered name or the object. Variance modes: ``paper``, ``independent``, ``ekf``, and the DKM
modes ``uniform`` and ``learnable`` (see :mod:`.variance` and ``docs/kinematics.md``).

Example::

    import torch
    from mtr_kinematic.kinematics import InitialState, rollout, decode_raw, num_raw_channels

    T = 80
    mean = torch.zeros(3, T, 2); mean[..., 0] = 10.0          # F3: 10 m/s, heading 0
    std = torch.full((3, T, 2), 0.05)                          # sigma_s = 0.05 m/s, sigma_theta = 0.05 rad
    init = InitialState(vx0=torch.full((3,), 10.0), vy0=torch.zeros(3),
                        heading0=torch.zeros(3), length=torch.full((3,), 4.5))
    out = rollout("F3", mean, std, init, dt=0.1, variance="ekf")
    out.mu.shape, out.log_std.shape, out.rho.shape, out.to_mtr().shape
    # (3, 80, 2), (3, 80, 2), (3, 80), (3, 80, 7)

    # from a reg head's raw output (N*Q, T, P):
    P = num_raw_channels("F4", "paper")                        # 4
    raw = torch.randn(3, T, P, requires_grad=True)
    pred_trajs = decode_raw("F4", "paper", raw, init).to_mtr() # (3, 80, 7), finite, differentiable

``decode_raw(..., residual=True)`` predicts relative to the current state (zero raw output = constant
velocity). :func:`inverse` fits the per-step quantities of a formulation to a trajectory.

``learnable`` takes the directly predicted log sigma and rho: ``rollout(..., variance="learnable",
learned=(log_std (..., T, 2), rho (..., T)))``; :func:`decode_raw` clamps them to MTR's loss ranges.
"""

from __future__ import annotations

from . import f1_velocity, f2_acceleration, f3_speed_heading, f4_bicycle  # noqa: F401  (register the four)
from .decode import decode_actions, decode_raw, num_raw_channels
from .formulation import (
    INITIAL_QUANTITIES,
    KINDS,
    Fit,
    Formulation,
    formulation_names,
    get_formulation,
    register_formulation,
    unregister_formulation,
)
from .inverse import InverseResult, inverse
from .params import (
    ANGLE_STD_MAX,
    DEFAULT_DT,
    DEFAULT_STEER_BOUND,
    FORMULATIONS,
    HEADING_BOUND,
    LEARNED_LOG_STD_RANGE,
    LEARNED_RHO_LIMIT,
    MAX_ACCEL,
    MAX_SPEED,
    MAX_STEER_BOUND,
    MIN_LENGTH,
    POSITION_STD_FLOOR,
    PROPAGATING_MODES,
    RHO_MAX,
    STD_FLOOR,
    STD_MAX,
    UNIFORM_LOG_STD,
    VARIANCE_MODES,
    check_variance,
)
from .rollout import rollout
from .state import InitialState, RolloutResult, motion_heading, signed_speed

__all__ = [
    "Formulation",
    "Fit",
    "KINDS",
    "INITIAL_QUANTITIES",
    "get_formulation",
    "register_formulation",
    "unregister_formulation",
    "formulation_names",
    "rollout",
    "inverse",
    "InverseResult",
    "decode_raw",
    "decode_actions",
    "num_raw_channels",
    "InitialState",
    "RolloutResult",
    "signed_speed",
    "motion_heading",
    "check_variance",
    "FORMULATIONS",
    "VARIANCE_MODES",
    "PROPAGATING_MODES",
    "DEFAULT_DT",
    "DEFAULT_STEER_BOUND",
    "MAX_STEER_BOUND",
    "MIN_LENGTH",
    "STD_FLOOR",
    "STD_MAX",
    "ANGLE_STD_MAX",
    "MAX_SPEED",
    "MAX_ACCEL",
    "HEADING_BOUND",
    "POSITION_STD_FLOOR",
    "RHO_MAX",
    "UNIFORM_LOG_STD",
    "LEARNED_LOG_STD_RANGE",
    "LEARNED_RHO_LIMIT",
]
