"""The kernel paths: which implementation of a backbone op runs (``MODEL.KERNELS``), and the registry of the forms.

Every op of the portable backbone (kNN, local attention, map collection, the polyline encoders' point stages,
the FFNs, dropout, the masked row gathers and scatters) exists in up to three forms:

- ``reference``: the plainest torch expression (autograd everywhere, ``F.dropout``, no blocking, no threads): the
  definition that the other two are checked against (and the one checked against upstream MTR). It is the code in
  ``backbone/ops`` and ``backbone/layers``;
- ``cpu`` (:mod:`.cpu`): the CPU fast paths (blocking for caches, work spread over threads, hand-written backward
  passes, recomputation, cheap dropout masks); CPU tensors only;
- ``device`` (:mod:`.device`): what a GPU runs: whole-batch vectorised ops, few kernel launches, host
  synchronisations only where an output shape depends on the data; any device (``cuda``, ``mps``, ``meta``, and
  ``cpu`` when asked for).

The path is explicit from the config to every op, with no process-wide state:

1. :class:`~mtr_kinematic.backbone.model.MotionTransformer` reads ``MODEL.KERNELS`` once at construction
   (:func:`requested_kernels`: the environment variable :data:`ENV_VAR` overrides it) and hands it to every
   submodule with :func:`set_kernels`;
2. each module that runs an op (a :class:`UsesKernels`) keeps the requested value in its ``kernels`` attribute and
   passes it to the op functions it calls (their ``kernels=`` argument, ``auto`` by default);
3. an op resolves it for the tensor it works on (:func:`resolve_path`: ``auto`` is ``cpu`` for CPU tensors,
   ``device`` elsewhere) and runs the form registered for it (:func:`form`).

``set_kernels(model, "reference")`` switches a built model (tests, benchmarks). Backward passes follow what the
forward chose.

Forms are registered per op (:func:`register_form`): the reference next to the op, the others in :mod:`.cpu` and
:mod:`.device`, one module per op; :func:`registered_forms` lists them, and a test checks that every op has all
three and that each agrees with its reference.
"""

from __future__ import annotations

import os
from typing import Callable, Dict, Tuple, TypeVar, Union

import torch
from torch import nn

__all__ = [
    "ENV_VAR",
    "KERNELS",
    "PATHS",
    "UsesKernels",
    "check_kernels",
    "form",
    "register_form",
    "registered_forms",
    "requested_kernels",
    "resolve_path",
    "set_kernels",
]

#: The accepted values of ``MODEL.KERNELS``, :func:`set_kernels`, the ops' ``kernels=`` and :data:`ENV_VAR`.
KERNELS = ("auto", "cpu", "device", "reference")

#: The forms an op has (what :func:`resolve_path` returns).
PATHS = ("reference", "cpu", "device")

#: Environment variable that overrides ``MODEL.KERNELS`` when a model is built (``MTR_KINEMATIC_KERNELS=device ...``).
ENV_VAR = "MTR_KINEMATIC_KERNELS"

F = TypeVar("F", bound=Callable)


def check_kernels(value: object, where: str = "MODEL.KERNELS") -> str:
    """Return ``value`` if it is one of :data:`KERNELS`, else raise ``ValueError`` naming ``where``."""
    if not isinstance(value, str) or value not in KERNELS:
        raise ValueError(
            f"{where}={value!r} is invalid; allowed values: {', '.join(KERNELS)} "
            "(auto: cpu kernels for CPU tensors, device kernels elsewhere)"
        )
    return value


def requested_kernels(configured: object = "auto", where: str = "MODEL.KERNELS") -> str:
    """The value a model built now runs: :data:`ENV_VAR` when it is set, else ``configured`` (both checked)."""
    env = os.environ.get(ENV_VAR)
    if env:
        return check_kernels(env, where=f"environment variable {ENV_VAR}")
    return check_kernels(configured, where=where)


def resolve_path(requested: str, where: Union[torch.Tensor, torch.device, str]) -> str:
    """``'reference'``, ``'cpu'`` or ``'device'``: the form of an op to run for ``requested`` on ``where``'s device.

    Raises:
        ValueError: ``requested`` is not one of :data:`KERNELS`, or ``cpu`` kernels for a tensor that is not on the
            CPU.
    """
    device = where.device if isinstance(where, torch.Tensor) else torch.device(where)
    if requested == "auto":
        return "cpu" if device.type == "cpu" else "device"
    check_kernels(requested, where="kernels")
    if requested == "cpu" and device.type != "cpu":
        raise ValueError(
            f"kernels 'cpu' run CPU tensors only, got a tensor on {device}; use auto, device or "
            f"reference (MODEL.KERNELS, {ENV_VAR} or kernels.set_kernels)"
        )
    return requested


class UsesKernels:
    """Mixin of the backbone modules that run ops with several forms: ``kernels`` is the requested value (one of
    :data:`KERNELS`; ``auto`` until :func:`set_kernels` sets it), which the module passes to the ops it calls."""

    kernels: str = "auto"

    def kernel_path(self, where: Union[torch.Tensor, torch.device, str]) -> str:
        """:func:`resolve_path` of this module's ``kernels`` for ``where``."""
        return resolve_path(self.kernels, where)


M = TypeVar("M", bound=nn.Module)


def set_kernels(module: M, name: str) -> M:
    """Set ``kernels = name`` on ``module`` and every submodule that is a :class:`UsesKernels`; returns ``module``."""
    check_kernels(name, where="set_kernels(name)")
    for sub in module.modules():
        if isinstance(sub, UsesKernels):
            sub.kernels = name
    return module


_FORMS: Dict[Tuple[str, str], Callable] = {}


def register_form(op: str, path: str) -> Callable[[F], F]:
    """Decorator: ``fn`` is ``op``'s form for ``path`` (one of :data:`PATHS`); a second form for the same pair is
    refused."""
    if path not in PATHS:
        raise ValueError(f"register_form({op!r}, {path!r}): path must be one of {', '.join(PATHS)}")

    def add(fn: F) -> F:
        if (op, path) in _FORMS:
            raise ValueError(
                f"kernel form {op!r} / {path!r} is already registered ({_FORMS[op, path].__module__}."
                f"{_FORMS[op, path].__qualname__}); register the new form under another op name"
            )
        _FORMS[op, path] = fn
        return fn

    return add


def form(op: str, path: str) -> Callable:
    """The registered form of ``op`` for ``path`` (``KeyError`` naming the registered ops when there is none)."""
    try:
        return _FORMS[op, path]
    except KeyError:
        ops = sorted({name for name, _ in _FORMS})
        raise KeyError(f"no {path!r} form of kernel op {op!r}; registered ops: {', '.join(ops)}") from None


def registered_forms() -> Dict[str, Dict[str, Callable]]:
    """``{op: {path: fn}}`` of every registered form (a copy)."""
    out: Dict[str, Dict[str, Callable]] = {}
    for (op, path), fn in sorted(_FORMS.items()):
        out.setdefault(op, {})[path] = fn
    return out
