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

__all__ = ["MotionTransformer", "load_checkpoint"]

_LOG = logging.getLogger(__name__)


def load_checkpoint(filename: Union[str, os.PathLike], map_location: Any = None, weights_only: bool = True) -> Dict[str, Any]:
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
        raise KeyError(f"checkpoint {filename} has no 'model_state' entry (found {keys}); expected MTR's checkpoint dict")
    return dict(checkpoint)


class MotionTransformer(nn.Module):
    """The MTR model.

    Args:
        config: the ``MODEL`` EasyDict with ``CONTEXT_ENCODER`` and ``MOTION_DECODER`` sections; their
            ``NAME`` selects the class in :data:`mtr_kinematic.backbone.ENCODERS` / ``DECODERS``.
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

    def forward(self, batch_dict: Dict[str, Any]):
        """Encoder then decoder; training: ``(loss, tb_dict, disp_dict)``, eval: ``batch_dict``."""
        batch_dict = self.context_encoder(batch_dict)
        batch_dict = self.motion_decoder(batch_dict)
        if self.training:
            loss, tb_dict, disp_dict = self.get_loss()
            tb_dict["loss"] = loss.item()
            disp_dict["loss"] = loss.item()
            return loss, tb_dict, disp_dict
        return batch_dict

    def get_loss(self) -> Tuple[Tensor, Dict[str, float], Dict[str, float]]:
        """The decoder's loss of the last training forward."""
        return self.motion_decoder.get_loss()

    def _device(self) -> torch.device:
        return next(self.parameters()).device

    def load_params_with_optimizer(
        self, filename: Union[str, os.PathLike], to_cpu: bool = False, optimizer: Optional[torch.optim.Optimizer] = None,
        logger: Optional[logging.Logger] = None, weights_only: bool = True,
    ) -> Tuple[float, int]:
        """Resume: load ``model_state`` strictly (and ``optimizer_state`` when an optimizer is given).

        Tensors are mapped to the CPU with ``to_cpu``, else to the model's device (upstream leaves them
        where they were saved, which fails on a machine without that device).

        Returns:
            ``(it, epoch)`` from the checkpoint (defaults 0.0 and -1).
        """
        logger = logger or _LOG
        location = torch.device("cpu") if to_cpu else self._device()
        logger.info("==> Loading parameters from checkpoint %s to %s", filename, location)
        checkpoint = load_checkpoint(filename, map_location=location, weights_only=weights_only)
        self.load_state_dict(checkpoint["model_state"], strict=True)
        if optimizer is not None:
            if "optimizer_state" not in checkpoint:
                raise KeyError(f"checkpoint {filename} has no 'optimizer_state'; load it without an optimizer")
            logger.info("==> Loading optimizer parameters from checkpoint %s", filename)
            optimizer.load_state_dict(checkpoint["optimizer_state"])
        if "version" in checkpoint:
            logger.info("==> Checkpoint trained from version: %s", checkpoint["version"])
        logger.info("==> Done (loaded %d/%d)", len(checkpoint["model_state"]), len(checkpoint["model_state"]))
        return checkpoint.get("it", 0.0), checkpoint.get("epoch", -1)

    def load_params_from_file(
        self, filename: Union[str, os.PathLike], logger: Optional[logging.Logger] = None, to_cpu: bool = False,
        weights_only: bool = True,
    ) -> Tuple[float, int]:
        """Load the entries of ``model_state`` whose key and shape match this model; log the rest.

        Returns:
            ``(it, epoch)`` from the checkpoint (defaults 0.0 and -1).
        """
        logger = logger or _LOG
        location = torch.device("cpu") if to_cpu else self._device()
        logger.info("==> Loading parameters from checkpoint %s to %s", filename, location)
        checkpoint = load_checkpoint(filename, map_location=location, weights_only=weights_only)
        disk_state = checkpoint["model_state"]
        if checkpoint.get("version") is not None:
            logger.info("==> Checkpoint trained from version: %s", checkpoint["version"])
        logger.info("The number of disk ckpt keys: %d", len(disk_state))
        own_state = self.state_dict()
        usable = {}
        for key, value in disk_state.items():
            if key not in own_state:
                logger.info("Ignore key in disk (not found in model): %s, shape=%s", key, tuple(value.shape))
            elif own_state[key].shape != value.shape:
                logger.info(
                    "Ignore key in disk (shape does not match): %s, load_shape=%s, model_shape=%s",
                    key, tuple(value.shape), tuple(own_state[key].shape),
                )
            else:
                usable[key] = value
        missing, unexpected = self.load_state_dict(usable, strict=False)
        logger.info("Missing keys: %s", missing)
        logger.info("The number of missing keys: %d", len(missing))
        logger.info("The number of unexpected keys: %d", len(unexpected))
        logger.info("==> Done (total keys %d)", len(own_state))
        return checkpoint.get("it", 0.0), checkpoint.get("epoch", -1)
