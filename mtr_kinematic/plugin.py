"""The plugin hook: registration of the kinematic decoder into the portable backend and into upstream MTR.

(The ``Registry`` dict class that the portable backend's registries are made of is
:mod:`mtr_kinematic.utils.class_registry`.)

``register_all()`` (called by ``import mtr_kinematic`` and by :func:`mtr_kinematic.register`) is
idempotent and puts ``KinematicMTRDecoder`` into two registries:

- portable: ``mtr_kinematic.backbone.DECODERS['KinematicMTRDecoder']``, a subclass of the portable
  ``MTRDecoder`` (also :data:`KinematicMTRDecoder` here, made on first access);
- upstream: a subclass of upstream's ``MTRDecoder`` into ``mtr.models.motion_decoder.__all__`` (the dict
  upstream's ``build_motion_decoder`` reads at call time) and onto that module as an attribute. Nothing
  in upstream needs to change.

Neither registry's package is imported just to register into it: ``import mtr_kinematic`` imports
neither the portable backbone nor upstream code (the plugin path stays torch, numpy, easydict and
pyyaml). Each registration happens at once when its package is already imported, and otherwise from a
import hook the moment that package has been imported (again after a fresh re-import) (by the portable ``MotionTransformer``'s
import, by upstream's model module, a launcher, a test). :func:`mtr_kinematic.register` (what patch
0006's launchers call) additionally imports upstream's decoder package right away when it can.

A checkout patched with ``patches/0001`` imports :mod:`mtr_kinematic.compat.upstream_ops` only when an
op is first called, so this package is normally not imported from inside upstream's imports; if it is
(another fork's wiring), importing upstream's decoder right then could hit half-imported modules, so the
hook is used instead; if that very package is the one being imported, the next ``register()`` call
completes the registration.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from types import ModuleType
from typing import Callable, Dict, Optional

from mtr_kinematic.heads.decoder import make_kinematic_decoder

NAME = "KinematicMTRDecoder"

_PORTABLE_MODULE = "mtr_kinematic.backbone"
_UPSTREAM_MODULE = "mtr.models.motion_decoder"
_warned = False


def __getattr__(name: str):
    if name == NAME:  # the portable class, made (and the backbone imported) on first access
        return make_kinematic_decoder(importlib.import_module(_PORTABLE_MODULE).MTRDecoder)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _initializing(module: Optional[ModuleType]) -> bool:
    """True while ``module`` is still executing its import (importlib marks its spec)."""
    return bool(getattr(getattr(module, "__spec__", None), "_initializing", False))


def _upstream_import_in_progress() -> bool:
    """True when some ``mtr`` / ``mtr.*`` module is half-imported (we are inside upstream's imports)."""
    return any(
        _initializing(mod) for name, mod in list(sys.modules.items()) if name == "mtr" or name.startswith("mtr.")
    )


# ------------------------------------------------------------------------------------------ import hook
class _AfterImport(importlib.abc.MetaPathFinder):
    """Runs a callback with a module right after that module has been imported (each time it is)."""

    def __init__(self) -> None:
        self.callbacks: Dict[str, Callable[[ModuleType], object]] = {}
        self._finding = False

    def find_spec(self, fullname, path, target=None):
        if fullname not in self.callbacks or self._finding:
            return None
        self._finding = True
        try:
            spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        finally:
            self._finding = False
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return None
        spec.loader = _CallbackLoader(spec.loader, self.callbacks[fullname])
        return spec  # the hook stays: a later fresh import of the same module registers again


class _CallbackLoader(importlib.abc.Loader):
    """Wraps a module's own loader; calls ``callback(module)`` once the module has executed."""

    def __init__(self, loader, callback: Callable[[ModuleType], object]) -> None:
        self._loader, self._callback = loader, callback

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        self._loader.exec_module(module)
        self._callback(module)  # executed, though importlib still marks it as initialising


_hook = _AfterImport()


def _when_imported(name: str, callback: Callable[[ModuleType], object]) -> None:
    """Call ``callback(module)`` whenever ``name`` is imported from now on (idempotent per name)."""
    _hook.callbacks[name] = callback
    if _hook not in sys.meta_path:
        sys.meta_path.insert(0, _hook)


# ------------------------------------------------------------------------------------------ portable
def register_portable(module: Optional[ModuleType] = None) -> Optional[type]:
    """Put the portable ``KinematicMTRDecoder`` into ``mtr_kinematic.backbone.DECODERS``; return it.

    Without ``module``: registers now if the backbone is imported, else when it gets imported (None).
    """
    mod = module if module is not None else sys.modules.get(_PORTABLE_MODULE)
    if mod is None or (module is None and _initializing(mod)):
        _when_imported(_PORTABLE_MODULE, register_portable)
        return None
    cls = make_kinematic_decoder(mod.MTRDecoder)
    mod.DECODERS.register(cls, NAME)
    return cls


# ------------------------------------------------------------------------------------------ upstream
def _upstream_decoder_module(import_now: bool = True) -> Optional[ModuleType]:
    """Upstream's decoder package if it is imported (or, with ``import_now``, can be imported now).

    Otherwise None, with the import hook set where that helps: registration then happens when
    upstream's decoder package is imported later.
    """
    global _warned
    mod = sys.modules.get(_UPSTREAM_MODULE)
    if mod is not None:
        # half-imported (its own imports led here): the next register() call completes the job
        return None if _initializing(mod) else mod
    if not import_now or _upstream_import_in_progress():
        _when_imported(_UPSTREAM_MODULE, register_upstream)
        return None
    try:
        if importlib.util.find_spec("mtr") is None or importlib.util.find_spec("mtr.models") is None:
            _when_imported(_UPSTREAM_MODULE, register_upstream)
            return None
    except (ImportError, ValueError):
        return None
    try:
        return importlib.import_module(_UPSTREAM_MODULE)
    except Exception as err:  # an MTR checkout without its compiled ops, or a broken one
        if not _warned:
            warnings.warn(
                f"mtr_kinematic: found an upstream 'mtr' package but could not import {_UPSTREAM_MODULE} "
                f"({type(err).__name__}: {err}); KinematicMTRDecoder is not in upstream's registry. "
                "Build MTR's ops (python setup.py develop) or apply the patches "
                "(python -m mtr_kinematic.patches apply PATH) and call mtr_kinematic.register() again.",
                RuntimeWarning,
                stacklevel=3,
            )
            _warned = True
        return None


def register_upstream(module: Optional[ModuleType] = None, import_now: bool = True) -> Optional[type]:
    """Put a kinematic subclass of upstream's ``MTRDecoder`` into upstream's registry; return it (or None).

    Args:
        module: upstream's ``mtr.models.motion_decoder`` (default: looked up, see ``import_now``).
        import_now: import upstream's decoder package if it is importable but not imported yet; False
            leaves upstream alone and registers when (if ever) that package is imported.
    """
    mod = module if module is not None else _upstream_decoder_module(import_now)
    if mod is None:
        return None
    registry = getattr(mod, "__all__", None)
    base = getattr(mod, "MTRDecoder", None)
    if not isinstance(registry, dict) or base is None:
        warnings.warn(
            f"{_UPSTREAM_MODULE} has no __all__ dict / MTRDecoder; not registering", RuntimeWarning, stacklevel=2
        )
        return None
    cls = make_kinematic_decoder(base)
    existing = registry.get(NAME)
    if existing is not None and existing is not cls:
        raise KeyError(f"upstream decoder registry already has a different {NAME!r}: {existing!r}")
    registry[NAME] = cls
    setattr(mod, NAME, cls)  # keeps `from mtr.models.motion_decoder import *` working
    return cls


def register_all(import_upstream: bool = True) -> None:
    """Register into the portable registry and upstream's (idempotent); see the module docstring.

    Args:
        import_upstream: import upstream's decoder package now if it can be imported (``register()``);
            False (what ``import mtr_kinematic`` does) leaves upstream alone until it is imported.
    """
    register_portable()
    register_upstream(import_now=import_upstream)
