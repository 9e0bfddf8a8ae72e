"""Alias of :mod:`mtr_kinematic.utils.class_registry` (the ``Registry`` dict class), kept for the import path
``mtr_kinematic.utils.registry`` that earlier code and users' forks name; import from ``class_registry`` in new code.
"""
from __future__ import annotations

from mtr_kinematic.utils.class_registry import Registry

__all__ = ["Registry"]
