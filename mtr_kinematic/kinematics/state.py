"""The initial state of a rollout and the result it produces.

Frame: MTR's agent-centric frame of the row's centre agent (origin at its current position, +x along its
current heading). Every rollout starts at position (0, 0) with zero position variance; the initial
velocity, heading and length are known exactly (zero variance).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Mapping, Union

import torch
from torch import Tensor

from .params import MIN_LENGTH

ScalarOrTensor = Union[float, int, Tensor]
#: What ``rollout`` / ``decode_raw`` / ``inverse`` accept as an initial state.
InitLike = Union["InitialState", Mapping[str, ScalarOrTensor]]

_FIELDS = ("vx0", "vy0", "heading0", "length")


@dataclass
class InitialState:
    """Current state of each row's agent, every field of shape ``(...)`` (or broadcastable to it).

    Attributes:
        vx0: velocity along x at the current step, m/s, agent frame.
        vy0: velocity along y at the current step, m/s, agent frame.
        heading0: heading at the current step, rad, agent frame (0 for the centre agent). F3 adds it to the
            predicted headings; F4 integrates the heading from it. F1/F2 do not use it.
        length: agent box length, m, used as the bicycle-model length L of F4 (floored at ``MIN_LENGTH``).
    """

    vx0: ScalarOrTensor
    vy0: ScalarOrTensor
    heading0: ScalarOrTensor = 0.0
    length: ScalarOrTensor = 4.5

    @classmethod
    def from_any(cls, init: Union["InitialState", Mapping[str, ScalarOrTensor]]) -> "InitialState":
        """Accept an :class:`InitialState` or a mapping with the keys ``vx0, vy0, heading0, length``."""
        if isinstance(init, InitialState):
            return init
        if isinstance(init, Mapping):
            missing = [k for k in ("vx0", "vy0") if k not in init]
            unknown = [k for k in init if k not in _FIELDS]
            if missing or unknown:
                raise ValueError(
                    f"init: missing keys {missing} / unknown keys {unknown}; allowed keys: {', '.join(_FIELDS)} "
                    "(vx0, vy0 required; heading0 defaults to 0, length to 4.5 m)"
                )
            return cls(**{k: init[k] for k in _FIELDS if k in init})
        raise TypeError(f"init must be an InitialState or a dict with keys {_FIELDS}, got {type(init).__name__}")


@dataclass
class TensorInit:
    """:class:`InitialState` resolved to tensors of one batch shape ``(...)``, dtype and device (internal)."""

    vx0: Tensor
    vy0: Tensor
    heading0: Tensor
    length: Tensor  # already floored at min_length
    speed0: Tensor  # signed initial speed, see :func:`signed_speed`

    def with_heading(self, heading0: Tensor) -> "TensorInit":
        """The same state with another heading ``(...)`` rad (the signed speed recomputed for it)."""
        return TensorInit(self.vx0, self.vy0, heading0, self.length, signed_speed(self.vx0, self.vy0, heading0))


def signed_speed(vx: Tensor, vy: Tensor, heading: Tensor) -> Tensor:
    """Signed speed ``s0 = sign(v . h) * |v|`` with ``h = (cos heading, sin heading)``, sign(0) = +1.

    For the centre agent (heading 0) this is ``|v0|`` signed by ``vx0``, so a reversing agent starts with a
    negative speed. The gradient is finite (zero) at ``v = 0``.

    Shapes: all ``(...)``; returns ``(...)``, m/s.
    """
    n2 = vx * vx + vy * vy
    positive = n2 > 0
    norm = torch.where(positive, torch.sqrt(torch.where(positive, n2, torch.ones_like(n2))), torch.zeros_like(n2))
    along = vx * torch.cos(heading) + vy * torch.sin(heading)
    sign = torch.where(along < 0, -torch.ones_like(along), torch.ones_like(along))
    return sign * norm


def motion_heading(vx: Tensor, vy: Tensor, heading: Tensor) -> Tensor:
    """The heading ``psi`` along which the signed speed moves the agent at ``v = (vx, vy)``.

    ``signed_speed(vx, vy, heading) * (cos psi, sin psi) = (vx, vy)``: ``psi`` is the direction of ``v``
    (moving forward) or of ``-v`` (reversing), whichever is within pi/2 of ``heading``, and ``heading``
    itself where ``v = 0``. The gradient is finite (zero) at ``v = 0``.

    Shapes: all ``(...)``; returns ``(...)``, rad, ``heading + rel`` with ``|rel| <= pi/2``.
    """
    c, s = torch.cos(heading), torch.sin(heading)
    along = vx * c + vy * s  # v in the frame of heading
    across = -vx * s + vy * c
    moving = (vx * vx + vy * vy) > 0
    flip = torch.where(along < 0, -torch.ones_like(along), torch.ones_like(along))
    rel = torch.atan2(
        torch.where(moving, flip * across, torch.zeros_like(across)),
        torch.where(moving, flip * along, torch.ones_like(along)),
    )
    return heading + rel


def resolve_init(
    init: Union[InitialState, Mapping[str, ScalarOrTensor]],
    batch_shape: torch.Size,
    like: Tensor,
    min_length: float = MIN_LENGTH,
) -> TensorInit:
    """Broadcast the fields of ``init`` to ``batch_shape`` with ``like``'s dtype and device.

    Raises ``ValueError`` naming the field when a field does not broadcast to ``batch_shape``.
    """
    state = InitialState.from_any(init)
    out = {}
    for f in fields(state):
        value = getattr(state, f.name)
        t = torch.as_tensor(value, dtype=like.dtype, device=like.device)
        try:
            out[f.name] = torch.broadcast_to(t, batch_shape)
        except RuntimeError as err:
            raise ValueError(
                f"init.{f.name} has shape {tuple(t.shape)}, which does not broadcast to the batch shape "
                f"{tuple(batch_shape)} of mean[..., T, 2]; give one value per row (shape (...))"
            ) from err
    length = torch.clamp(out["length"], min=min_length)
    speed0 = signed_speed(out["vx0"], out["vy0"], out["heading0"])
    return TensorInit(out["vx0"], out["vy0"], out["heading0"], length, speed0)


@dataclass
class RolloutResult:
    """Gaussian position forecast of a rollout, agent frame.

    Attributes:
        mu: ``(..., T, 2)`` mean position (x, y), m.
        log_std: ``(..., T, 2)`` log sigma_x, log sigma_y, log(m).
        rho: ``(..., T)`` x-y correlation coefficient, in (-1, 1).
        vel: ``(..., T, 2)`` mean velocity (vx, vy) at each output step, m/s, from the same kinematics.

    Output step ``k`` (0-based) is ``(k + 1) * dt`` after the current frame.
    """

    mu: Tensor
    log_std: Tensor
    rho: Tensor
    vel: Tensor

    def to_mtr(self) -> Tensor:
        """MTR's 7-channel layout ``(..., T, 7) = (mu_x, mu_y, log sigma_x, log sigma_y, rho, vx, vy)``."""
        return torch.cat([self.mu, self.log_std, self.rho.unsqueeze(-1), self.vel], dim=-1)

    @property
    def std(self) -> Tensor:
        """``(..., T, 2)`` sigma_x, sigma_y, m."""
        return torch.exp(self.log_std)

    def covariance(self) -> Tensor:
        """``(..., T, 2, 2)`` position covariance, m^2."""
        sx, sy = self.std.unbind(-1)
        cxy = self.rho * sx * sy
        row0 = torch.stack([sx * sx, cxy], dim=-1)
        row1 = torch.stack([cxy, sy * sy], dim=-1)
        return torch.stack([row0, row1], dim=-2)
