"""Kinematic decoder heads: the adapter that turns a reg head's raw kinematic outputs into MTR's 7 channels.

- :mod:`.config`: ``MODEL.MOTION_DECODER.KINEMATICS`` parsing and validation (:class:`KinematicsConfig`).
- :mod:`.initial_state`: the centre agent's (and, for the dense head, every object's) initial state from
  ``input_dict``.
- :mod:`.adapter`: :class:`KinematicAdapter`, the parameterless last module of a reg head.
- :mod:`.decoder`: :class:`KinematicDecoderMixin` and :func:`make_kinematic_decoder`, which turn any
  decoder class that keeps MTR's method names (portable, upstream, a fork) into ``KinematicMTRDecoder``;
  a fork with another agent-feature layout sets ``KINEMATICS.INITIAL_STATE`` (see docs/upstream.md).

This package imports no backbone: the concrete classes are made in :mod:`mtr_kinematic.plugin`
(``mtr_kinematic.plugin.KinematicMTRDecoder`` for the portable backend).
"""

from .adapter import KinematicAdapter
from .config import (
    WHEELBASE_RULES,
    InitialStateConfig,
    KinematicsConfig,
    KinematicsConfigError,
    parse_kinematics_config,
)
from .decoder import (
    REQUIRED_METHODS,
    UNKNOWN_SECTION,
    KinematicDecoderMixin,
    make_kinematic_decoder,
    register_kinematic_decoders,
)

__all__ = [
    "InitialStateConfig",
    "KinematicAdapter",
    "KinematicDecoderMixin",
    "KinematicsConfig",
    "KinematicsConfigError",
    "REQUIRED_METHODS",
    "WHEELBASE_RULES",
    "UNKNOWN_SECTION",
    "make_kinematic_decoder",
    "parse_kinematics_config",
    "register_kinematic_decoders",
]
