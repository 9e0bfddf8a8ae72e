"""Registration of the kinematic decoder into the portable backend and, when importable, upstream MTR.

``register_all()`` (called by ``import mtr_kinematic`` and by :func:`mtr_kinematic.register`) is
idempotent:

- portable: ``mtr_kinematic.backbone.DECODERS['KinematicMTRDecoder']`` = :data:`KinematicMTRDecoder`,
  a subclass of the portable ``MTRDecoder``;
- upstream: when ``mtr.models.motion_decoder`` can be imported (an MTR checkout on ``sys.path`` with its
  ops built, or stand-ins installed), a subclass of upstream's ``MTRDecoder`` goes into that module's
  ``__all__`` dict (which upstream's ``build_motion_decoder`` reads at call time) and onto the module as
  an attribute. Nothing in upstream needs to change; import ``mtr_kinematic`` (or call
  ``mtr_kinematic.register()``) before ``MotionTransformer(cfg.MODEL)`` is built.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
import warnings
from types import ModuleType

from mtr_kinematic.backbone import DECODERS, MTRDecoder
from mtr_kinematic.heads.decoder import make_kinematic_decoder

NAME = "KinematicMTRDecoder"

#: The kinematic decoder on the portable backend.
KinematicMTRDecoder = make_kinematic_decoder(MTRDecoder)

_UPSTREAM_MODULE = "mtr.models.motion_decoder"
_warned = False


def _upstream_decoder_module() -> ModuleType | None:
    """Upstream's decoder package if it is (or can be) imported, else None."""
    global _warned
    mod = sys.modules.get(_UPSTREAM_MODULE)
    if mod is not None:
        return mod
    try:
        if importlib.util.find_spec("mtr") is None or importlib.util.find_spec("mtr.models") is None:
            return None
    except (ImportError, ValueError):
        return None
    try:
        return importlib.import_module(_UPSTREAM_MODULE)
    except Exception as err:  # an MTR checkout without its compiled ops, or a broken one
        if not _warned:
            warnings.warn(
                f"mtr_kinematic: found an upstream 'mtr' package but could not import {_UPSTREAM_MODULE} "
                f"({type(err).__name__}: {err}); KinematicMTRDecoder is registered in the portable backend "
                "only. Build MTR's ops (python setup.py develop) or apply patches/ and call "
                "mtr_kinematic.register() again.",
                RuntimeWarning,
                stacklevel=3,
            )
            _warned = True
        return None


def register_upstream() -> type | None:
    """Put a kinematic subclass of upstream's ``MTRDecoder`` into upstream's registry; return it (or None)."""
    mod = _upstream_decoder_module()
    if mod is None:
        return None
    registry = getattr(mod, "__all__", None)
    base = getattr(mod, "MTRDecoder", None)
    if not isinstance(registry, dict) or base is None:
        warnings.warn(f"{_UPSTREAM_MODULE} has no __all__ dict / MTRDecoder; not registering", RuntimeWarning)
        return None
    existing = registry.get(NAME)
    if existing is not None and issubclass(existing, base) and existing.__module__ == KinematicMTRDecoder.__module__:
        return existing
    if existing is not None:
        raise KeyError(f"upstream decoder registry already has a different {NAME!r}: {existing!r}")
    cls = make_kinematic_decoder(base)
    registry[NAME] = cls
    setattr(mod, NAME, cls)  # keeps `from mtr.models.motion_decoder import *` working
    return cls


def register_all() -> None:
    """Register into the portable registry and, when possible, upstream's (idempotent)."""
    DECODERS.register(KinematicMTRDecoder, NAME)
    register_upstream()
