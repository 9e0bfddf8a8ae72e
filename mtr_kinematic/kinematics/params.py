"""Names, defaults and numeric bounds of the kinematic core, in one place.

Every bound that :func:`mtr_kinematic.kinematics.decode_raw` applies to raw network outputs, and every
floor that :func:`mtr_kinematic.kinematics.rollout` applies to its outputs, is a constant here, so the
README, the heads' config validation and the tests refer to the same numbers.

Units: metres (m), seconds (s), radians (rad). "Linear" quantities are velocities (m/s), speeds (m/s)
and accelerations (m/s^2); "angular" ones are headings and steering angles (rad).
"""

from __future__ import annotations

import math

#: The paper's four kinematic formulations (what the head predicts per step), the built-in entries of the
#: formulation registry (:func:`~.formulation.formulation_names` lists every registered one):
#: F1 (vx, vy) m/s; F2 (ax, ay) m/s^2; F3 (speed m/s, heading rad); F4 (acceleration m/s^2, steering rad).
FORMULATIONS: tuple[str, ...] = ("F1", "F2", "F3", "F4")

#: Variance propagation modes. ``paper``: the printed equations; ``independent``: the same
#: linearisation with every variance added in quadrature; ``ekf``: full state covariance through the
#: Jacobians of the Euler step (gives rho); ``uniform``: DKM, deterministic mean, sigma = 1 m, rho = 0;
#: ``learnable``: DKM, deterministic mean, log sigma_x, log sigma_y and rho given directly per step.
VARIANCE_MODES: tuple[str, ...] = ("paper", "independent", "ekf", "uniform", "learnable")

#: Modes that propagate the predicted per-step standard deviations (need ``std``).
PROPAGATING_MODES: tuple[str, ...] = ("paper", "independent", "ekf")

#: Euler time step of WOMD / MTR (s); 80 future steps cover 8 s.
DEFAULT_DT: float = 0.1

#: Steering bound (rad) used by :func:`decode_raw`: delta = bound * tanh(raw). pi/4 (45 deg) keeps
#: tan(delta) <= 1 and sec^2(delta) <= 2, i.e. a turning radius of at least one agent length.
DEFAULT_STEER_BOUND: float = math.pi / 4

#: Largest steering bound accepted (rad); tan() must stay finite.
MAX_STEER_BOUND: float = 1.5

#: Floor of the bicycle-model length L (m) so that 1 / L stays finite (pedestrian boxes are ~0.5-1 m).
MIN_LENGTH: float = 1.0

#: Floor added to every decoded per-step standard deviation (in the quantity's unit):
#: std = softplus(raw) + STD_FLOOR.
STD_FLOOR: float = 1e-3

#: Ceiling of decoded standard deviations of linear quantities (m/s, m/s^2).
STD_MAX: float = 50.0

#: Ceiling of decoded standard deviations of angular quantities (rad).
ANGLE_STD_MAX: float = 1.0

#: Bound of decoded velocity components and speeds (m/s): mean = clamp(raw, -MAX_SPEED, MAX_SPEED).
#: Also applied to the initial velocity by :func:`decode_raw`.
MAX_SPEED: float = 100.0

#: Bound of decoded accelerations (m/s^2): mean = clamp(raw, -MAX_ACCEL, MAX_ACCEL).
MAX_ACCEL: float = 30.0

#: Bound of decoded F3 headings (rad, relative to the initial heading): clamp(raw, -HEADING_BOUND, HEADING_BOUND).
HEADING_BOUND: float = 2.0 * math.pi

#: Position standard deviation floor (m), added in quadrature to sigma_x and sigma_y by every propagating
#: mode, so that log sigma stays finite at zero input variance and |rho| < 1 for a rank-deficient covariance.
POSITION_STD_FLOOR: float = 1e-4

#: |rho| is clamped to at most this value (a guard against float round-off only).
RHO_MAX: float = 1.0 - 1e-6

#: DKM ``uniform``: log sigma of both position coordinates (sigma = 1 m), rho = 0.
UNIFORM_LOG_STD: float = 0.0

#: DKM ``learnable``: :func:`decode_raw` clamps the directly predicted log sigma into this range, the range
#: MTR's GMM loss clips to (sigma from 0.2 m to ~148 m).
LEARNED_LOG_STD_RANGE: tuple[float, float] = (-1.609, 5.0)

#: DKM ``learnable``: :func:`decode_raw` clamps the directly predicted rho to +-LEARNED_RHO_LIMIT, as MTR's loss.
LEARNED_RHO_LIMIT: float = 0.5


def check_variance(variance: str) -> str:
    """Return ``variance`` if it is one of :data:`VARIANCE_MODES`, else raise ``ValueError`` naming them."""
    if variance not in VARIANCE_MODES:
        raise ValueError(f"unknown variance mode {variance!r}; allowed: {', '.join(VARIANCE_MODES)}")
    return variance
