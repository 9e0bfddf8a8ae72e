"""Alias of :mod:`mtr_kinematic.plugin` (the plugin hook that registers ``KinematicMTRDecoder`` into the portable
and upstream decoder registries), kept for the import path ``mtr_kinematic.registry`` that issues, the docs and
users' launchers name (``mtr_kinematic.registry.KinematicMTRDecoder``, ``register_all``). Every attribute is the
plugin module's own (one state: the import hook, the registered classes); import from ``plugin`` in new code.
"""
from __future__ import annotations

from typing import Any

from mtr_kinematic import plugin as _plugin
from mtr_kinematic.plugin import NAME, register_all, register_portable, register_upstream

__all__ = ["NAME", "register_all", "register_portable", "register_upstream"]


def __getattr__(name: str) -> Any:
    return getattr(_plugin, name)  # KinematicMTRDecoder (made on first access) and the rest of the plugin module
