"""The kinematic adapter: raw reg-head outputs -> MTR's 7-channel trajectory rows.

It is the last module of a reg head (``nn.Sequential(*mlp, KinematicAdapter(...))``). It has no
parameters, so the MLP's state_dict keys stay those of MTR's ``build_mlps`` heads, and because the
decoder loop only consumes the flattened 7-channel output, it works inside upstream's ``MTRDecoder``,
the portable one, and forks of either, without copying their forward code.
"""
from __future__ import annotations

import torch
from torch import nn

from mtr_kinematic.heads.config import KinematicsConfig
from mtr_kinematic.kinematics import InitialState, decode_raw, num_raw_channels


class KinematicAdapter(nn.Module):
    """Map (R, F * P) raw outputs to (R, F * 7) = (mu_x, mu_y, log sigma_x, log sigma_y, rho, vx, vy) per step.

    R rows are ``repeat`` consecutive rows per initial state (centre-major: the decoder's N * Q rows,
    with the state of centre n repeated for its Q queries; the dense head uses ``repeat = 1``).
    Positions start at the origin of the row's frame (the decoder adds offsets where MTR does).

    Args:
        cfg: the validated ``KINEMATICS`` block.
        num_future_frames: F.
    """

    def __init__(self, cfg: KinematicsConfig, num_future_frames: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.num_future_frames = int(num_future_frames)
        self.num_raw = num_raw_channels(cfg.formulation, cfg.variance)
        self._init: InitialState | None = None

    @property
    def out_channels(self) -> int:
        """Width of the MLP output this adapter expects: F * P."""
        return self.num_future_frames * self.num_raw

    def set_initial_state(self, init: InitialState | None) -> None:
        """Set (or clear, with None) the initial state used by the next forward; fields (N,)."""
        self._init = init

    def extra_repr(self) -> str:
        c = self.cfg
        return f"formulation={c.formulation}, variance={c.variance}, dt={c.dt}, F={self.num_future_frames}, P={self.num_raw}"

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        """raw (R, F * P) -> (R, F * 7), agent frame, metres / m/s."""
        if self._init is None:
            raise RuntimeError(
                "KinematicAdapter has no initial state: the kinematic decoder sets it in forward(); "
                "call the decoder, not the reg head alone, or call set_initial_state() first"
            )
        init = self._init
        rows = raw.shape[0]
        n = init.vx0.shape[0]
        if n == 0 or rows % n != 0:
            raise ValueError(f"KinematicAdapter: {rows} rows are not a multiple of {n} initial states")
        repeat = rows // n
        if repeat != 1:
            init = InitialState(**{f: getattr(init, f).repeat_interleave(repeat, dim=0)
                                   for f in ("vx0", "vy0", "heading0", "length")})
        raw = raw.view(rows, self.num_future_frames, self.num_raw)
        kwargs = {} if self.cfg.steer_bound is None else {"steer_bound": self.cfg.steer_bound}
        result = decode_raw(self.cfg.formulation, self.cfg.variance, raw, init, dt=self.cfg.dt, **kwargs)
        return result.to_mtr().reshape(rows, self.num_future_frames * 7)
