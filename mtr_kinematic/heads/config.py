"""``MODEL.MOTION_DECODER.KINEMATICS``: the kinematic head's settings, validated at build time.

YAML block (every key optional except ``FORMULATION``; defaults shown)::

    MOTION_DECODER:
      NAME: KinematicMTRDecoder
      KINEMATICS:
        FORMULATION: F3          # F1 (vx, vy) | F2 (ax, ay) | F3 (speed, heading) | F4 (accel, steering)
        VARIANCE: paper          # paper | independent | ekf | uniform (DKM) | learnable (DKM)
        DT: 0.1                  # seconds per future step (WOMD: 10 Hz)
        WHEELBASE_RULE: length   # F4 only: length (L = box length) | scaled (L = WHEELBASE_VALUE * length)
                                 #          | fixed (L = WHEELBASE_VALUE metres for every agent)
        WHEELBASE_VALUE: 1.0     # the factor (scaled) or the metres (fixed); ignored for length.
                                 # Whatever the rule, L is floored at kinematics.MIN_LENGTH (1 m).
        STEER_BOUND: null        # F4 only: |steering| bound in rad; null = the kinematic core's default
        DENSE_HEAD: False        # also make the dense future head kinematic (off in the paper)
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from mtr_kinematic.kinematics import FORMULATIONS, MAX_STEER_BOUND, VARIANCE_MODES

WHEELBASE_RULES = ("length", "scaled", "fixed")
_KEYS = ("FORMULATION", "VARIANCE", "DT", "WHEELBASE_RULE", "WHEELBASE_VALUE", "STEER_BOUND", "DENSE_HEAD")
CONFIG_PATH = "MODEL.MOTION_DECODER.KINEMATICS"


class KinematicsConfigError(ValueError):
    """A ``KINEMATICS`` value is missing, unknown or inconsistent; the message names the key."""


@dataclasses.dataclass(frozen=True)
class KinematicsConfig:
    """Validated settings of one kinematic head (see the module docstring for the YAML keys)."""

    formulation: str = "F3"
    variance: str = "paper"
    dt: float = 0.1
    wheelbase_rule: str = "length"
    wheelbase_value: float = 1.0
    steer_bound: float | None = None
    dense_head: bool = False


def _choice(block: Mapping[str, Any], key: str, allowed: tuple[str, ...], default: str | None, where: str) -> str:
    value = block.get(key, default)
    if value is None:
        raise KinematicsConfigError(f"{where}.{key} is required; allowed values: {list(allowed)}")
    if not isinstance(value, str):
        raise KinematicsConfigError(f"{where}.{key} must be a string, got {value!r}; allowed values: {list(allowed)}")
    canon = value.upper() if key == "FORMULATION" else value.lower()
    if canon not in allowed:
        raise KinematicsConfigError(f"{where}.{key}={value!r} is not allowed; allowed values: {list(allowed)}")
    return canon


def _positive(block: Mapping[str, Any], key: str, default: float, where: str) -> float:
    value = block.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise KinematicsConfigError(f"{where}.{key} must be a positive number, got {value!r}")
    return float(value)


def parse_kinematics_config(block: Mapping[str, Any] | None, where: str = CONFIG_PATH) -> KinematicsConfig:
    """Validate a ``KINEMATICS`` block and return a :class:`KinematicsConfig`.

    Raises:
        KinematicsConfigError: naming the key path and the allowed values, for a missing block, an
            unknown key, an unknown formulation / variance mode / wheelbase rule, or a non-positive number.
    """
    if block is None:
        raise KinematicsConfigError(
            f"{where} is missing: a KinematicMTRDecoder needs at least {where}.FORMULATION "
            f"(one of {list(FORMULATIONS)})"
        )
    if not isinstance(block, Mapping):
        raise KinematicsConfigError(f"{where} must be a mapping, got {type(block).__name__}")
    unknown = sorted(set(block) - set(_KEYS))
    if unknown:
        raise KinematicsConfigError(f"{where}: unknown key(s) {unknown}; allowed keys: {list(_KEYS)}")
    formulation = _choice(block, "FORMULATION", FORMULATIONS, None, where)
    variance = _choice(block, "VARIANCE", VARIANCE_MODES, "paper", where)
    rule = _choice(block, "WHEELBASE_RULE", WHEELBASE_RULES, "length", where)
    steer = block.get("STEER_BOUND", None)
    if steer is not None:
        steer = _positive(block, "STEER_BOUND", 0.0, where)
        if steer > MAX_STEER_BOUND:
            raise KinematicsConfigError(
                f"{where}.STEER_BOUND={steer} exceeds the kinematic core's MAX_STEER_BOUND={MAX_STEER_BOUND} rad "
                "(tan(steering) must stay finite)"
            )
    dense = block.get("DENSE_HEAD", False)
    if not isinstance(dense, bool):
        raise KinematicsConfigError(f"{where}.DENSE_HEAD must be true or false, got {dense!r}")
    return KinematicsConfig(
        formulation=formulation,
        variance=variance,
        dt=_positive(block, "DT", 0.1, where),
        wheelbase_rule=rule,
        wheelbase_value=_positive(block, "WHEELBASE_VALUE", 1.0, where),
        steer_bound=steer,
        dense_head=dense,
    )
