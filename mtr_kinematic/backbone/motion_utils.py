"""Inference-time mode selection (goal-distance NMS) and ADE summaries of the MTR decoder.

All functions are pure and device-agnostic. Trajectories are in the agent frame of each row's
centre object (metres); the goal of a mode is its position at the last future step.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor


def batch_nms(
    pred_trajs: Tensor, pred_scores: Tensor, dist_thresh: float, num_ret_modes: int = 6
) -> Tuple[Tensor, Tensor, Tensor]:
    """Greedy non-maximum suppression of modes by the distance between their goal points.

    Modes are visited from the highest score down. Each step picks the best mode that is neither
    selected nor covered, where a mode covers every mode whose goal lies closer than ``dist_thresh``
    (itself included). When every remaining mode is covered, the step falls back to the
    highest-scoring covered, unselected mode. So the output is **not** guaranteed to be sorted by
    score (upstream MTR behaves the same; evaluation re-sorts). Scores are returned unchanged
    (not renormalised).

    Args:
        pred_trajs: ``(B, M, T, D)`` trajectories, ``[..., 0:2]`` is x, y (m); all D channels are kept.
        pred_scores: ``(B, M)`` mode probabilities (non-negative, e.g. a softmax).
        dist_thresh: goal distance (m) below which one mode covers another.
        num_ret_modes: K, modes to return per row (``K <= M``).

    Returns:
        ``ret_trajs (B, K, T, D)``, ``ret_scores (B, K)``, ``ret_idxs (B, K)`` int64 indices into M.
    """
    batch_size, num_modes = pred_scores.shape
    if pred_trajs.shape[:2] != (batch_size, num_modes):
        raise ValueError(
            f"batch_nms: pred_trajs {tuple(pred_trajs.shape)} and pred_scores {tuple(pred_scores.shape)} "
            "must agree on (B, M)"
        )
    if not 1 <= num_ret_modes <= num_modes:
        raise ValueError(
            f"batch_nms: num_ret_modes must be in [1, {num_modes}] (the number of modes), got {num_ret_modes}"
        )

    order = pred_scores.argsort(dim=-1, descending=True)  # (B, M)
    scores_sorted = torch.gather(pred_scores, 1, order)
    goals = pred_trajs[:, :, -1, 0:2]
    goals_sorted = torch.gather(goals, 1, order[..., None].expand(-1, -1, 2))
    goal_dist = torch.linalg.vector_norm(goals_sorted[:, :, None, :] - goals_sorted[:, None, :, :], dim=-1)
    covers = goal_dist < dist_thresh  # (B, M, M): row i covers column j

    rows = torch.arange(batch_size, device=pred_scores.device)
    available = torch.ones_like(scores_sorted, dtype=torch.bool)
    selected = torch.zeros_like(available)
    picks = []
    zero = torch.zeros((), dtype=scores_sorted.dtype, device=scores_sorted.device)
    minus_one = -torch.ones((), dtype=scores_sorted.dtype, device=scores_sorted.device)
    for _ in range(num_ret_modes):
        # priority: available modes by score; covered unselected modes 0 (first in sorted order wins ties);
        # selected modes below everything
        priority = torch.where(selected, minus_one, torch.where(available, scores_sorted, zero))
        pick = priority.argmax(dim=-1)  # (B,)
        picks.append(pick)
        selected[rows, pick] = True
        available &= ~covers[rows, pick]
        available &= ~selected
    pick_sorted = torch.stack(picks, dim=1)  # (B, K) positions in the sorted order
    ret_idxs = torch.gather(order, 1, pick_sorted)
    ret_scores = torch.gather(scores_sorted, 1, pick_sorted)
    ret_trajs = pred_trajs[rows[:, None], ret_idxs]
    return ret_trajs, ret_scores, ret_idxs


def get_ade_of_waymo(
    pred_trajs: Tensor, gt_trajs: Tensor, gt_valid_mask: Tensor, calculate_steps: Sequence[int] = (5, 9, 15)
) -> float:
    """minADE averaged over several horizons, MTR's training-time summary.

    With 80 future steps the trajectories are first subsampled to steps ``4::5`` (0.5 s, 1.0 s, ... 8 s),
    then for each ``h`` in ``calculate_steps`` the masked mean displacement over the first ``h + 1``
    subsampled steps is computed per mode, minimised over modes, averaged over rows; the result is the
    mean over the horizons.

    Args:
        pred_trajs: ``(B, M, T, 2)`` predicted x, y (m).
        gt_trajs: ``(B, T, 2)`` ground truth.
        gt_valid_mask: ``(B, T)`` validity.
        calculate_steps: horizons, in subsampled steps.

    Returns:
        the ADE (m) as a Python float (the mean of :func:`ade_of_waymo_terms`, summed in horizon order).
    """
    return sum(ade_of_waymo_terms(pred_trajs, gt_trajs, gt_valid_mask, calculate_steps).tolist()) / len(calculate_steps)


def ade_of_waymo_terms(
    pred_trajs: Tensor, gt_trajs: Tensor, gt_valid_mask: Tensor, calculate_steps: Sequence[int] = (5, 9, 15)
) -> Tensor:
    """The per-horizon terms of :func:`get_ade_of_waymo` as a ``(len(calculate_steps),)`` tensor on the input's
    device (no host sync; the caller reads them back, e.g. with the other logged scalars at once)."""
    if pred_trajs.shape[2] == 80:
        pred_trajs, gt_trajs, gt_valid_mask = pred_trajs[:, :, 4::5], gt_trajs[:, 4::5], gt_valid_mask[:, 4::5]
    mask = gt_valid_mask.to(pred_trajs.dtype)
    err = torch.linalg.vector_norm(pred_trajs - gt_trajs[:, None], dim=-1)  # (B, M, T')
    terms = []
    for step in calculate_steps:
        h = step + 1
        count = mask[:, :h].sum(dim=-1).clamp_min(1.0)  # (B,)
        per_mode = (err[:, :, :h] * mask[:, None, :h]).sum(dim=-1) / count[:, None]
        terms.append(per_mode.min(dim=-1).values.mean())
    return torch.stack(terms)


def get_ade_of_each_category(
    pred_trajs: Tensor,
    gt_trajs: Tensor,
    gt_trajs_mask: Tensor,
    object_types,
    valid_type_list: Sequence[str],
    post_tag: str = "",
    pre_tag: str = "",
) -> Dict[str, float]:
    """:func:`get_ade_of_waymo` per object type, keyed ``f'{pre_tag}ade_{type}{post_tag}'``.

    Types without rows report ``-0.0`` (as upstream).

    Args:
        pred_trajs: ``(B, M, T, >=2)`` predictions (x, y used, detached).
        gt_trajs: ``(B, T, 2)``; gt_trajs_mask: ``(B, T)``.
        object_types: ``(B,)`` type strings (numpy array or sequence).
        valid_type_list: the types to report.
    """
    terms = ade_terms_of_each_category(
        pred_trajs, gt_trajs, gt_trajs_mask, object_types, valid_type_list, post_tag=post_tag, pre_tag=pre_tag
    )
    return {key: -0.0 if t is None else sum(t.tolist()) / t.numel() for key, t in terms.items()}


def ade_terms_of_each_category(
    pred_trajs: Tensor,
    gt_trajs: Tensor,
    gt_trajs_mask: Tensor,
    object_types,
    valid_type_list: Sequence[str],
    post_tag: str = "",
    pre_tag: str = "",
) -> Dict[str, Optional[Tensor]]:
    """The :func:`ade_of_waymo_terms` of every type (``None`` for a type without rows), keyed as
    :func:`get_ade_of_each_category` keys its values; no host sync (the types are host strings)."""
    types = np.asarray(object_types)
    out: Dict[str, Optional[Tensor]] = {}
    for obj_type in valid_type_list:
        key = f"{pre_tag}ade_{obj_type}{post_tag}"
        rows = np.nonzero(types == obj_type)[0]
        if rows.size == 0:
            out[key] = None
            continue
        idx = torch.as_tensor(rows, dtype=torch.long, device=pred_trajs.device)
        out[key] = ade_of_waymo_terms(
            pred_trajs[idx, :, :, 0:2].detach(), gt_trajs[idx].detach(), gt_trajs_mask[idx].detach()
        )
    return out


class ScalarLog:
    """Logged scalars (``tb_dict`` / ``disp_dict`` values) kept as tensors and read back in one host sync.

    ``add(key, value, scale=1.0)`` records a 0-dim tensor (or a Python number); ``add_mean(key, terms)`` a 1-D tensor
    whose float mean (summed in order) is the value; ``add_ade(terms_by_key)`` the output of
    :func:`ade_terms_of_each_category` (``-0.0`` for ``None``). :meth:`floats` reads every recorded tensor with one
    ``tolist`` (one device-to-host copy instead of one ``.item()`` per value) and returns ``{key: float}`` in
    insertion order, each ``float(value) * scale`` exactly as ``value.item() * scale`` would give it.
    """

    def __init__(self) -> None:
        self._entries: list = []  # (key, tensor or None, python value, kind, scale)

    def add(self, key: str, value, scale: float = 1.0) -> None:
        if isinstance(value, torch.Tensor):
            self._entries.append((key, value.detach().reshape(1), None, "value", scale))
        else:
            self._entries.append((key, None, float(value) * scale, "const", 1.0))

    def add_mean(self, key: str, terms: Tensor) -> None:
        self._entries.append((key, terms.detach().reshape(-1), None, "mean", 1.0))

    def add_ade(self, terms_by_key: Dict[str, Optional[Tensor]]) -> None:
        for key, terms in terms_by_key.items():
            if terms is None:
                self.add(key, -0.0)
            else:
                self.add_mean(key, terms)

    def floats(self) -> Dict[str, float]:
        tensors = [t for _, t, _, _, _ in self._entries if t is not None]
        flat = torch.cat([t.to(torch.float64) for t in tensors]).tolist() if tensors else []
        out: Dict[str, float] = {}
        pos = 0
        for key, tensor, const, kind, scale in self._entries:
            if tensor is None:
                out[key] = const
                continue
            values = flat[pos : pos + tensor.numel()]
            pos += tensor.numel()
            out[key] = values[0] * scale if kind == "value" else sum(values) / len(values)
        return out
