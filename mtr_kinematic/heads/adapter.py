"""The kinematic adapter: raw reg-head outputs -> MTR's 7-channel trajectory rows.

It is the last module of a reg head (``nn.Sequential(*mlp, KinematicAdapter(...))``). It has no
parameters, so the MLP's state_dict keys stay those of MTR's ``build_mlps`` heads, and because the
decoder loop only consumes the flattened 7-channel output, it works inside upstream's ``MTRDecoder``,
the portable one, and forks of either, without copying their forward code.
"""

from __future__ import annotations

import torch
from torch import nn

from mtr_kinematic.heads.config import KinematicsConfig, TypeRollout
from mtr_kinematic.kinematics import InitialState, decode_raw


def _row_tensor(init: InitialState, field: str) -> torch.Tensor:
    """``init.<field>`` ``(N,)``: the decoder always sets tensors (no conversion: ``torch.as_tensor`` would move a
    tensor to the default device)."""
    value = getattr(init, field)
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"KinematicAdapter: initial state field {field} must be a tensor of shape (N,), got {value!r}")
    return value


class KinematicAdapter(nn.Module):
    """Map (R, F * P) raw outputs to (R, F * 7) = (mu_x, mu_y, log sigma_x, log sigma_y, rho, vx, vy) per step.

    R rows are ``repeat`` consecutive rows per initial state (centre-major: the decoder's N * Q rows,
    with the state of centre n repeated for its Q queries; the dense head uses ``repeat = 1``).
    Positions start at the origin of the row's frame (the decoder adds offsets where MTR does).

    With ``KINEMATICS.PER_TYPE`` each row is rolled out with its centre object's type's formulation,
    variance mode, residual flag and steering bound: P is the largest of the types' raw channels (a
    type with fewer reads the first ones), every distinct rollout runs on all rows and each row keeps
    its type's (static shapes, no host sync; at most three rollouts).

    Args:
        cfg: the validated ``KINEMATICS`` block.
        num_future_frames: F.
    """

    def __init__(self, cfg: KinematicsConfig, num_future_frames: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.num_future_frames = int(num_future_frames)
        self.num_raw = cfg.num_raw
        self._init: InitialState | None = None
        self._types: torch.Tensor | None = None

    @property
    def out_channels(self) -> int:
        """Width of the MLP output this adapter expects: F * P."""
        return self.num_future_frames * self.num_raw

    def set_initial_state(self, init: InitialState | None, types: torch.Tensor | None = None) -> None:
        """Set (or clear, with None) the initial state used by the next forward; fields (N,).

        ``types``: (N,) int64 index into :data:`~mtr_kinematic.heads.config.OBJECT_TYPES` of each centre
        object's type; required with ``PER_TYPE``, ignored without.
        """
        self._init = init
        self._types = types

    def extra_repr(self) -> str:
        c = self.cfg
        kinds = (
            "/".join(f"{r.formulation}-{r.variance}{'-residual' if r.residual else ''}" for r in c.per_type)
            if c.per_type
            else f"formulation={c.formulation}, variance={c.variance}, residual={c.residual}"
        )
        return f"{kinds}, dt={c.dt}, F={self.num_future_frames}, P={self.num_raw}"

    def _decode(self, spec: TypeRollout, raw: torch.Tensor, init: InitialState) -> torch.Tensor:
        kwargs = {} if spec.steer_bound is None else {"steer_bound": spec.steer_bound}
        result = decode_raw(
            spec.formulation,
            spec.variance,
            raw[..., : spec.num_raw],
            init,
            dt=self.cfg.dt,
            residual=spec.residual,
            **kwargs,
        )
        return result.to_mtr()

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        """raw (R, F * P) -> (R, F * 7), agent frame, metres / m/s."""
        if self._init is None:
            raise RuntimeError(
                "KinematicAdapter has no initial state: the kinematic decoder sets it in forward(); "
                "call the decoder, not the reg head alone, or call set_initial_state() first"
            )
        init, types, per_type = self._init, self._types, self.cfg.per_type
        if per_type is not None and types is None:
            raise RuntimeError(
                "KinematicAdapter with KINEMATICS.PER_TYPE needs the centre objects' types: "
                "set_initial_state(init, types)"
            )
        rows = raw.shape[0]
        fields = {f: _row_tensor(init, f) for f in ("vx0", "vy0", "heading0", "length")}
        n = fields["vx0"].shape[0]
        if n == 0 or rows % n != 0:
            raise ValueError(f"KinematicAdapter: {rows} rows are not a multiple of {n} initial states")
        repeat = rows // n
        if repeat != 1:
            init = InitialState(**{f: t.repeat_interleave(repeat, dim=0) for f, t in fields.items()})
            if types is not None:
                types = types.repeat_interleave(repeat, dim=0)
        raw = raw.view(rows, self.num_future_frames, self.num_raw)
        if per_type is None or types is None:
            out = self._decode(self.cfg.default_rollout, raw, init)
        else:
            out = self._decode_per_type(raw, init, types, per_type)
        return out.reshape(rows, self.num_future_frames * 7)

    def _decode_per_type(
        self, raw: torch.Tensor, init: InitialState, types: torch.Tensor, per_type: tuple[TypeRollout, ...]
    ) -> torch.Tensor:
        """Each distinct rollout on every row ``(R, F, P)``; each row keeps its type's ``(R, F, 7)``."""
        rollouts = self.cfg.rollouts
        out = self._decode(rollouts[0], raw, init)
        for spec in rollouts[1:]:
            decoded = self._decode(spec, raw, init)
            mine = torch.zeros_like(types, dtype=torch.bool)
            for index, type_spec in enumerate(per_type):
                if type_spec == spec:
                    mine = mine | (types == index)
            out = torch.where(mine[:, None, None], decoded, out)
        return out
