"""Portable, device-agnostic MTR backbone (pure PyTorch), checkpoint-compatible with upstream MTR.

Registries (``Registry`` dicts looked up by ``config.NAME`` at build time, like upstream's ``__all__``
dicts; they reject a second class under a taken name):

- :data:`ENCODERS` (alias ``encoder_registry``): ``MTREncoder``;
- :data:`DECODERS` (alias ``decoder_registry``): ``MTRDecoder``.

A plugin registers with ``DECODERS.register(MyDecoder)`` before :class:`MotionTransformer` is built and
sets ``MODEL.MOTION_DECODER.NAME: MyDecoder``.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from mtr_kinematic.utils.class_registry import Registry

from .context_encoder import MTREncoder
from .motion_decoder import MTRDecoder

__all__ = [
    "ENCODERS",
    "DECODERS",
    "encoder_registry",
    "decoder_registry",
    "build_context_encoder",
    "build_motion_decoder",
    "MotionTransformer",
    "MTREncoder",
    "MTRDecoder",
]

ENCODERS = Registry("context encoder")
DECODERS = Registry("motion decoder")
encoder_registry = ENCODERS
decoder_registry = DECODERS

ENCODERS.register(MTREncoder)
DECODERS.register(MTRDecoder)


def _name_of(config: Any, section: str) -> str:
    name = config.get("NAME") if hasattr(config, "get") else None
    if not name:
        raise KeyError(f"MODEL.{section}.NAME is missing; set it to one of the registered names")
    return name


def build_context_encoder(config: Any) -> nn.Module:
    """Build ``ENCODERS[config.NAME](config=config)`` from the ``MODEL.CONTEXT_ENCODER`` section."""
    cls = ENCODERS.get_checked(_name_of(config, "CONTEXT_ENCODER"), field="MODEL.CONTEXT_ENCODER.NAME")
    return cls(config=config)


def build_motion_decoder(in_channels: int, config: Any) -> nn.Module:
    """Build ``DECODERS[config.NAME](in_channels=..., config=config)`` from ``MODEL.MOTION_DECODER``."""
    cls = DECODERS.get_checked(_name_of(config, "MOTION_DECODER"), field="MODEL.MOTION_DECODER.NAME")
    return cls(in_channels=in_channels, config=config)


from .kernels import cpu as _cpu_forms  # noqa: E402, F401  (registers the cpu forms of the ops)
from .kernels import device as _device_forms  # noqa: E402, F401  (registers the device forms)
from .model import MotionTransformer  # noqa: E402  (uses the builders above at construction time)
