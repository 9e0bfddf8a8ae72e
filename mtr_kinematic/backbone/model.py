"""``MotionTransformer``: context encoder + motion decoder, built from the config's ``MODEL`` section.

Training ``forward`` returns ``(loss, tb_dict, disp_dict)``; eval ``forward`` returns the ``batch_dict``
with ``pred_scores (N, K)`` and ``pred_trajs (N, K, F, 7)``. The module tree is
``context_encoder.*`` / ``motion_decoder.*`` as upstream, so upstream ``model_state`` dicts load with
``strict=True``. Checkpoint helpers keep upstream's behaviour and return ``(it, epoch)``.
"""

from __future__ import annotations

import logging
import os
import pickle
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import torch
from torch import Tensor, nn

from . import kernels

__all__ = ["MotionTransformer", "load_checkpoint"]

_LOG = logging.getLogger(__name__)


def load_checkpoint(
    filename: Union[str, os.PathLike], map_location: Any = None, weights_only: bool = True
) -> Dict[str, Any]:
    """``torch.load`` a checkpoint dict with an explicit ``weights_only`` and clear errors.

    MTR's checkpoints (tensors, ints, strings, optimizer dicts) load with ``weights_only=True``, the
    safe default of torch >= 2.6. Pass ``weights_only=False`` only for trusted files that pickled
    other objects (numpy scalars, EasyDicts).

    Raises:
        FileNotFoundError: no such file.
        RuntimeError: the file needs ``weights_only=False`` (the message says so).
        KeyError: the file is not a dict with ``model_state``.
    """
    if not os.path.isfile(filename):
        raise FileNotFoundError(f"checkpoint {filename} does not exist")
    try:
        checkpoint = torch.load(filename, map_location=map_location, weights_only=weights_only)
    except pickle.UnpicklingError as err:
        raise RuntimeError(
            f"checkpoint {filename} holds objects that weights_only=True refuses ({err}); if you trust the file, "
            "load it with weights_only=False"
        ) from err
    if not isinstance(checkpoint, Mapping) or "model_state" not in checkpoint:
        keys = sorted(checkpoint) if isinstance(checkpoint, Mapping) else type(checkpoint).__name__
        raise KeyError(
            f"checkpoint {filename} has no 'model_state' entry (found {keys}); expected MTR's checkpoint dict"
        )
    return dict(checkpoint)


class MotionTransformer(kernels.UsesKernels, nn.Module):
    """The MTR model.

    Args:
        config: the ``MODEL`` EasyDict with ``CONTEXT_ENCODER`` and ``MOTION_DECODER`` sections; their
            ``NAME`` selects the class in :data:`mtr_kinematic.backbone.ENCODERS` / ``DECODERS``. The optional
            ``KERNELS`` key (ours; upstream ignores it) picks the kernel path of every op (``auto``, ``cpu``,
            ``device`` or ``reference``; ``$MTR_KINEMATIC_KERNELS`` overrides it): set once here on every submodule
            (``kernels.set_kernels(model, name)`` changes it later; see :mod:`mtr_kinematic.backbone.kernels`).
    """

    def __init__(self, config: Any) -> None:
        super().__init__()
        from mtr_kinematic import backbone  # the registries live in the package (looked up at build time)

        for section in ("CONTEXT_ENCODER", "MOTION_DECODER"):
            if not isinstance(config, Mapping) or section not in config:
                raise KeyError(f"MODEL.{section} is missing; MotionTransformer needs the MODEL section of the config")
        self.model_cfg = config
        self.context_encoder = backbone.build_context_encoder(config.CONTEXT_ENCODER)
        self.motion_decoder = backbone.build_motion_decoder(
            in_channels=self.context_encoder.num_out_channels, config=config.MOTION_DECODER
        )
        # MODEL.KERNELS (or the environment's override) into every module that runs an op, once
        kernels.set_kernels(self, kernels.requested_kernels(config.get("KERNELS", "auto"), where="MODEL.KERNELS"))

    def forward(self, batch_dict: Dict[str, Any]):
        """Encoder then decoder; training: ``(loss, tb_dict, disp_dict)``, eval: ``batch_dict``."""
        batch_dict = self.context_encoder(batch_dict)
        batch_dict = self.motion_decoder(batch_dict)
        if self.training:
            loss, tb_dict, disp_dict = self.get_loss()
            value = tb_dict.get("loss")  # the decoder's get_loss reads it back with its other scalars
            if value is None:
                value = loss.item()
            tb_dict["loss"] = disp_dict["loss"] = value
            return loss, tb_dict, disp_dict
        return batch_dict

    def get_loss(self) -> Tuple[Tensor, Dict[str, float], Dict[str, float]]:
        """The decoder's loss of the last training forward."""
        return self.motion_decoder.get_loss()

    def _open(
        self, filename: Union[str, os.PathLike], to_cpu: bool, weights_only: bool, logger: logging.Logger
    ) -> Dict[str, Any]:
        """Read a checkpoint onto the CPU (``to_cpu``) or this model's device, logging where and which version."""
        location = torch.device("cpu") if to_cpu else next(self.parameters()).device
        checkpoint = load_checkpoint(filename, map_location=location, weights_only=weights_only)
        logger.info(
            "reading checkpoint %s (%d model entries) onto %s%s",
            filename,
            len(checkpoint["model_state"]),
            location,
            "" if checkpoint.get("version") is None else f", written by {checkpoint['version']}",
        )
        return checkpoint

    @staticmethod
    def _progress(checkpoint: Mapping[str, Any]) -> Tuple[float, int]:
        """``(it, epoch)`` of a checkpoint, 0.0 and -1 when it does not record them."""
        return checkpoint.get("it", 0.0), checkpoint.get("epoch", -1)

    def _compatible_entries(self, disk_state: Mapping[str, Tensor], logger: logging.Logger) -> Dict[str, Tensor]:
        """The entries of ``disk_state`` whose name and shape this model has; every other one is logged."""
        own_shapes = {name: value.shape for name, value in self.state_dict().items()}
        unknown = [name for name in disk_state if name not in own_shapes]
        reshaped = [name for name in disk_state if name in own_shapes and own_shapes[name] != disk_state[name].shape]
        for name in unknown:
            logger.info("skipped (not found in model): %s %s", name, tuple(disk_state[name].shape))
        for name in reshaped:
            logger.info(
                "skipped (shape does not match): %s, checkpoint %s vs model %s",
                name,
                tuple(disk_state[name].shape),
                tuple(own_shapes[name]),
            )
        dropped = set(unknown) | set(reshaped)
        return {name: value for name, value in disk_state.items() if name not in dropped}

    def load_params_with_optimizer(
        self,
        filename: Union[str, os.PathLike],
        to_cpu: bool = False,
        optimizer: Optional[torch.optim.Optimizer] = None,
        logger: Optional[logging.Logger] = None,
        weights_only: bool = True,
    ) -> Tuple[float, int]:
        """Resume: load ``model_state`` strictly (and ``optimizer_state`` when an optimizer is given).

        Tensors are mapped to the CPU with ``to_cpu``, else to the model's device (upstream leaves them
        where they were saved, which fails on a machine without that device).

        Returns:
            ``(it, epoch)`` from the checkpoint (defaults 0.0 and -1).
        """
        logger = logger or _LOG
        checkpoint = self._open(filename, to_cpu, weights_only, logger)
        if optimizer is not None and "optimizer_state" not in checkpoint:
            raise KeyError(f"checkpoint {filename} has no 'optimizer_state'; load it without an optimizer")
        self.load_state_dict(checkpoint["model_state"], strict=True)
        if optimizer is not None:
            optimizer.load_state_dict(checkpoint["optimizer_state"])
        logger.info(
            "restored all %d model entries%s",
            len(checkpoint["model_state"]),
            " and the optimizer state" if optimizer is not None else "",
        )
        return self._progress(checkpoint)

    def load_params_from_file(
        self,
        filename: Union[str, os.PathLike],
        logger: Optional[logging.Logger] = None,
        to_cpu: bool = False,
        weights_only: bool = True,
    ) -> Tuple[float, int]:
        """Load the entries of ``model_state`` whose key and shape match this model; log the rest.

        Returns:
            ``(it, epoch)`` from the checkpoint (defaults 0.0 and -1).
        """
        logger = logger or _LOG
        checkpoint = self._open(filename, to_cpu, weights_only, logger)
        usable = self._compatible_entries(checkpoint["model_state"], logger)
        missing = self.load_state_dict(usable, strict=False).missing_keys  # nothing unexpected after the filter
        logger.info(
            "loaded %d of the model's %d entries; %d left at their initial values: %s",
            len(usable),
            len(usable) + len(missing),
            len(missing),
            missing,
        )
        return self._progress(checkpoint)
