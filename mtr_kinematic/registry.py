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

When this package is first imported from *inside* upstream's own imports (a checkout patched with
``patches/0001``: its op wrappers import :mod:`mtr_kinematic.compat.upstream_ops` when the compiled ops
are missing), importing upstream's decoder package right then would hit upstream's partially imported
modules. Registration is then deferred: a one-shot import hook registers as soon as
``mtr.models.motion_decoder`` has finished importing (or, if that very module is the one being
imported, the next ``register()`` call does, which patch 0006's launchers make).
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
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


def _initializing(module: ModuleType | None) -> bool:
    """True while ``module`` is still executing its import (importlib marks its spec)."""
    return bool(getattr(getattr(module, "__spec__", None), "_initializing", False))


def _upstream_import_in_progress() -> bool:
    """True when some ``mtr`` / ``mtr.*`` module is half-imported (we are inside upstream's imports)."""
    return any(_initializing(mod) for name, mod in list(sys.modules.items())
               if name == "mtr" or name.startswith("mtr."))


class _RegisterAfterImport(importlib.abc.MetaPathFinder):
    """One-shot import hook: runs :func:`register_upstream` right after upstream's decoder package loads."""

    def __init__(self) -> None:
        self._finding = False

    def find_spec(self, fullname, path, target=None):
        if fullname != _UPSTREAM_MODULE or self._finding:
            return None
        self._finding = True
        try:
            spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        finally:
            self._finding = False
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return None
        spec.loader = _RegisteringLoader(spec.loader, self)
        return spec


class _RegisteringLoader(importlib.abc.Loader):
    """Wraps upstream's loader of ``mtr.models.motion_decoder``; registers once the module has executed."""

    def __init__(self, loader, hook: _RegisterAfterImport) -> None:
        self._loader, self._hook = loader, hook

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        self._loader.exec_module(module)
        _remove_hook(self._hook)
        register_upstream(module)  # executed, though importlib still marks it as initialising


_hook: _RegisterAfterImport | None = None


def _install_hook() -> None:
    global _hook
    if _hook is None:
        _hook = _RegisterAfterImport()
        sys.meta_path.insert(0, _hook)


def _remove_hook(hook: _RegisterAfterImport) -> None:
    global _hook
    if hook in sys.meta_path:
        sys.meta_path.remove(hook)
    if _hook is hook:
        _hook = None


def _upstream_decoder_module() -> ModuleType | None:
    """Upstream's decoder package if it is (or can be) imported now, else None (maybe deferred)."""
    global _warned
    mod = sys.modules.get(_UPSTREAM_MODULE)
    if mod is not None:
        # half-imported (its own imports led here): the next register() call completes the job
        return None if _initializing(mod) else mod
    if _upstream_import_in_progress():
        _install_hook()
        return None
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


def register_upstream(module: ModuleType | None = None) -> type | None:
    """Put a kinematic subclass of upstream's ``MTRDecoder`` into upstream's registry; return it (or None).

    Args:
        module: upstream's ``mtr.models.motion_decoder`` (default: imported here when possible).
    """
    mod = module if module is not None else _upstream_decoder_module()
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
