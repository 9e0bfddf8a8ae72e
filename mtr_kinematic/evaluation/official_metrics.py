"""Official Waymo motion metrics (minADE, minFDE, MissRate, OverlapRate, mAP) over a ``result.pkl``.

The metrics come from ``waymo_open_dataset``'s ``py_metrics_ops.motion_metrics`` op with the WOMD
challenge config (10 Hz tracks, 2 Hz predictions, 10 history steps, speed-scaled miss thresholds
1.0/2.0, 1.8/3.6, 3.0/6.0 m at 3/5/8 s, ``max_predictions = num_modes_for_eval``). The inputs are laid
out as upstream MTR's ``waymo_eval.py`` lays them out (each object its own single-agent prediction
group, scores sorted and renormalised to sum to 1 per object, the 16 points ``pred_trajs[:, 4::5]``),
so the numbers are upstream's on the same file; the result dict has upstream's keys in upstream's order.

Bounded memory. Scenarios are evaluated in batches of ``batch_size`` scenarios (the op's tensors then
scale with the batch, not with the split). Batches are combined exactly:

* minADE, minFDE, MissRate and OverlapRate are, inside the op, per-(type, step) means over objects
  (``Accumulator`` in ``motion_metrics.h``). Each batch's op output is weighted by the number of objects
  that the op counts for it, which depends only on the ground-truth validity and is computed here with
  the op's rules: minADE counts an object when any of its ground-truth states at the 2 Hz steps up to
  the horizon is valid, minFDE and MissRate when the state at the horizon is valid, OverlapRate always.
  The combined value equals a single call up to the float32 rounding of the op's outputs.
* mAP is not a mean over objects: the op builds one precision/recall curve per trajectory-shape bucket
  from every prediction's (confidence, true positive) pair of the whole split. Those pairs are computed
  here (trajectory classification, speed-scaled lateral/longitudinal miss test, first-match true
  positive, as specified in the op's ``motion_metrics.cc``), pooled over batches and turned into the
  op's interpolated AP. On every batch this NumPy mAP is checked against the op's own mAP for that
  batch (``mAP_crosscheck_max_abs_diff`` in :class:`WaymoMetricsReport`; a warning above 1e-5). With a
  single batch the op's mAP itself is reported.

TensorFlow is imported only when the op is first called (``TF_CPP_MIN_LOG_LEVEL=2`` unless set, GPUs
hidden from TensorFlow: the op runs on the CPU and grabs no GPU memory).
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from mtr_kinematic.evaluation.predictions import (
    CURRENT_STEP,
    OBJECT_TYPE_IDS,
    check_object_arrays,
    flatten_predictions,
    group_by_scenario,
    object_type_id,
    sorted_modes,
)

EVAL_TYPES: tuple[str, ...] = ("VEHICLE", "PEDESTRIAN", "CYCLIST")
"""The object types the op reports, in its output order."""
METRIC_NAMES: tuple[str, ...] = ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP")
"""The op's five outputs, in order."""
FINAL_METRICS: tuple[str, ...] = ("minADE", "minFDE", "MissRate", "mAP")
"""Metrics that get an average over the three types (upstream's final numbers; not OverlapRate)."""

STEP_CONFIGS: dict[int, tuple[tuple[int, float, float], ...]] = {
    3: ((5, 1.0, 2.0),),
    5: ((5, 1.0, 2.0), (9, 1.8, 3.6)),
    8: ((5, 1.0, 2.0), (9, 1.8, 3.6), (15, 3.0, 6.0)),
}
"""``eval_second`` -> (measurement_step at 2 Hz, lateral, longitudinal miss threshold in m) per horizon."""
FUTURE_SAMPLES: dict[int, int] = {3: 30, 5: 50, 8: 80}
SPEED_BOUNDS = (1.4, 11.0)
"""Initial speeds (m/s) between which the miss thresholds' scale goes linearly from 0.5 to 1.0."""
SPEED_SCALES = (0.5, 1.0)
TRACK_HZ, PRED_HZ = 10, 2
DEFAULT_BATCH_SIZE = 2000
"""Scenarios per op call (benchmarks/bench_evaluate.py: the evaluation adds about 460 MB to the loaded
result at 2000 scenarios per call, about 150 MB at 500; upstream's single call about 1.8 GB for 10k)."""

NOTE_KEY = "-----Note that this evaluation may have marginal differences with the official Waymo evaluation server-----"
SEPARATORS = ("-" * 61, "-" * 62, "-" * 63)

# trajectory-shape buckets of the mAP (RIGHT_U_TURN is binned with RIGHT_TURN, as the op does)
STATIONARY, STRAIGHT, STRAIGHT_LEFT, STRAIGHT_RIGHT, LEFT_U_TURN, LEFT_TURN, RIGHT_TURN = range(7)
NUM_BUCKETS = 7


@dataclass(frozen=True)
class MetricsSetup:
    """Horizon and mode count of an evaluation (upstream's ``eval_second`` and ``num_modes_for_eval``)."""

    eval_second: int = 8
    num_modes_for_eval: int = 6

    def __post_init__(self) -> None:
        if self.eval_second not in STEP_CONFIGS:
            raise ValueError(f"eval_second must be one of {sorted(STEP_CONFIGS)}, got {self.eval_second!r}")
        if not isinstance(self.num_modes_for_eval, int) or self.num_modes_for_eval < 1:
            raise ValueError(f"num_modes_for_eval must be a positive int, got {self.num_modes_for_eval!r}")

    @property
    def num_gt_steps(self) -> int:
        """Track length the op expects: history (10) + current + future."""
        return CURRENT_STEP + 1 + FUTURE_SAMPLES[self.eval_second]

    @property
    def num_pred_steps(self) -> int:
        """Predicted 2 Hz points (16 for 8 s)."""
        return FUTURE_SAMPLES[self.eval_second] * PRED_HZ // TRACK_HZ

    @property
    def steps(self) -> tuple[tuple[int, float, float], ...]:
        return STEP_CONFIGS[self.eval_second]

    @staticmethod
    def track_step(measurement_step: int) -> int:
        """10 Hz track index of a 2 Hz prediction step (step 0 -> 15, step 15 -> 90)."""
        return CURRENT_STEP + (measurement_step + 1) * (TRACK_HZ // PRED_HZ)

    def breakdown_names(self) -> list[str]:
        """``TYPE_VEHICLE_5`` ... in the op's output order (type-major, then steps)."""
        return [f"TYPE_{t}_{s}" for t in EVAL_TYPES for s, _, _ in self.steps]


def build_metrics_config(setup: MetricsSetup) -> Any:
    """The ``MotionMetricsConfig`` proto of the WOMD challenge for ``setup`` (imports only the proto module)."""
    from waymo_open_dataset.protos import motion_metrics_pb2

    cfg = motion_metrics_pb2.MotionMetricsConfig()
    cfg.track_steps_per_second = TRACK_HZ
    cfg.prediction_steps_per_second = PRED_HZ
    cfg.track_history_samples = CURRENT_STEP
    cfg.track_future_samples = FUTURE_SAMPLES[setup.eval_second]
    cfg.speed_lower_bound, cfg.speed_upper_bound = SPEED_BOUNDS
    cfg.speed_scale_lower, cfg.speed_scale_upper = SPEED_SCALES
    cfg.max_predictions = setup.num_modes_for_eval
    for step, lateral, longitudinal in setup.steps:
        sc = cfg.step_configurations.add()
        sc.measurement_step = step
        sc.lateral_miss_threshold = lateral
        sc.longitudinal_miss_threshold = longitudinal
    return cfg


# --------------------------------------------------------------------------------------------------
# TensorFlow and the op


_TF_STATE: dict[str, Any] = {}


def _metrics_ops() -> Any:
    """Import TensorFlow (quiet, CPU only) and the Waymo metrics ops once."""
    if "ops" not in _TF_STATE:
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
        import tensorflow as tf

        try:  # the op is CPU-only: keep TensorFlow off the GPUs so that it allocates no GPU memory
            tf.config.set_visible_devices([], "GPU")
        except (RuntimeError, ValueError):  # TensorFlow already initialised its devices elsewhere
            for gpu in tf.config.list_physical_devices("GPU"):
                try:
                    tf.config.experimental.set_memory_growth(gpu, True)
                except RuntimeError:
                    pass
        from waymo_open_dataset.metrics.ops import py_metrics_ops

        _TF_STATE["tf"], _TF_STATE["ops"] = tf, py_metrics_ops
    return _TF_STATE["ops"]


OP_INPUT_SPEC: dict[str, tuple[str, int]] = {
    "prediction_trajectory": ("float32", 6),  # (B, G, K, 1, S, 2)
    "prediction_score": ("float32", 3),  # (B, G, K)
    "ground_truth_trajectory": ("float32", 4),  # (B, A, T, 7)
    "ground_truth_is_valid": ("bool", 3),  # (B, A, T)
    "prediction_ground_truth_indices": ("int64", 3),  # (B, G, 1)
    "prediction_ground_truth_indices_mask": ("bool", 3),  # (B, G, 1)
    "object_type": ("int64", 2),  # (B, A)
}
"""dtype and rank of each op input (the op aborts the whole process on a wrong rank, so check first)."""


def validate_op_inputs(inputs: Mapping[str, np.ndarray], setup: MetricsSetup) -> None:
    """Check the op's inputs in Python; raise ``ValueError`` naming the offending tensor.

    Checks dtype, rank, the shared dimensions (B scenes, G groups, K modes, A agents, T steps), the
    config's step counts, index ranges, finite values, and that every predicted object has at least one
    valid ground-truth state (the op otherwise silently uses another object's track or aborts).
    """
    for name, (dtype, rank) in OP_INPUT_SPEC.items():
        if name not in inputs:
            raise ValueError(f"motion metrics input {name!r} is missing")
        arr = inputs[name]
        if not isinstance(arr, np.ndarray):
            raise ValueError(f"motion metrics input {name!r} must be a numpy array, got {type(arr).__name__}")
        if arr.dtype != np.dtype(dtype):
            raise ValueError(f"motion metrics input {name!r} must be {dtype}, got {arr.dtype}")
        if arr.ndim != rank:
            raise ValueError(f"motion metrics input {name!r} must have rank {rank}, got shape {arr.shape}")
    pred = inputs["prediction_trajectory"]
    gt, valid = inputs["ground_truth_trajectory"], inputs["ground_truth_is_valid"]
    idx, mask, otype = (
        inputs[k] for k in ("prediction_ground_truth_indices", "prediction_ground_truth_indices_mask", "object_type")
    )
    b, g, k, one, s, two = pred.shape
    a = gt.shape[1]
    expect = {
        "prediction_trajectory": (b, g, k, 1, setup.num_pred_steps, 2),
        "prediction_score": (b, g, k),
        "ground_truth_trajectory": (b, a, setup.num_gt_steps, 7),
        "ground_truth_is_valid": (b, a, setup.num_gt_steps),
        "prediction_ground_truth_indices": (b, g, 1),
        "prediction_ground_truth_indices_mask": (b, g, 1),
        "object_type": (b, a),
    }
    for name, shape in expect.items():
        if inputs[name].shape != shape:
            raise ValueError(f"motion metrics input {name!r} must have shape {shape}, got {inputs[name].shape}")
    if b == 0 or g == 0 or k == 0:
        raise ValueError(f"motion metrics input 'prediction_trajectory' is empty: shape {pred.shape}")
    for name in ("prediction_trajectory", "prediction_score", "ground_truth_trajectory"):
        if not np.isfinite(inputs[name]).all():
            raise ValueError(f"motion metrics input {name!r} has non-finite values")
    if ((idx[mask] < 0) | (idx[mask] >= a)).any():
        raise ValueError(f"motion metrics input 'prediction_ground_truth_indices' must lie in [0, {a})")
    bi, gi, _ = np.nonzero(mask)
    no_track = ~valid[bi, idx[bi, gi, 0]].any(axis=-1)
    if no_track.any():
        raise ValueError(
            f"motion metrics input 'ground_truth_is_valid': predicted object slot (scene {bi[no_track][0]}, "
            f"agent {idx[bi, gi, 0][no_track][0]}) has no valid state"
        )
    if (~np.isin(otype, list(OBJECT_TYPE_IDS.values()))).any():
        raise ValueError(f"motion metrics input 'object_type' must hold values in {sorted(OBJECT_TYPE_IDS.values())}")


def call_motion_metrics_op(inputs: Mapping[str, np.ndarray], setup: MetricsSetup) -> np.ndarray:
    """Run the official op on one batch (validated first). Returns ``(5, 3 * len(steps))`` float32:
    rows minADE, minFDE, MissRate, OverlapRate, mAP; columns :meth:`MetricsSetup.breakdown_names`
    (-1 where the batch has no object of that type)."""
    validate_op_inputs(inputs, setup)
    ops = _metrics_ops()
    tf = _TF_STATE["tf"]
    config = build_metrics_config(setup).SerializeToString()
    with tf.device("/CPU:0"):
        out = ops.motion_metrics(
            config=config,
            **{name: tf.convert_to_tensor(inputs[name]) for name in OP_INPUT_SPEC},
        )
    return np.stack([np.asarray(o, dtype=np.float32) for o in out[:5]])


# --------------------------------------------------------------------------------------------------
# batches


@dataclass
class Batch:
    """One batch of scenes in the op's layout, plus the flattened per-object views used for counting.

    ``inputs`` holds the op's tensors (:data:`OP_INPUT_SPEC`); the per-object arrays (O = predicted
    objects in the batch) are ``gt (O, T, 7)``, ``valid (O, T)``, ``pred (O, K, S, 2)``,
    ``conf (O, K)`` (float32, sorted descending, sum 1) and ``type_id (O,)``.
    """

    inputs: dict[str, np.ndarray]
    gt: np.ndarray
    valid: np.ndarray
    pred: np.ndarray
    conf: np.ndarray
    type_id: np.ndarray


def build_batch(scenes: Sequence[Sequence[Mapping[str, Any]]], setup: MetricsSetup, num_modes: int) -> Batch:
    """Lay ``scenes`` (lists of prediction dicts) out as the op's inputs, as upstream's waymo_eval does.

    Per object: modes sorted by descending score, scores divided by their sum, the first ``num_modes``
    kept (the op reads only the first ``max_predictions``), points ``pred_trajs[:, 4::5]``; ground truth
    columns ``[x, y, length, width, heading, vx, vy]`` of ``gt_trajs``, validity ``int(gt_trajs[:, 9]) != 0``.
    """
    b, a = len(scenes), max(len(s) for s in scenes)
    t, s = setup.num_gt_steps, setup.num_pred_steps
    pred = np.zeros((b, a, num_modes, 1, s, 2), np.float32)
    score = np.zeros((b, a, num_modes), np.float32)
    gt = np.zeros((b, a, t, 7), np.float32)
    valid = np.zeros((b, a, t), bool)
    mask = np.zeros((b, a, 1), bool)
    otype = np.zeros((b, a), np.int64)
    cols = [0, 1, 3, 4, 6, 7, 8]
    for i, scene in enumerate(scenes):
        for j, obj in enumerate(scene):
            check_object_arrays(obj, check_values=False)  # values are checked below, per batch
            trajs, scores = np.asarray(obj["pred_trajs"]), np.asarray(obj["pred_scores"])
            if trajs.shape[0] < num_modes:
                raise ValueError(
                    f"scenario {obj['scenario_id']} object {obj['object_id']}: {trajs.shape[0]} modes, "
                    f"fewer than the {num_modes} of the other objects"
                )
            order = sorted_modes(obj)
            total = scores.sum()
            if not (np.isfinite(total) and total > 0) or scores.min() < 0:
                raise ValueError(
                    f"scenario {obj['scenario_id']} object {obj['object_id']}: pred_scores must be finite, >= 0 and "
                    f"not all 0, got {scores.tolist()}"
                )
            score[i, j] = scores[order[:num_modes]] / scores[order].sum()
            pred[i, j, :, 0] = trajs[order[:num_modes], 4::5][:, :s]
            track = np.asarray(obj["gt_trajs"])[:t]
            gt[i, j] = track[:, cols]
            valid[i, j] = track[:, -1].astype(np.int64) != 0
            mask[i, j, 0] = True
            otype[i, j] = object_type_id(obj)
    problems = {
        "has non-finite pred_trajs": mask[..., 0] & ~np.isfinite(pred).all(axis=(2, 3, 4, 5)),
        "has non-finite gt_trajs": mask[..., 0] & ~np.isfinite(gt).all(axis=(2, 3)),
        "has no valid ground-truth state (the metrics op cannot evaluate an object without a track)": mask[..., 0]
        & ~valid.any(axis=-1),
    }
    for what, bad in problems.items():
        if bad.any():
            i, j = (int(v[0]) for v in np.nonzero(bad))
            obj = scenes[i][j]
            raise ValueError(f"scenario {obj['scenario_id']} object {obj['object_id']}: {what}")
    idx = np.broadcast_to(np.arange(a, dtype=np.int64)[None, :, None], (b, a, 1)).copy()
    inputs = {
        "prediction_trajectory": pred,
        "prediction_score": score,
        "ground_truth_trajectory": gt,
        "ground_truth_is_valid": valid,
        "prediction_ground_truth_indices": idx,
        "prediction_ground_truth_indices_mask": mask,
        "object_type": otype,
    }
    m = mask[..., 0]
    return Batch(inputs, gt[m], valid[m], pred[m][:, :, 0], score[m], otype[m])


# --------------------------------------------------------------------------------------------------
# the op's per-object rules in NumPy (counts for the means, samples for the mAP)


def classify_trajectories(gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Trajectory-shape bucket of each ground-truth track, or -1 where it has none.

    Args:
        gt: ``(O, T, 7)`` float32 ``[x, y, length, width, heading, vx, vy]``, world frame.
        valid: ``(O, T)`` bool.

    Returns:
        ``(O,)`` int64 in ``0..6`` (STATIONARY, STRAIGHT, STRAIGHT_LEFT, STRAIGHT_RIGHT, LEFT_U_TURN,
        LEFT_TURN, RIGHT_TURN with right u-turns binned in), -1 when the current state or every later
        state is invalid. The thresholds are the op's: stationary below 2 m/s and 3 m, straight within
        pi/6 rad of heading change and 2.5 m of lateral offset, u-turn when the end lies behind the start.
    """
    o, t = valid.shape
    later = valid[:, CURRENT_STEP + 1 :]
    has_end = later.any(axis=1) & valid[:, CURRENT_STEP]
    last = t - 1 - np.argmax(later[:, ::-1], axis=1)
    start = gt[:, CURRENT_STEP].astype(np.float64)
    end = gt[np.arange(o), last].astype(np.float64)
    dxw, dyw = end[:, 0] - start[:, 0], end[:, 1] - start[:, 1]
    displacement = np.hypot(dxw, dyw)
    hdiff = (gt[np.arange(o), last, 4] - gt[:, CURRENT_STEP, 4]).astype(np.float64)
    hdiff = np.float32(hdiff - np.floor((hdiff + math.pi) / (2 * math.pi)) * (2 * math.pi))
    c, s = np.cos(start[:, 4]), np.sin(start[:, 4])
    lon = dxw * c + dyw * s
    lat = -dxw * s + dyw * c
    speed = np.maximum(
        np.hypot(start[:, 5], start[:, 6]).astype(np.float32), np.hypot(end[:, 5], end[:, 6]).astype(np.float32)
    )
    dx, dy = lon.astype(np.float32), lat.astype(np.float32)
    straight = np.abs(hdiff) < np.float32(math.pi / 6.0)
    out = np.where(dy < 0, RIGHT_TURN, np.where(dx < 0, LEFT_U_TURN, LEFT_TURN))  # right u-turns: RIGHT_TURN
    out = np.where(
        straight, np.where(np.abs(lat) < 2.5, STRAIGHT, np.where(dy < 0, STRAIGHT_RIGHT, STRAIGHT_LEFT)), out
    )
    out = np.where((speed < np.float32(2.0)) & (displacement < 3.0), STATIONARY, out)
    return np.where(has_end, out, -1).astype(np.int64)


def speed_scale(gt: np.ndarray) -> np.ndarray:
    """``(O,)`` float64 miss-threshold scale from the speed at the current step (0.5 below 1.4 m/s,
    1.0 above 11 m/s, linear in between)."""
    speed = np.hypot(gt[:, CURRENT_STEP, 5], gt[:, CURRENT_STEP, 6]).astype(np.float32).astype(np.float64)
    lo, hi = (float(np.float32(v)) for v in SPEED_BOUNDS)
    slo, shi = (float(np.float32(v)) for v in SPEED_SCALES)
    frac = (speed - lo) / (hi - lo)
    return np.where(speed < lo, slo, np.where(speed > hi, shi, slo + (shi - slo) * frac))


def is_match(batch: Batch, step: int, lateral: float, longitudinal: float) -> np.ndarray:
    """``(O, K)`` bool: mode within the speed-scaled lateral/longitudinal thresholds at 2 Hz ``step``
    (displacement rotated into the ground truth's heading at that step). Meaningless where the ground
    truth at that step is invalid."""
    ts = MetricsSetup.track_step(step)
    state = batch.gt[:, ts].astype(np.float64)
    d = batch.pred[:, :, step].astype(np.float64) - state[:, None, 0:2]
    c, s = np.cos(-state[:, 4])[:, None], np.sin(-state[:, 4])[:, None]
    lon = d[..., 0] * c - d[..., 1] * s
    lat = d[..., 0] * s + d[..., 1] * c
    scale = speed_scale(batch.gt)[:, None]
    return (np.abs(lat / scale) <= float(np.float32(lateral))) & (
        np.abs(lon / scale) <= float(np.float32(longitudinal))
    )


def average_precision(conf: np.ndarray, tp: np.ndarray, num_trajectories: int) -> float:
    """The op's interpolated AP of one bucket (PASCAL VOC, all points; float32 P/R like the op).

    Samples sorted by descending confidence, false positives first among equal confidences.
    """
    if conf.size == 0:
        return 0.0
    order = np.lexsort((tp, -conf))
    cum = np.cumsum(tp[order]).astype(np.float32)
    precision = cum / np.arange(1, conf.size + 1, dtype=np.float32)
    recall = cum / np.float32(num_trajectories)
    # walk from the right, keeping the points whose precision beats every point to their right
    rev_p = precision[::-1]
    best_right = np.maximum.accumulate(rev_p)
    keep = np.concatenate(([True], rev_p[1:] > best_right[:-1]))
    pos = conf.size - 1 - np.nonzero(keep)[0]  # record indices, right to left
    p, r = precision[pos], recall[pos]
    area = np.sum((p[:-1] * (r[:-1] - r[1:])).astype(np.float64)) if pos.size > 1 else 0.0
    return float(area + float(r[-1] * p[-1]))


@dataclass
class _TypeStepStats:
    """Accumulated statistics of one (object type, horizon) breakdown."""

    sums: np.ndarray = field(default_factory=lambda: np.zeros(4))  # op mean * count for ADE, FDE, MR, OR
    counts: np.ndarray = field(default_factory=lambda: np.zeros(4, np.int64))
    conf: list = field(default_factory=list)
    tp: list = field(default_factory=list)
    bucket: list = field(default_factory=list)
    num_trajectories: np.ndarray = field(default_factory=lambda: np.zeros(NUM_BUCKETS, np.int64))

    def mean_average_precision(self) -> float:
        if not self.conf:
            return 0.0
        conf, tp, bucket = (np.concatenate(x) for x in (self.conf, self.tp, self.bucket))
        aps = [
            average_precision(conf[bucket == b], tp[bucket == b], int(self.num_trajectories[b]))
            for b in range(NUM_BUCKETS)
            if (bucket == b).any()
        ]
        return float(np.mean(aps)) if aps else 0.0


def batch_statistics(batch: Batch, setup: MetricsSetup) -> dict[tuple[int, int], _TypeStepStats]:
    """Per (type index in :data:`EVAL_TYPES`, step index) counts and mAP samples of one batch (no op)."""
    buckets = classify_trajectories(batch.gt, batch.valid)
    out: dict[tuple[int, int], _TypeStepStats] = {}
    for si, (step, lateral, longitudinal) in enumerate(setup.steps):
        ts = setup.track_step(step)
        ade_steps = [setup.track_step(i) for i in range(step + 1)]
        counted_ade = batch.valid[:, ade_steps].any(axis=1)
        counted_fde = batch.valid[:, ts]
        match = is_match(batch, step, lateral, longitudinal)
        first = np.cumsum(match, axis=1) == 1
        tp = match & first  # only the first (highest-confidence) match is a true positive
        for ti, name in enumerate(EVAL_TYPES):
            sel = batch.type_id == OBJECT_TYPE_IDS[f"TYPE_{name}"]
            st = out.setdefault((ti, si), _TypeStepStats())
            st.counts[:] = (counted_ade[sel].sum(), counted_fde[sel].sum(), counted_fde[sel].sum(), sel.sum())
            use = sel & counted_fde & (buckets >= 0)
            k = batch.conf.shape[1]
            st.conf.append(batch.conf[use].reshape(-1))
            st.tp.append(tp[use].reshape(-1))
            st.bucket.append(np.repeat(buckets[use], k).astype(np.int8))
            st.num_trajectories += np.bincount(buckets[use], minlength=NUM_BUCKETS)
    return out


# --------------------------------------------------------------------------------------------------
# the evaluation


@dataclass
class WaymoMetricsReport:
    """Everything an evaluation produced.

    ``values[m, j]`` is metric ``METRIC_NAMES[m]`` of breakdown ``breakdown_names[j]`` (-1 for a type
    with no object, as the op reports it); ``counts[m, j]`` the objects the op averaged over (mAP row:
    ground-truth trajectories in the P/R curves); ``object_type_counts`` upstream's per-type object counts.
    """

    result_dict: dict[str, float]
    table: str
    values: np.ndarray
    counts: np.ndarray
    breakdown_names: list[str]
    object_type_counts: dict[str, int]
    num_scenarios: int
    num_objects: int
    num_batches: int
    map_crosscheck_max_abs_diff: float


def compute_waymo_metrics(
    pred_dicts: Sequence[Any],
    num_modes_for_eval: int = 6,
    eval_second: int = 8,
    batch_size: int | None = DEFAULT_BATCH_SIZE,
) -> WaymoMetricsReport:
    """Evaluate a ``result.pkl``'s content; see the module docstring. ``batch_size=None``: one op call."""
    setup = MetricsSetup(eval_second, num_modes_for_eval)
    if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
        raise ValueError(f"batch_size must be a positive int or None, got {batch_size!r}")
    flat = flatten_predictions(pred_dicts)
    scenes = group_by_scenario(flat)
    mode_counts = {np.asarray(o["pred_trajs"]).shape[0] for o in flat}
    num_modes = min(min(mode_counts), setup.num_modes_for_eval)
    if len({min(k, setup.num_modes_for_eval) for k in mode_counts}) > 1:
        raise ValueError(f"prediction dicts disagree on the number of modes: {sorted(mode_counts)}")
    type_counts = {name: 0 for name in OBJECT_TYPE_IDS}
    for obj in flat:
        object_type_id(obj)
        type_counts[obj["object_type"]] += 1

    names = setup.breakdown_names()
    nsteps = len(setup.steps)
    step_batch = len(scenes) if batch_size is None else batch_size
    stats: dict[tuple[int, int], _TypeStepStats] = {}
    present = np.zeros(len(EVAL_TYPES), bool)
    crosscheck = 0.0
    single_op_values = None
    num_batches = 0
    for start in range(0, len(scenes), step_batch):
        batch = build_batch(scenes[start : start + step_batch], setup, num_modes)
        values = call_motion_metrics_op(batch.inputs, setup)
        bstats = batch_statistics(batch, setup)
        num_batches += 1
        for (ti, si), st in bstats.items():
            j = ti * nsteps + si
            if st.counts[3] == 0:
                continue
            present[ti] = True
            crosscheck = max(crosscheck, abs(st.mean_average_precision() - float(values[4, j])))
            agg = stats.setdefault((ti, si), _TypeStepStats())
            agg.sums += values[:4, j].astype(np.float64) * st.counts
            agg.counts += st.counts
            agg.conf += st.conf
            agg.tp += st.tp
            agg.bucket += st.bucket
            agg.num_trajectories += st.num_trajectories
        single_op_values = values if num_batches == 1 else None
    if crosscheck > 1e-5:
        warnings.warn(
            f"mAP from the op and from its NumPy re-statement differ by up to {crosscheck:.3g} on a batch; the "
            "reported mAP pools the NumPy samples over batches (a single batch reports the op's value)",
            RuntimeWarning,
            stacklevel=2,
        )

    values = np.full((len(METRIC_NAMES), len(names)), -1.0)
    counts = np.zeros((len(METRIC_NAMES), len(names)), np.int64)
    for (ti, si), st in stats.items():
        j = ti * nsteps + si
        values[:4, j] = np.where(st.counts > 0, st.sums / np.maximum(st.counts, 1), 0.0)
        values[4, j] = st.mean_average_precision()
        counts[:4, j] = st.counts
        counts[4, j] = st.num_trajectories.sum()
    if single_op_values is not None:  # one batch: report the op's own numbers
        values = single_op_values.astype(np.float64)
    result, table = format_result(values, names)
    result.update({SEPARATORS[2]: 0})
    result.update(type_counts)
    result[NOTE_KEY] = 0
    return WaymoMetricsReport(
        result_dict=result,
        table=table,
        values=values,
        counts=counts,
        breakdown_names=names,
        object_type_counts=type_counts,
        num_scenarios=len(scenes),
        num_objects=len(flat),
        num_batches=num_batches,
        map_crosscheck_max_abs_diff=crosscheck,
    )


def format_result(values: np.ndarray, names: Sequence[str]) -> tuple[dict[str, float], str]:
    """Upstream's result dict (per breakdown, separator, per type, separator, final averages) and table.

    ``values`` is ``(5, len(names))``; per-type values are the plain mean over that type's horizons and
    the final values the plain mean over the three types (not weighted by object counts), as upstream.
    """
    result: dict[str, float] = {}
    per_type: dict[str, float] = {}
    for m, metric in enumerate(METRIC_NAMES):
        for name in EVAL_TYPES:
            cols = [j for j, n in enumerate(names) if n.split("_")[1] == name]
            per_type[f"{metric} - {name}"] = float(np.mean([values[m, j] for j in cols]))
        for j, n in enumerate(names):
            result[f"{metric} - {n}\t"] = float(values[m, j])
    result[SEPARATORS[0]] = 0
    result.update(per_type)
    final = {metric: float(np.mean([per_type[f"{metric} - {t}"] for t in EVAL_TYPES])) for metric in FINAL_METRICS}
    result[SEPARATORS[1]] = 0
    result.update(final)
    rows = [["Waymo", "mAP", "minADE", "minFDE", "MissRate", "\n"]]
    for name in EVAL_TYPES:
        rows.append(
            [name] + ["%.4f," % per_type[f"{m} - {name}"] for m in ("mAP", "minADE", "minFDE", "MissRate")] + ["\n"]
        )
    rows.append(["Avg"] + ["%.4f," % final[m] for m in ("mAP", "minADE", "minFDE", "MissRate")] + ["\n"])
    table = " ".join(cell.rjust(12) for row in rows for cell in row)
    return result, table


def waymo_metrics(
    pred_dicts: Sequence[Any],
    num_modes_for_eval: int = 6,
    eval_second: int = 8,
    batch_size: int | None = DEFAULT_BATCH_SIZE,
) -> tuple[dict[str, float], str]:
    """Official Waymo motion metrics of ``pred_dicts`` (a ``result.pkl``'s content).

    Args:
        pred_dicts: list over scenes of lists of per-object dicts, or a flat list of dicts (module
            docstring of :mod:`mtr_kinematic.evaluation.predictions`).
        num_modes_for_eval: modes per object the op evaluates (``max_predictions``).
        eval_second: horizon, 3, 5 or 8 s.
        batch_size: scenarios per op call (memory is bounded by it); None for a single call.

    Returns:
        ``(result_dict, table)`` with upstream ``waymo_eval.waymo_evaluation``'s keys and order:
        ``'{metric} - TYPE_{T}_{step}\\t'``, a separator, ``'{metric} - {T}'``, a separator, ``minADE``,
        ``minFDE``, ``MissRate``, ``mAP``, a separator, the object-type counts, upstream's note key.
    """
    report = compute_waymo_metrics(pred_dicts, num_modes_for_eval, eval_second, batch_size)
    return report.result_dict, report.table
