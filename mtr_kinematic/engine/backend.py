"""Which ``MotionTransformer`` the launchers build: the portable one or upstream MTR's.

``portable`` (default): :class:`mtr_kinematic.backbone.MotionTransformer`, CPU or CUDA, no checkout.
``upstream``: ``mtr.models.model.MotionTransformer`` from an importable MTR checkout, found through
``$MTR_ROOT`` (put first on ``sys.path``) or ``sys.path`` itself; ``mtr_kinematic.register()`` then puts
``KinematicMTRDecoder`` into upstream's decoder registry. Upstream needs its compiled ops (or the patch
series in ``patches/``) and, without the device patch, a GPU.
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path
from typing import Any

from torch import nn

__all__ = ["BACKENDS", "BackendError", "build_model"]

BACKENDS = ("portable", "upstream")


class BackendError(RuntimeError):
    """The requested backend cannot be built."""


def _import_upstream_model() -> Any:
    root = os.environ.get("MTR_ROOT")
    if root:
        path = Path(root).expanduser().resolve()
        if not (path / "mtr" / "models" / "model.py").is_file():
            raise BackendError(f"MTR_ROOT={path} is not an MTR checkout (mtr/models/model.py is missing)")
        if str(path) not in sys.path:
            sys.path.insert(0, str(path))
    try:
        module = importlib.import_module("mtr.models.model")
    except Exception as err:  # noqa: BLE001 - any import failure gets the same advice
        hint = (
            "set MTR_ROOT to an MTR checkout"
            if not root
            else "build its ops (cd $MTR_ROOT && python setup.py develop) or apply our patches "
            "(python -m mtr_kinematic.patches apply $MTR_ROOT)"
        )
        raise BackendError(
            f"--backend upstream: cannot import upstream MTR's mtr.models.model ({type(err).__name__}: {err}); {hint}"
        ) from err
    import mtr_kinematic

    mtr_kinematic.register()
    return module.MotionTransformer


def build_model(model_cfg: Any, backend: str = "portable") -> nn.Module:
    """``MotionTransformer(model_cfg)`` of ``backend``.

    Raises:
        BackendError: unknown backend, or upstream cannot be imported (the message says what to do).
    """
    if backend not in BACKENDS:
        raise BackendError(f"--backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if backend == "portable":
        from mtr_kinematic.backbone import MotionTransformer

        return MotionTransformer(model_cfg)
    return _import_upstream_model()(config=model_cfg)
