"""Initial kinematic states read from MTR's ``input_dict`` (agent-centric frame of each row's centre).

Attribute channels of ``obj_trajs`` (N, N_obj, T_past, 29) used here (see the dataset docs):
3 = box length (m), 23/24 = sin/cos of the heading relative to the centre's heading,
25/26 = (vx, vy) in the centre's frame (m/s). The current step is the last past step (index -1).
"""
from __future__ import annotations

import numpy as np
import torch

from mtr_kinematic.heads.config import KinematicsConfig
from mtr_kinematic.kinematics import InitialState

_LENGTH, _SIN, _COS, _VX, _VY = 3, 23, 24, 25, 26


def _wheelbase(box_length: torch.Tensor, cfg: KinematicsConfig) -> torch.Tensor:
    """The bicycle model's L (..., ) from the box length by ``cfg.wheelbase_rule``."""
    if cfg.wheelbase_rule == "length":
        return box_length
    if cfg.wheelbase_rule == "scaled":
        return box_length * cfg.wheelbase_value
    return torch.full_like(box_length, cfg.wheelbase_value)


def _as_tensor(x, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    return x.to(device=device, dtype=dtype)


def center_initial_state(
    input_dict: dict, cfg: KinematicsConfig, device: torch.device, dtype: torch.dtype = torch.float32
) -> InitialState:
    """State of each row's centre object at the current step, fields of shape (N,).

    Velocity is the centre's (vx, vy) in its own agent frame (not assumed aligned with the box);
    heading is 0 by construction of the frame; length follows ``cfg.wheelbase_rule``.
    """
    obj_trajs = input_dict["obj_trajs"]  # (N, N_obj, T_past, 29)
    if isinstance(obj_trajs, np.ndarray):
        obj_trajs = torch.from_numpy(obj_trajs)
    track = torch.as_tensor(input_dict["track_index_to_predict"]).to(obj_trajs.device).long()  # (N,)
    rows = torch.arange(obj_trajs.shape[0], device=obj_trajs.device)
    cur = obj_trajs[rows, track, -1]  # (N, 29), gathered where the data lives, then moved
    cur = _as_tensor(cur, device, dtype)
    return InitialState(
        vx0=cur[:, _VX],
        vy0=cur[:, _VY],
        heading0=torch.zeros_like(cur[:, _VX]),
        length=_wheelbase(cur[:, _LENGTH], cfg),
    )


def dense_initial_state(
    input_dict: dict,
    obj_mask: torch.Tensor,
    cfg: KinematicsConfig,
    dtype: torch.dtype = torch.float32,
) -> InitialState:
    """State of every valid object at its last valid past step, fields of shape (M,).

    Rows follow ``obj_feature[obj_mask]`` (the dense head's order): M = ``obj_mask.sum()``. All in the
    centre's agent frame: velocity channels 25/26, heading ``atan2(sin, cos)`` of channels 23/24.
    """
    device = obj_mask.device
    obj_trajs = _as_tensor(input_dict["obj_trajs"], device, dtype)  # (N, N_obj, T, 29)
    mask = _as_tensor(input_dict["obj_trajs_mask"], device, torch.bool)  # (N, N_obj, T)
    steps = torch.arange(mask.shape[-1], device=device)
    last = torch.where(mask, steps, torch.full_like(steps, -1)).amax(dim=-1).clamp(min=0)  # (N, N_obj)
    state = torch.gather(
        obj_trajs, 2, last[..., None, None].expand(-1, -1, 1, obj_trajs.shape[-1])
    ).squeeze(2)[obj_mask]  # (M, 29)
    return InitialState(
        vx0=state[:, _VX],
        vy0=state[:, _VY],
        heading0=torch.atan2(state[:, _SIN], state[:, _COS]),
        length=_wheelbase(state[:, _LENGTH], cfg),
    )
