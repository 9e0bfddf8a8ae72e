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
        INITIAL_STATE:           # where the rollout's initial state comes from (defaults: upstream's layout)
          TRAJS_KEY: obj_trajs   # input_dict key of the (N, N_obj, T_past, C) agent features
          VELOCITY_CHANNELS: [25, 26]   # channels of (vx, vy) in the centre's frame, m/s
          LENGTH_CHANNEL: 3             # channel of the box length, m
          HEADING_CHANNELS: [23, 24]    # (sin, cos) of the heading in the centre's frame (dense head only)
          FUNCTION: null         # or "package.module:function": function(input_dict) -> the centre
                                 # agents' state, a mapping (or InitialState) with vx0, vy0, heading0,
                                 # length of shape (N,); replaces the channel keys (not with DENSE_HEAD)

A fork whose agent features are laid out differently sets the channels (or a function) here; see
docs/upstream.md.
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable, Mapping, Optional, Tuple

from mtr_kinematic.kinematics import FORMULATIONS, MAX_STEER_BOUND, VARIANCE_MODES

WHEELBASE_RULES = ("length", "scaled", "fixed")
_KEYS = ("FORMULATION", "VARIANCE", "DT", "WHEELBASE_RULE", "WHEELBASE_VALUE", "STEER_BOUND", "DENSE_HEAD",
         "INITIAL_STATE")
_STATE_KEYS = ("TRAJS_KEY", "VELOCITY_CHANNELS", "LENGTH_CHANNEL", "HEADING_CHANNELS", "FUNCTION")
CONFIG_PATH = "MODEL.MOTION_DECODER.KINEMATICS"


class KinematicsConfigError(ValueError):
    """A ``KINEMATICS`` value is missing, unknown or inconsistent; the message names the key."""


@dataclasses.dataclass(frozen=True)
class InitialStateConfig:
    """Where the initial state is read (``KINEMATICS.INITIAL_STATE``); defaults are upstream MTR's layout.

    ``function`` (with its dotted path in ``function_path``) replaces the channel reader for the centre
    agents when set: ``function(input_dict)`` returns vx0, vy0, heading0 and length of shape (N,).
    """

    trajs_key: str = "obj_trajs"
    velocity_channels: Tuple[int, int] = (25, 26)
    length_channel: int = 3
    heading_channels: Tuple[int, int] = (23, 24)
    function_path: Optional[str] = None
    function: Optional[Callable[..., Any]] = dataclasses.field(default=None, compare=False, repr=False)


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
    initial_state: InitialStateConfig = InitialStateConfig()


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


def _channel(value: Any, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise KinematicsConfigError(f"{key} must be a non-negative integer channel index, got {value!r}")
    return int(value)


def _channel_pair(value: Any, key: str) -> Tuple[int, int]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise KinematicsConfigError(f"{key} must be a list of two channel indices, got {value!r}")
    pair = (_channel(value[0], key), _channel(value[1], key))
    if pair[0] == pair[1]:
        raise KinematicsConfigError(f"{key} names channel {pair[0]} twice")
    return pair


def load_function(path: str, key: str) -> Callable[..., Any]:
    """Import ``"package.module:function"`` (or ``"package.module.function"``); errors name ``key``."""
    if not isinstance(path, str) or not path.strip():
        raise KinematicsConfigError(f"{key} must be a dotted path 'package.module:function', got {path!r}")
    module_name, sep, attr = path.partition(":")
    if not sep:
        module_name, _, attr = path.rpartition(".")
    if not module_name or not attr:
        raise KinematicsConfigError(f"{key}={path!r} must look like 'package.module:function'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise KinematicsConfigError(f"{key}={path!r}: cannot import module {module_name!r} ({err})") from err
    fn = module
    for part in attr.split("."):
        if not hasattr(fn, part):
            raise KinematicsConfigError(f"{key}={path!r}: module {module_name!r} has no attribute {attr!r}")
        fn = getattr(fn, part)
    if not callable(fn):
        raise KinematicsConfigError(f"{key}={path!r} is not callable (got {type(fn).__name__})")
    return fn


def parse_initial_state_config(block: Mapping[str, Any] | None, where: str) -> InitialStateConfig:
    """Validate ``KINEMATICS.INITIAL_STATE`` (None: upstream's layout). Errors name the key."""
    if block is None:
        return InitialStateConfig()
    if not isinstance(block, Mapping):
        raise KinematicsConfigError(f"{where} must be a mapping, got {type(block).__name__}")
    unknown = sorted(set(block) - set(_STATE_KEYS))
    if unknown:
        raise KinematicsConfigError(f"{where}: unknown key(s) {unknown}; allowed keys: {list(_STATE_KEYS)}")
    default = InitialStateConfig()
    trajs_key = block.get("TRAJS_KEY", default.trajs_key)
    if not isinstance(trajs_key, str) or not trajs_key:
        raise KinematicsConfigError(f"{where}.TRAJS_KEY must be an input_dict key (a string), got {trajs_key!r}")
    path = block.get("FUNCTION")
    if path is not None:
        channel_keys = sorted(k for k in ("VELOCITY_CHANNELS", "LENGTH_CHANNEL", "HEADING_CHANNELS") if k in block)
        if channel_keys:
            raise KinematicsConfigError(f"{where}.FUNCTION replaces the channel reader: drop {channel_keys} "
                                        "or FUNCTION")
        return InitialStateConfig(trajs_key=trajs_key, function_path=path,
                                  function=load_function(path, f"{where}.FUNCTION"))
    return InitialStateConfig(
        trajs_key=trajs_key,
        velocity_channels=_channel_pair(block.get("VELOCITY_CHANNELS", list(default.velocity_channels)),
                                        f"{where}.VELOCITY_CHANNELS"),
        length_channel=_channel(block.get("LENGTH_CHANNEL", default.length_channel), f"{where}.LENGTH_CHANNEL"),
        heading_channels=_channel_pair(block.get("HEADING_CHANNELS", list(default.heading_channels)),
                                       f"{where}.HEADING_CHANNELS"),
    )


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
    initial_state = parse_initial_state_config(block.get("INITIAL_STATE"), f"{where}.INITIAL_STATE")
    if dense and initial_state.function is not None:
        raise KinematicsConfigError(f"{where}.DENSE_HEAD: true needs the channel reader, but "
                                    f"{where}.INITIAL_STATE.FUNCTION is set (it gives the centre agents only)")
    return KinematicsConfig(
        formulation=formulation,
        variance=variance,
        dt=_positive(block, "DT", 0.1, where),
        wheelbase_rule=rule,
        wheelbase_value=_positive(block, "WHEELBASE_VALUE", 1.0, where),
        steer_bound=steer,
        dense_head=dense,
        initial_state=initial_state,
    )
