"""``KinematicMTRDecoder``: MTR's motion decoder with kinematic reg heads.

:class:`KinematicDecoderMixin` changes exactly three things of whichever ``MTRDecoder`` it is mixed
into (the portable one, upstream's, or a fork's that keeps upstream's method names):

- ``build_motion_head``: each reg head MLP outputs F * P raw kinematic channels and ends in a
  parameterless :class:`~mtr_kinematic.heads.adapter.KinematicAdapter` that turns them into the 7
  channels; the cls heads are untouched.
- ``build_dense_future_prediction_layers`` (only with ``KINEMATICS.DENSE_HEAD: True``): the same for
  the dense future head, rolled out from each object's own last valid state.
- ``forward``: reads the initial states (and, with ``KINEMATICS.PER_TYPE``, the centre objects' types)
  from ``input_dict`` and hands them to the adapters, then runs
  the base decoder unchanged, so the decoder loop, the next layer's dynamic query centre (the
  kinematic 8 s endpoint), map collection, losses and NMS stay the base class's.
"""

from __future__ import annotations

import copy
from functools import cached_property
from typing import TYPE_CHECKING, Any, Dict, Iterator, Mapping, Tuple

from torch import nn

from mtr_kinematic.heads.adapter import KinematicAdapter
from mtr_kinematic.heads.config import KinematicsConfig, parse_kinematics_config
from mtr_kinematic.heads.initial_state import center_initial_state, center_type_rows, dense_initial_state


def _kinematic_mlp(mlp: nn.Sequential, adapter: KinematicAdapter) -> nn.Sequential:
    """Return ``mlp`` (its last layer a Linear to F * 7) rebuilt to output F * P, with the adapter appended."""
    layers = list(mlp)
    last = layers[-1]
    if not isinstance(last, nn.Linear):
        raise TypeError(f"expected the head MLP to end in nn.Linear, got {type(last).__name__}")
    layers[-1] = nn.Linear(last.in_features, adapter.out_channels, bias=last.bias is not None)
    return nn.Sequential(*layers, adapter)


class KinematicDecoderMixin:
    """Mix into an ``MTRDecoder`` class (``class K(KinematicDecoderMixin, MTRDecoder)``); see the module doc."""

    #: extra ``MOTION_DECODER`` keys this subclass reads (the portable decoder's config check honours it)
    CONFIG_KEYS = ("KINEMATICS",)

    if TYPE_CHECKING:  # what the decoder class it is mixed into provides (see make_kinematic_decoder)
        model_cfg: Mapping[str, Any]
        num_future_frames: int
        motion_reg_heads: nn.ModuleList
        dense_future_head: nn.Sequential

        def parameters(self) -> Iterator[nn.Parameter]: ...

    @cached_property
    def kinematics(self) -> KinematicsConfig:
        """The validated ``MODEL.MOTION_DECODER.KINEMATICS`` block (parsed on first use, at build time)."""
        return parse_kinematics_config(self.model_cfg.get("KINEMATICS"))

    def build_motion_head(
        self, in_channels: int, hidden_size: int, num_decoder_layers: int
    ) -> Tuple[nn.ModuleList, nn.ModuleList, Any]:
        """The base's heads with each reg head rebuilt to F * P raw outputs and the adapter appended."""
        reg_heads, cls_heads, vel_heads = super().build_motion_head(  # type: ignore[misc]  # the base decoder's
            in_channels=in_channels, hidden_size=hidden_size, num_decoder_layers=num_decoder_layers
        )
        if vel_heads is not None:
            raise NotImplementedError("separate velocity heads are not supported by the kinematic decoder")
        adapter = KinematicAdapter(self.kinematics, self.num_future_frames)
        head = _kinematic_mlp(reg_heads[0], adapter)
        reg_heads = nn.ModuleList([copy.deepcopy(head) for _ in range(num_decoder_layers)])
        return reg_heads, cls_heads, vel_heads

    def build_dense_future_prediction_layers(self, hidden_dim: int, num_future_frames: int) -> None:
        """The base's dense head; with ``DENSE_HEAD`` its MLP rebuilt to raw kinematic outputs + adapter."""
        super().build_dense_future_prediction_layers(  # type: ignore[misc]  # the base decoder's
            hidden_dim=hidden_dim, num_future_frames=num_future_frames
        )
        if self.kinematics.dense_head:
            adapter = KinematicAdapter(self.kinematics, num_future_frames)
            self.dense_future_head = _kinematic_mlp(self.dense_future_head, adapter)

    def _adapters(self) -> Iterator[Tuple[KinematicAdapter, str]]:
        heads = [(head, "center") for head in self.motion_reg_heads]
        if self.kinematics.dense_head:
            heads.append((self.dense_future_head, "dense"))
        for head, kind in heads:
            adapter = head[-1]  # type: ignore[index]  # an nn.Sequential that _kinematic_mlp built
            assert isinstance(adapter, KinematicAdapter)
            yield adapter, kind

    def forward(self, batch_dict: Dict[str, Any]) -> Any:
        """Set the adapters' initial states from ``batch_dict['input_dict']``, then run the base's forward."""
        input_dict = batch_dict["input_dict"]
        feature = batch_dict.get("obj_feature")
        if feature is None:  # a fork that names the encoder output differently: follow the parameters
            feature = next(self.parameters())
        types = None
        if self.kinematics.per_type is not None:
            types = center_type_rows(input_dict, feature.device)
        center = center_initial_state(input_dict, self.kinematics, feature.device, feature.dtype, types)
        dense = None
        if self.kinematics.dense_head:
            dense = dense_initial_state(input_dict, batch_dict["obj_mask"], self.kinematics, feature.dtype)
        for adapter, kind in self._adapters():
            adapter.set_initial_state(center, types) if kind == "center" else adapter.set_initial_state(dense)
        try:
            return super().forward(batch_dict)  # type: ignore[misc]  # the base decoder's
        finally:
            for adapter, _ in self._adapters():
                adapter.set_initial_state(None)


#: what a base decoder must define (MTR's names) for the mixin to work
REQUIRED_METHODS = ("build_motion_head", "build_dense_future_prediction_layers", "forward")
_MADE: Dict[Tuple[type, str], type] = {}


def make_kinematic_decoder(base: type, name: str = "KinematicMTRDecoder") -> type:
    """A subclass of ``base`` (any decoder class that keeps MTR's method names) with kinematic reg heads.

    The documented way to put the heads into a fork's decoder, whether or not it is built through
    upstream's registry. ``base`` must provide what upstream's ``MTRDecoder`` does:

    - ``__init__`` sets ``self.model_cfg`` (a mapping holding the ``KINEMATICS`` block) and
      ``self.num_future_frames`` (F) before it calls ``build_motion_head``;
    - ``build_motion_head(in_channels, hidden_size, num_decoder_layers)`` returns ``(reg_heads, cls_heads,
      vel_heads)`` with ``reg_heads[l]`` an ``nn.Sequential`` ending in ``nn.Linear(..., F * 7)`` whose
      output the decoder reads as (N * Q, F * 7) rows, centre-major, and ``vel_heads`` None;
    - ``build_dense_future_prediction_layers(hidden_dim, num_future_frames)`` sets
      ``self.dense_future_head`` (only used with ``KINEMATICS.DENSE_HEAD: True``);
    - ``forward(batch_dict)`` with ``batch_dict['input_dict']`` holding the agent features
      (``obj_trajs`` unless ``KINEMATICS.INITIAL_STATE`` says otherwise) and ``track_index_to_predict``.

    A fork with another agent-feature layout configures the channels (or a function) under
    ``KINEMATICS.INITIAL_STATE`` (:mod:`mtr_kinematic.heads.config`). Calling this twice with the same
    ``base`` and ``name`` returns the same class; a class that already is kinematic is returned as is.

    Raises:
        TypeError: ``base`` is not a class, or lacks one of :data:`REQUIRED_METHODS` (named).
    """
    if not isinstance(base, type):
        raise TypeError(f"make_kinematic_decoder expects a decoder class, got {base!r}")
    if issubclass(base, KinematicDecoderMixin):
        return base
    missing = [m for m in REQUIRED_METHODS if not callable(getattr(base, m, None))]
    if missing:
        raise TypeError(
            f"{base.__module__}.{base.__qualname__} lacks {missing}: make_kinematic_decoder needs a "
            f"decoder with MTR's method names {list(REQUIRED_METHODS)}"
        )
    key = (base, name)
    if key not in _MADE:
        _MADE[key] = type(
            name,
            (KinematicDecoderMixin, base),
            {
                "__doc__": f"{base.__module__}.{base.__qualname__} with kinematic reg heads (see mtr_kinematic.heads).",
                "__module__": __name__,
                "__qualname__": name,
            },
        )
    return _MADE[key]
