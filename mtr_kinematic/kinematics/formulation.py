"""What a kinematic formulation is, and the registry that names them.

A :class:`Formulation` is everything the package knows about one kinematic model, in one object: the two
per-step quantities and their bounds, how raw network outputs decode to them, the residual reference, the
deterministic Euler rollout of their means, the propagation of their variances to positions under each
mode it supports, the inverse fit, and the initial-state quantities it reads. :func:`~.rollout.rollout`,
:func:`~.decode.decode_raw`, :func:`~.inverse.inverse`, the heads' config and the representation-error
tool dispatch through :func:`get_formulation`; none of them compares formulation names.

The four of the paper live one per module (:mod:`.f1_velocity`, :mod:`.f2_acceleration`,
:mod:`.f3_speed_heading`, :mod:`.f4_bicycle`) and are registered when :mod:`mtr_kinematic.kinematics` is
imported. A new formulation is one subclass and one :func:`register_formulation` call; the heads accept
its name in ``KINEMATICS.FORMULATION`` from then on (see ``docs/kinematics.md``).

Shapes and frames used throughout: per-step quantities ``(..., T, 2)`` (the last axis is
:attr:`Formulation.quantities`), their standard deviations the same, positions and velocities
``(..., T, 2)`` in the agent frame (m, m/s), initial-state fields ``(...)``; step ``k`` is at
``(k + 1) * dt`` after now.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from mtr_kinematic.utils.class_registry import Registry

from .params import (
    ANGLE_STD_MAX,
    HEADING_BOUND,
    MAX_ACCEL,
    MAX_SPEED,
    PROPAGATING_MODES,
    STD_MAX,
)
from .state import TensorInit
from .steps import MeanPath, Moments

#: How a quantity is bounded when decoded (:meth:`Formulation.decode_mean`): ``speed`` (m/s,
#: ``+-MAX_SPEED``), ``accel`` (m/s^2, ``+-MAX_ACCEL``), ``heading`` (rad, ``+-HEADING_BOUND``), ``steer``
#: (rad, ``steer_bound * tanh``). ``heading`` and ``steer`` are angles: their std is capped at
#: ``ANGLE_STD_MAX``, the others' at ``STD_MAX``.
KINDS: tuple[str, ...] = ("speed", "accel", "heading", "steer")
ANGLE_KINDS: tuple[str, ...] = ("heading", "steer")

#: The initial-state quantities a formulation can read (:attr:`Formulation.needs`): ``velocity``
#: (vx0, vy0), ``speed`` (the signed speed from the velocity and heading0), ``heading`` (heading0) and
#: ``length`` (the bicycle length L).
INITIAL_QUANTITIES: tuple[str, ...] = ("velocity", "speed", "heading", "length")


@dataclass
class Fit:
    """What :meth:`Formulation.fit` returns for a trajectory ``(..., T, 2)``.

    Attributes:
        actions: ``(..., T, 2)`` per-step quantities within the decoder's bounds.
        bound: ``(..., T, 2)`` bool, True where quantity 1 / 2's bound bound at that step.
        reverse: ``(..., T)`` bool, True where the fitted speed is negative (always False for a formulation
            without a signed speed).
    """

    actions: Tensor
    bound: Tensor
    reverse: Tensor


def _bound_mean(kind: str, raw: Tensor, steer_bound: float) -> Tensor:
    if kind == "speed":
        return torch.clamp(raw, -MAX_SPEED, MAX_SPEED)
    if kind == "accel":
        return torch.clamp(raw, -MAX_ACCEL, MAX_ACCEL)
    if kind == "heading":
        return torch.clamp(raw, -HEADING_BOUND, HEADING_BOUND)
    return steer_bound * torch.tanh(raw)


class Formulation:
    """One kinematic formulation. Subclasses set the class attributes and implement the three methods
    :meth:`mean_path`, :meth:`position_moments` and :meth:`fit`; decoding follows from :attr:`kinds`.

    Attributes:
        name: the registry key and ``KINEMATICS.FORMULATION`` value (upper case, e.g. ``"F3"``).
        quantities: names and units of the two per-step quantities, e.g. ``("speed [m/s]", "heading [rad]")``.
        kinds: the bound kind of each quantity, from :data:`KINDS`.
        needs: the initial-state quantities it reads, from :data:`INITIAL_QUANTITIES`.
        variances: the propagating variance modes (of ``paper``, ``independent``, ``ekf``) that
            :meth:`position_moments` implements; the DKM modes ``uniform`` and ``learnable`` need nothing of
            the formulation and work with every one.
        signed_speed: its speed can be negative (a reversing agent); :attr:`Fit.reverse` is meaningful.
        zero_output: what an all-zero raw output rolls out to, without and with ``RESIDUAL`` (for docs).
    """

    name: ClassVar[str]
    quantities: ClassVar[tuple[str, str]]
    kinds: ClassVar[tuple[str, str]]
    needs: ClassVar[tuple[str, ...]]
    variances: ClassVar[tuple[str, ...]] = PROPAGATING_MODES
    signed_speed: ClassVar[bool] = False
    zero_output: ClassVar[tuple[str, str]] = ("", "")

    # --- decoding ------------------------------------------------------------------------------------

    def decode_mean(self, raw: Tensor, steer_bound: float, base: Optional[Tensor] = None) -> Tensor:
        """Raw means ``(..., T, 2)`` -> bounded quantities ``(..., T, 2)``.

        ``base`` ``(..., 1, 2)`` (optional, the residual reference of :meth:`residual_reference`) is added
        before the bounds, so the bounds apply to the sum.
        """
        if base is not None:
            raw = raw + base
        k1, k2 = self.kinds
        if k1 == k2:  # one op on both channels
            return _bound_mean(k1, raw, steer_bound)
        return torch.stack(
            [_bound_mean(k1, raw[..., 0], steer_bound), _bound_mean(k2, raw[..., 1], steer_bound)], dim=-1
        )

    def decode_std(self, raw: Tensor, std_floor: float) -> Tensor:
        """Raw stds ``(..., T, 2)`` -> ``min(softplus(raw) + std_floor, ceiling)`` per quantity's kind."""
        ceilings = [ANGLE_STD_MAX if k in ANGLE_KINDS else STD_MAX for k in self.kinds]
        std = F.softplus(raw) + std_floor
        if ceilings[0] == ceilings[1]:
            return torch.clamp(std, max=ceilings[0])
        return torch.stack(
            [torch.clamp(std[..., 0], max=ceilings[0]), torch.clamp(std[..., 1], max=ceilings[1])], dim=-1
        )

    def residual_reference(self, init: TensorInit) -> tuple[Optional[Tensor], TensorInit]:
        """For ``RESIDUAL``: ``(base, init)``, the ``(...,  2)`` reference added to the raw means (None: none)
        and the initial state to roll out from, chosen so that a zero raw output is constant velocity.

        The default (no reference, the same state) suits a formulation whose zero output already is.
        """
        return None, init

    # --- the model -----------------------------------------------------------------------------------

    def mean_path(self, mean: Tensor, init: TensorInit, dt: float) -> MeanPath:
        """Deterministic Euler rollout of the per-step means ``(..., T, 2)`` from ``init`` (fields ``(...)``)."""
        raise NotImplementedError

    def position_moments(self, variance: str, std: Tensor, path: MeanPath, init: TensorInit, dt: float) -> Moments:
        """Position ``(var (..., T, 2), cov_xy (..., T) or None)``, m^2, of independent Gaussian per-step
        quantities with standard deviations ``std`` ``(..., T, 2)`` under ``variance`` (one of
        :attr:`variances`), linearised at ``path`` (this formulation's :meth:`mean_path`)."""
        raise NotImplementedError

    def fit(self, target: Tensor, init: TensorInit, dt: float, *, steer_bound: float, min_heading_speed: float) -> Fit:
        """The per-step quantities whose mean rollout from ``init`` reproduces ``target`` ``(..., T, 2)``
        (a complete trajectory, agent frame, m), within the decoder's bounds (``steer_bound`` for a
        ``steer`` quantity). ``min_heading_speed``: m/s below which a step does not decide forward
        against reverse (formulations with a signed speed)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<formulation {self.name}: {', '.join(self.quantities)}>"


#: Every registered formulation by name. Use :func:`register_formulation` / :func:`get_formulation`.
_REGISTRY: Registry = Registry("kinematic formulation")


def _validate(formulation: Formulation) -> None:
    cls = type(formulation).__name__
    name = getattr(formulation, "name", None)
    if not isinstance(name, str) or not name or name != name.upper():
        raise ValueError(
            f"{cls}.name must be a non-empty upper-case string (the KINEMATICS.FORMULATION value), got {name!r}"
        )
    for attr, allowed in (("kinds", KINDS), ("needs", INITIAL_QUANTITIES), ("variances", PROPAGATING_MODES)):
        values = getattr(formulation, attr, None)
        if not isinstance(values, tuple) or any(v not in allowed for v in values):
            raise ValueError(f"{cls}.{attr} must be a tuple of {list(allowed)}, got {values!r}")
    if len(formulation.kinds) != 2 or len(getattr(formulation, "quantities", ())) != 2:
        raise ValueError(
            f"{cls}: a formulation has two per-step quantities; set quantities and kinds to two "
            f"entries each, got {getattr(formulation, 'quantities', None)!r} and {formulation.kinds!r}"
        )
    for method in ("mean_path", "position_moments", "fit"):
        if getattr(type(formulation), method) is getattr(Formulation, method):
            raise ValueError(f"{cls} must implement Formulation.{method}")


def register_formulation(formulation: Formulation) -> Formulation:
    """Add ``formulation`` (an instance) under its :attr:`~Formulation.name` and return it.

    Raises:
        KeyError: another formulation holds the name (registering the same object again is a no-op).
        ValueError: a class attribute is missing or outside its allowed values, or a method is missing.
    """
    _validate(formulation)
    return _REGISTRY.register(formulation, formulation.name)


def unregister_formulation(name: str) -> None:
    """Remove a formulation that :func:`register_formulation` added (tests and notebooks)."""
    if name not in _REGISTRY:
        raise KeyError(f"no kinematic formulation {name!r} is registered; registered: {formulation_names()}")
    dict.pop(_REGISTRY, name)


def formulation_names() -> tuple[str, ...]:
    """The registered formulations' names, in registration order (the paper's four first)."""
    return tuple(_REGISTRY)


def get_formulation(formulation: "str | Formulation") -> Formulation:
    """The registered :class:`Formulation` named ``formulation`` (an instance is returned as it is).

    Raises:
        ValueError: no formulation has that name; the message lists the registered ones.
    """
    if isinstance(formulation, Formulation):
        return formulation
    found: Optional[Formulation] = _REGISTRY.get(formulation) if isinstance(formulation, str) else None
    if found is None:
        described = ", ".join(
            f"{f.name} {' + '.join(q.split(' [')[0] for q in f.quantities)}" for f in _REGISTRY.values()
        )
        raise ValueError(
            f"unknown kinematic formulation {formulation!r}; allowed: {', '.join(_REGISTRY)} ({described})"
        )
    return found


def check_variance_for(formulation: Formulation, variance: str) -> None:
    """Raise ``ValueError`` when ``variance`` is a propagating mode ``formulation`` does not implement."""
    if variance in PROPAGATING_MODES and variance not in formulation.variances:
        raise ValueError(
            f"formulation {formulation.name} does not implement variance={variance!r}; it has "
            f"{list(formulation.variances)} (and the DKM modes uniform, learnable)"
        )
