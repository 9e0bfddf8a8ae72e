"""Kinematic decoder heads: the adapter that turns a reg head's raw kinematic outputs into MTR's 7 channels.

- :mod:`.config`: ``MODEL.MOTION_DECODER.KINEMATICS`` parsing and validation (:class:`KinematicsConfig`).
- :mod:`.initial_state`: the centre agent's (and, for the dense head, every object's) initial state from
  ``input_dict``.
- :mod:`.adapter`: :class:`KinematicAdapter`, the parameterless last module of a reg head.
- :mod:`.decoder`: :class:`KinematicDecoderMixin` and :func:`make_kinematic_decoder`, which turn any
  ``MTRDecoder`` class (portable, upstream, a fork) into ``KinematicMTRDecoder``.

This package imports no backbone: the concrete classes are made in :mod:`mtr_kinematic.registry`
(``mtr_kinematic.registry.KinematicMTRDecoder`` for the portable backend).
"""
from .adapter import KinematicAdapter
from .config import FORMULATIONS, VARIANCE_MODES, WHEELBASE_RULES, KinematicsConfig, KinematicsConfigError, parse_kinematics_config
from .decoder import KinematicDecoderMixin, make_kinematic_decoder

__all__ = [
    "KinematicAdapter",
    "KinematicDecoderMixin",
    "KinematicsConfig",
    "KinematicsConfigError",
    "FORMULATIONS",
    "VARIANCE_MODES",
    "WHEELBASE_RULES",
    "make_kinematic_decoder",
    "parse_kinematics_config",
]
