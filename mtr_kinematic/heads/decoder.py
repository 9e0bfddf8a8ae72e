"""``KinematicMTRDecoder``: MTR's motion decoder with kinematic reg heads.

:class:`KinematicDecoderMixin` changes exactly three things of whichever ``MTRDecoder`` it is mixed
into (the portable one, upstream's, or a fork's that keeps upstream's method names):

- ``build_motion_head``: the base's own builder runs with whatever arguments the base passes it; then each
  reg head MLP is rebuilt to output F * P raw kinematic channels and ends in a parameterless
  :class:`~mtr_kinematic.heads.adapter.KinematicAdapter` that turns them into the 7 channels; the cls heads
  are untouched.
- ``build_dense_future_prediction_layers`` (only with ``KINEMATICS.DENSE_HEAD: True``): the base's own
  builder (its arguments passed through), then the same for the dense future head, rolled out from each
  object's own last valid state.
- ``forward``: reads the initial states (and, with ``KINEMATICS.PER_TYPE``, the centre objects' types)
  from ``input_dict`` and hands them to the adapters, then runs
  the base decoder unchanged, so the decoder loop, the next layer's dynamic query centre (the
  kinematic 8 s endpoint), map collection, losses and NMS stay the base class's.
"""

from __future__ import annotations

import copy
import types
from functools import cached_property
from typing import TYPE_CHECKING, Any, Dict, Iterator, List, Mapping, MutableMapping, Optional, Tuple, Union

from torch import nn

from mtr_kinematic.heads.adapter import KinematicAdapter
from mtr_kinematic.heads.config import CONFIG_PATH, KinematicsConfig, parse_kinematics_config
from mtr_kinematic.heads.initial_state import center_initial_state, center_type_rows, dense_initial_state

#: the key path of ``KINEMATICS`` when the decoder's config section is not known (a fork's decoder)
UNKNOWN_SECTION = "<your decoder config>.KINEMATICS"


def _kinematic_mlp(mlp: nn.Module, adapter: KinematicAdapter, what: str) -> nn.Sequential:
    """Return ``mlp`` (an ``nn.Sequential`` whose last layer is a Linear to F * 7) rebuilt to output F * P, with the
    adapter appended; ``what`` names the head in the errors."""
    if not isinstance(mlp, nn.Sequential) or not len(mlp):
        raise TypeError(
            f"{what} must be an nn.Sequential ending in nn.Linear(..., F * 7) (MTR's layout), got "
            f"{type(mlp).__name__}: the kinematic decoder replaces that last Linear"
        )
    layers = list(mlp)
    last = layers[-1]
    if not isinstance(last, nn.Linear):
        raise TypeError(f"{what} must end in nn.Linear(..., F * 7) (MTR's layout), got {type(last).__name__}")
    if last.out_features != adapter.num_future_frames * 7:
        raise TypeError(
            f"{what} ends in nn.Linear(..., {last.out_features}); MTR's layout is F * 7 = "
            f"{adapter.num_future_frames} * 7 outputs per row (F = the decoder's num_future_frames)"
        )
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

    #: where the decoder's ``KINEMATICS`` block sits in the user's config (errors name it; set by
    #: :func:`make_kinematic_decoder`)
    KINEMATICS_PATH: str = CONFIG_PATH

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)  # the base decoder's, with its own signature
        self._check_heads_were_built()

    @cached_property
    def kinematics(self) -> KinematicsConfig:
        """The validated ``KINEMATICS`` block of the decoder's config (parsed on first use, at build time)."""
        where = self.KINEMATICS_PATH
        for attribute in ("model_cfg", "num_future_frames"):
            if not hasattr(self, attribute):
                raise TypeError(
                    f"{type(self).__name__}: the kinematic heads read self.{attribute}, which the decoder's __init__ "
                    f"has not set when it builds its heads; set self.model_cfg (the decoder's config, holding "
                    f"{where}) and self.num_future_frames before calling build_motion_head"
                )
        return parse_kinematics_config(self.model_cfg.get("KINEMATICS"), where=where)

    def build_motion_head(self, *args: Any, **kwargs: Any) -> Any:
        """The base's heads (its builder, with the base's arguments), each reg head rebuilt to F * P raw outputs with
        the adapter appended. The result keeps the base's layout: ``(reg_heads, cls_heads, vel_heads)``, or any tuple
        or list whose first entry is the reg heads."""
        kinematics = self.kinematics  # first: a missing model_cfg / num_future_frames is named, not hit below
        built = super().build_motion_head(*args, **kwargs)  # type: ignore[misc]  # the base decoder's
        name = f"{type(self).__name__}.build_motion_head"
        if not isinstance(built, (tuple, list)) or not built or not isinstance(built[0], nn.ModuleList):
            raise TypeError(
                f"{name}: the base's builder returned {type(built).__name__}; the kinematic decoder needs MTR's "
                "layout, a tuple whose first entry is the reg heads (an nn.ModuleList, one head per decoder layer)"
            )
        if len(built) > 2 and built[2] is not None:
            raise NotImplementedError(
                f"{name}: separate velocity heads (the third entry) are not supported by the kinematic decoder"
            )
        adapter = KinematicAdapter(kinematics, self.num_future_frames)
        head = _kinematic_mlp(built[0][0], adapter, f"{name}'s reg head")
        reg_heads = nn.ModuleList([copy.deepcopy(head) for _ in range(len(built[0]))])
        return type(built)([reg_heads, *built[1:]]) if isinstance(built, list) else (reg_heads, *built[1:])

    def build_dense_future_prediction_layers(self, *args: Any, **kwargs: Any) -> Any:
        """The base's dense head (its builder, with the base's arguments); with ``DENSE_HEAD`` its MLP
        (``self.dense_future_head``) rebuilt to raw kinematic outputs with the adapter appended."""
        kinematics = self.kinematics
        out = super().build_dense_future_prediction_layers(*args, **kwargs)  # type: ignore[misc]  # the base's
        if kinematics.dense_head:
            name = f"{type(self).__name__}.dense_future_head"
            if not isinstance(getattr(self, "dense_future_head", None), nn.Module):
                raise TypeError(
                    f"{self.KINEMATICS_PATH}.DENSE_HEAD: true, but build_dense_future_prediction_layers did not set "
                    "self.dense_future_head (MTR's attribute); set DENSE_HEAD: false for this decoder"
                )
            adapter = KinematicAdapter(self.kinematics, self.num_future_frames)
            self.dense_future_head = _kinematic_mlp(self.dense_future_head, adapter, name)
        return out

    def _check_heads_were_built(self) -> None:
        """After the base's ``__init__``: the reg heads (and the dense head with ``DENSE_HEAD``) end in adapters,
        i.e. the base built them through the two builders; else one error naming the missing piece and the fix."""
        heads = getattr(self, "motion_reg_heads", None)
        name = type(self).__name__
        if not isinstance(heads, nn.ModuleList):
            raise TypeError(
                f"{name}: after __init__ there is no self.motion_reg_heads (an nn.ModuleList): the kinematic decoder "
                "needs MTR's attribute; assign the reg heads returned by self.build_motion_head(...) to it"
            )
        if not all(isinstance(h, nn.Sequential) and isinstance(h[-1], KinematicAdapter) for h in heads):
            raise TypeError(
                f"{name}: self.motion_reg_heads were not built by self.build_motion_head(...) (their last module is "
                "not the KinematicAdapter): build the reg heads through that method in __init__"
            )
        if self.kinematics.dense_head:
            dense = getattr(self, "dense_future_head", None)
            if not (isinstance(dense, nn.Sequential) and isinstance(dense[-1], KinematicAdapter)):
                raise TypeError(
                    f"{name}: {self.KINEMATICS_PATH}.DENSE_HEAD: true, but self.dense_future_head was not built by "
                    "self.build_dense_future_prediction_layers(...); build it there, or set DENSE_HEAD: false"
                )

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
            types = center_type_rows(input_dict, feature.device, where=self.KINEMATICS_PATH)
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
_MADE: Dict[Tuple[type, str, str], type] = {}


def _default_kinematics_path(base: type) -> str:
    """``MODEL.MOTION_DECODER.KINEMATICS`` for MTR's own decoders (upstream's and the portable one), else
    :data:`UNKNOWN_SECTION` (a fork's decoder config may sit under another key)."""
    module = base.__module__ or ""
    ours = module == "mtr" or module.startswith("mtr.") or module.startswith("mtr_kinematic.")
    return CONFIG_PATH if ours else UNKNOWN_SECTION


def make_kinematic_decoder(base: type, name: str = "KinematicMTRDecoder", config_path: Optional[str] = None) -> type:
    """A subclass of ``base`` (any decoder class that keeps MTR's method names) with kinematic reg heads.

    The documented way to put the heads into a fork's decoder, whether or not it is built through
    upstream's registry. ``base`` must provide what upstream's ``MTRDecoder`` does, with any signatures
    (the mixin passes every argument through to the base's own methods):

    - ``__init__`` sets ``self.model_cfg`` (a mapping holding the ``KINEMATICS`` block) and
      ``self.num_future_frames`` (F) before it calls ``build_motion_head``, and assigns the reg heads that
      method returns to ``self.motion_reg_heads``;
    - ``build_motion_head(...)`` returns a tuple whose first entry is the reg heads (an ``nn.ModuleList`` of
      ``nn.Sequential`` ending in ``nn.Linear(..., F * 7)``, whose output the decoder reads as (N * Q, F * 7) rows,
      centre-major) and, if it has a third, ``vel_heads`` None;
    - ``build_dense_future_prediction_layers(...)`` sets ``self.dense_future_head`` (only used with
      ``KINEMATICS.DENSE_HEAD: True``);
    - ``forward(batch_dict)`` with ``batch_dict['input_dict']`` holding the agent features
      (``obj_trajs`` unless ``KINEMATICS.INITIAL_STATE`` says otherwise) and ``track_index_to_predict``.

    The methods are checked here; the heads and their layout when the decoder is built (one ``TypeError`` naming
    the missing piece and the fix). A fork with another agent-feature layout configures the channels (or a
    function) under ``KINEMATICS.INITIAL_STATE`` (:mod:`mtr_kinematic.heads.config`).

    Args:
        base: the decoder class.
        name: the new class's name.
        config_path: the ``KINEMATICS`` block's key path in the user's config, as errors name it (e.g.
            ``"MODEL.DECODER.KINEMATICS"``); default ``MODEL.MOTION_DECODER.KINEMATICS`` for MTR's own decoders
            and :data:`UNKNOWN_SECTION` for any other.

    Calling this twice with the same arguments returns the same class; a class that already is kinematic is
    returned as is.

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
            f"decoder with MTR's method names {list(REQUIRED_METHODS)} (build its heads in those two builders)"
        )
    path = config_path or _default_kinematics_path(base)
    key = (base, name, path)
    if key not in _MADE:
        _MADE[key] = type(
            name,
            (KinematicDecoderMixin, base),
            {
                "__doc__": f"{base.__module__}.{base.__qualname__} with kinematic reg heads (see mtr_kinematic.heads).",
                "__module__": __name__,
                "__qualname__": name,
                "KINEMATICS_PATH": path,
            },
        )
    return _MADE[key]


Registry = Union[MutableMapping[str, type], types.ModuleType]


def register_kinematic_decoders(registry: Registry, *names: str, config_path: Optional[str] = None) -> List[type]:
    """Put ``Kinematic<Name>`` (:func:`make_kinematic_decoder` of ``registry[name]``) into a fork's own registry for
    each of ``names``, so that the fork's yaml can say ``NAME: Kinematic<Name>``.

    Args:
        registry: the fork's decoder registry: a dict (``{"MTRDecoder": MTRDecoder}``, e.g. upstream's
            ``mtr.models.motion_decoder.__all__``) or the module that holds it as ``__all__`` (the class is also
            set as a module attribute there).
        names: the registered decoders to make kinematic (at least one).
        config_path: as in :func:`make_kinematic_decoder` (the fork's key path of ``KINEMATICS``).

    Returns:
        The classes, in the order of ``names``.

    Raises:
        KeyError: a name is not in the registry (the registered names listed).
        ValueError: ``Kinematic<Name>`` is already registered as another class (a duplicate).
        TypeError: no names, or a registry that is neither a dict nor a module with a dict ``__all__``.
    """
    table = registry.__dict__.get("__all__") if isinstance(registry, types.ModuleType) else registry
    if not isinstance(table, MutableMapping):
        raise TypeError(
            f"register_kinematic_decoders: the registry must be a dict of decoder classes or a module whose __all__ "
            f"is one (as upstream MTR's mtr.models.motion_decoder), got {type(table).__name__}"
        )
    if not names:
        raise TypeError("register_kinematic_decoders: name the decoders to make kinematic, e.g. 'MTRDecoder'")
    made = []
    for name in names:
        if name not in table:
            raise KeyError(f"register_kinematic_decoders: {name!r} is not registered; registered: {sorted(table)}")
        cls = make_kinematic_decoder(table[name], f"Kinematic{name}", config_path=config_path)
        taken = table.get(f"Kinematic{name}")
        if taken is not None and taken is not cls:
            raise ValueError(
                f"register_kinematic_decoders: 'Kinematic{name}' is already registered as "
                f"{taken.__module__}.{taken.__qualname__}; refusing to replace it"
            )
        table[f"Kinematic{name}"] = cls
        if isinstance(registry, types.ModuleType):
            setattr(registry, f"Kinematic{name}", cls)
        made.append(cls)
    return made
