"""MTR's motion decoder, written device-agnostic and checkpoint-compatible with upstream MTR.

Dataflow of :meth:`MTRDecoder.forward` (N centre objects, A agents, P map polylines, Q intention
queries, F future steps, L decoder layers; all positions in the agent frame of each row's centre
object, metres):

1. input projections of the encoder tokens (valid tokens only, others zero);
2. dense future prediction for every valid agent, ``(N, A, F, 7)``, whose encoding is fused back into
   the agent tokens;
3. Q static intention queries per centre object from its type's intention points;
4. L decoder layers: agent cross-attention, map cross-attention over the polylines nearest to the
   region ahead and to the query's current trajectory, fusion, then a classification head (Q logits)
   and a regression head (Q x F x 7) per layer; the predicted endpoint anchors the next layer;
5. eval: softmax over the last layer's logits and goal NMS down to ``NUM_MOTION_MODES`` modes;
   train: the ground truth is stashed for :meth:`MTRDecoder.get_loss`.

The 7 channels per step are ``[mu_x, mu_y, log_sigma_x, log_sigma_y, rho, v_x, v_y]`` (raw, unclipped;
the losses clip). Module attribute names, ``nn.Sequential`` indices and parameter shapes equal
upstream's so ``model_state`` loads with ``strict=True`` both ways; the method names equal upstream's
so a subclass written against upstream's ``MTRDecoder`` works here too. Intention points are a
non-persistent buffer (moved by ``.to()``, absent from the ``state_dict`` like upstream).
"""

from __future__ import annotations

import copy
import numbers
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mtr_kinematic.data.intention_points import load_intention_points as _load_intention_table

from . import losses, motion_utils
from .kernels import UsesKernels, form, register_form, resolve_path
from .layers.decoder_layer import TransformerDecoderLayer
from .layers.masked_rows import masked_rows, put_rows, take_rows
from .layers.mlp import apply_to_valid, build_mlps
from .layers.position_encoding import gen_sineembed_for_position
from .ops.point_distance import nearest_set_to_waypoints

__all__ = ["MTRDecoder", "load_intention_points"]

#: Coordinates of invalid map polylines during map collection (pushes them out of every top-k).
_FAR_AWAY = 10000000.0
#: ``input_dict`` ground truth a training forward stashes in ``forward_ret_dict`` for :meth:`MTRDecoder.get_loss`.
_GT_KEYS = (
    "center_gt_trajs",
    "center_gt_trajs_mask",
    "center_gt_final_valid_idx",
    "obj_trajs_future_state",
    "obj_trajs_future_mask",
)


def sorted_union(indices: Tensor, num_points: int, kernels: str = "auto") -> Tensor:
    """``indices.sort(dim=-1).values`` with every repeat of a value (after its first copy) set to -1.

    Args:
        indices: ``(..., L)`` integers in ``[-1, num_points)`` (-1: none).
        num_points: ``P``.
        kernels: the requested kernel path (one of :data:`.kernels.KERNELS`).

    Returns:
        ``(..., L)`` of ``indices``' dtype: the sorted values, the repeats (and all -1s) as -1, as sorting and
        masking ``sorted[..., 1:] == sorted[..., :-1]`` give. ``reference`` / ``device`` kernels: exactly that
        sort; ``cpu`` (:mod:`.kernels.cpu.map_collection`): a histogram instead of the sort.
    """
    return form("sorted_union", resolve_path(kernels, indices))(indices, num_points)


@register_form("sorted_union", "reference")
def sort_and_mask_repeats(indices: Tensor, num_points: int) -> Tensor:
    """:func:`sorted_union` as upstream: the sort, then the repeats and the -1s masked."""
    ordered = indices.sort(dim=-1).values
    repeat = torch.zeros_like(ordered, dtype=torch.bool)
    repeat[..., 1:] = ordered[..., 1:] == ordered[..., :-1]
    return ordered.masked_fill_(repeat | (ordered < 0), -1)


def _loss_precision(t: Tensor) -> Tensor:
    """16-bit predictions (autocast) go to float32 for the losses: NLLs of 1e4..1e5 overflow float16."""
    return t.float() if t.dtype in (torch.float16, torch.bfloat16) else t


def _resolve_intention_file(value: Any) -> Path:
    """``INTENTION_POINTS_FILE`` -> path (absolute as is, relative against the repository root)."""
    from mtr_kinematic.config import resolve_path  # lazy: keeps the import graph one-directional

    return resolve_path(value)


def load_intention_points(path: Path, object_types: Sequence[str]) -> Tensor:
    """Load MTR's intention-point pickle as a ``(len(object_types), Q, 2)`` float32 tensor.

    The pickle is a dict ``{type name: array (Q, 2)}`` of 8 s goal points (agent frame, m), as
    upstream's ``cluster_64_center_dict.pkl``. Rows follow ``object_types``. The decoder's call form of
    :func:`mtr_kinematic.data.intention_points.load_intention_points` (any Q, the same for every type).

    Raises:
        FileNotFoundError / ValueError naming ``MOTION_DECODER.INTENTION_POINTS_FILE`` on a missing
        file, a missing type or inconsistent shapes.
    """
    table = _load_intention_table(
        path, num_points=None, object_types=object_types, key="MOTION_DECODER.INTENTION_POINTS_FILE"
    )
    return torch.stack([torch.as_tensor(table[t], dtype=torch.float32) for t in object_types], dim=0)


# ------------------------------------------------------------------------------------------------
# config validation
# ------------------------------------------------------------------------------------------------


def _fail(key: str, value: Any, allowed: str) -> None:
    raise ValueError(f"MOTION_DECODER.{key}={value!r} is invalid; allowed values: {allowed}")


def _require(config: Mapping, key: str) -> Any:
    if key not in config:
        raise KeyError(
            f"MOTION_DECODER.{key} is required but missing from the config (see docs/backbone.md for the keys)"
        )
    return config[key]


def _positive_int(config: Mapping, key: str, default: Any = None) -> int:
    value = config.get(key, default) if default is not None else _require(config, key)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        _fail(key, value, "a positive integer")
    return int(value)


class MTRDecoder(UsesKernels, nn.Module):
    """MTR motion decoder (``MODEL.MOTION_DECODER``, ``NAME: MTRDecoder``).

    Args:
        in_channels: width of the encoder tokens (the encoder's ``D_MODEL``).
        config: the ``MOTION_DECODER`` EasyDict. Keys (upstream's, with upstream's defaults):
            ``OBJECT_TYPE`` (list of type names), ``NUM_FUTURE_FRAMES`` (F), ``NUM_MOTION_MODES`` (K),
            ``USE_PLACE_HOLDER`` (False; True is not implemented upstream either), ``D_MODEL``,
            ``NUM_DECODER_LAYERS``, ``NUM_ATTN_HEAD``, ``DROPOUT_OF_ATTN`` (0.1), ``MAP_D_MODEL``
            (``D_MODEL``; equal widths work here, they crash upstream), ``INTENTION_POINTS_FILE``,
            ``CENTER_OFFSET_OF_MAP`` ([x, y] m), ``NUM_WAYPOINT_MAP_POLYLINES``,
            ``NUM_BASE_MAP_POLYLINES``, ``LOSS_WEIGHTS`` (``cls`` 1.0, ``reg`` 1.0, ``vel`` 0.2),
            ``NMS_DIST_THRESH`` (m; required when K differs from the number of intention points).

    Subclasses and mixins that read extra config keys declare them in a ``CONFIG_KEYS`` class attribute
    (extra loss-weight names in ``LOSS_WEIGHT_KEYS``); the sets along the MRO are united, any other key
    is rejected (so a ``KINEMATICS`` block under ``NAME: MTRDecoder`` is an error, not silently ignored).
    """

    CONFIG_KEYS: frozenset = frozenset(
        {
            "NAME",
            "OBJECT_TYPE",
            "NUM_FUTURE_FRAMES",
            "NUM_MOTION_MODES",
            "USE_PLACE_HOLDER",
            "D_MODEL",
            "NUM_DECODER_LAYERS",
            "NUM_ATTN_HEAD",
            "DROPOUT_OF_ATTN",
            "MAP_D_MODEL",
            "INTENTION_POINTS_FILE",
            "CENTER_OFFSET_OF_MAP",
            "NUM_WAYPOINT_MAP_POLYLINES",
            "NUM_BASE_MAP_POLYLINES",
            "LOSS_WEIGHTS",
            "NMS_DIST_THRESH",
        }
    )
    LOSS_WEIGHT_KEYS: frozenset = frozenset({"cls", "reg", "vel"})

    def __init__(self, in_channels: int, config: Any) -> None:
        super().__init__()
        self.model_cfg = config
        self.validate_config(config)
        self.object_type = list(config.OBJECT_TYPE)
        self.num_future_frames = int(config.NUM_FUTURE_FRAMES)
        self.num_motion_modes = int(config.NUM_MOTION_MODES)
        self.use_place_holder = bool(config.get("USE_PLACE_HOLDER", False))
        self.d_model = int(config.D_MODEL)
        self.num_decoder_layers = int(config.NUM_DECODER_LAYERS)
        nhead = int(config.NUM_ATTN_HEAD)
        dropout = float(config.get("DROPOUT_OF_ATTN", 0.1))
        map_d_model = int(config.get("MAP_D_MODEL", self.d_model))

        self.in_proj_center_obj = nn.Sequential(
            nn.Linear(in_channels, self.d_model), nn.ReLU(), nn.Linear(self.d_model, self.d_model)
        )
        self.in_proj_obj, self.obj_decoder_layers = self.build_transformer_decoder(
            in_channels=in_channels,
            d_model=self.d_model,
            nhead=nhead,
            dropout=dropout,
            num_decoder_layers=self.num_decoder_layers,
            use_local_attn=False,
        )
        self.in_proj_map, self.map_decoder_layers = self.build_transformer_decoder(
            in_channels=in_channels,
            d_model=map_d_model,
            nhead=nhead,
            dropout=dropout,
            num_decoder_layers=self.num_decoder_layers,
            use_local_attn=True,
        )
        if map_d_model != self.d_model:
            self.map_query_content_mlps = nn.ModuleList(
                [nn.Linear(self.d_model, map_d_model) for _ in range(self.num_decoder_layers)]
            )
            self.map_query_embed_mlps = nn.Linear(self.d_model, map_d_model)
        else:  # same width: the queries enter the map decoder unprojected (no parameters, as upstream)
            self.map_query_content_mlps = None
            self.map_query_embed_mlps = None

        self.build_dense_future_prediction_layers(hidden_dim=self.d_model, num_future_frames=self.num_future_frames)

        points, self.intention_query, self.intention_query_mlps = self.build_motion_query(
            self.d_model, use_place_holder=self.use_place_holder
        )
        self._intention_type_index = {t: i for i, t in enumerate(self.object_type)}
        self.register_buffer("intention_points_table", points, persistent=False)
        num_query = int(points.shape[1])
        if self.num_motion_modes > num_query:
            _fail(
                "NUM_MOTION_MODES",
                self.num_motion_modes,
                f"an integer <= {num_query}, the number of intention points per type",
            )
        if self.num_motion_modes != num_query:
            thresh = _require(config, "NMS_DIST_THRESH")
            if isinstance(thresh, bool) or not isinstance(thresh, numbers.Real) or thresh <= 0:
                _fail("NMS_DIST_THRESH", thresh, "a positive number (metres)")

        fusion = build_mlps(
            c_in=self.d_model * 2 + map_d_model, mlp_channels=[self.d_model, self.d_model], ret_before_act=True
        )
        self.query_feature_fusion_layers = nn.ModuleList(
            [copy.deepcopy(fusion) for _ in range(self.num_decoder_layers)]
        )

        self.motion_reg_heads, self.motion_cls_heads, self.motion_vel_heads = self.build_motion_head(
            in_channels=self.d_model, hidden_size=self.d_model, num_decoder_layers=self.num_decoder_layers
        )
        self.forward_ret_dict: Dict[str, Any] = {}

    # -------------------------------------------------------------------------------- config
    @classmethod
    def declared_keys(cls, attribute: str) -> set:
        """Union of the ``attribute`` sets (``CONFIG_KEYS`` / ``LOSS_WEIGHT_KEYS``) declared along the MRO.

        So a mixin or subclass declares only the keys it adds, e.g. ``CONFIG_KEYS = frozenset({"KINEMATICS"})``.
        """
        keys: set = set()
        for klass in cls.__mro__:
            keys |= set(vars(klass).get(attribute, ()))
        return keys

    @classmethod
    def validate_config(cls, config: Any) -> None:
        """Check the ``MOTION_DECODER`` section; errors name the key and the allowed values."""
        if not isinstance(config, Mapping):
            raise TypeError(f"MOTION_DECODER must be a mapping (EasyDict), got {type(config).__name__}")
        allowed = cls.declared_keys("CONFIG_KEYS")
        unknown = sorted(set(config) - allowed)
        if unknown:
            raise KeyError(
                f"MOTION_DECODER has unknown key(s) {unknown} for NAME={config.get('NAME', cls.__name__)!r}; allowed keys: "
                f"{sorted(allowed)} (a decoder subclass that reads more keys declares them in a CONFIG_KEYS class attribute)"
            )
        types = _require(config, "OBJECT_TYPE")
        if (
            isinstance(types, str)
            or not isinstance(types, Sequence)
            or not types
            or not all(isinstance(t, str) for t in types)
        ):
            _fail(
                "OBJECT_TYPE",
                types,
                "a non-empty list of type names, e.g. ['TYPE_VEHICLE', 'TYPE_PEDESTRIAN', 'TYPE_CYCLIST']",
            )
        if len(set(types)) != len(types):
            _fail("OBJECT_TYPE", types, "a list without repeated names")
        _positive_int(config, "NUM_FUTURE_FRAMES")
        _positive_int(config, "NUM_MOTION_MODES")
        place_holder = config.get("USE_PLACE_HOLDER", False)
        if place_holder not in (False, True) or place_holder:
            _fail(
                "USE_PLACE_HOLDER",
                place_holder,
                "False (learned place-holder queries are not implemented, as upstream)",
            )
        d_model = _positive_int(config, "D_MODEL")
        _positive_int(config, "NUM_DECODER_LAYERS")
        nhead = _positive_int(config, "NUM_ATTN_HEAD")
        map_d_model = _positive_int(config, "MAP_D_MODEL", default=d_model)
        for key, width in (("D_MODEL", d_model), ("MAP_D_MODEL", map_d_model)):
            if width % nhead != 0 or width % 2 != 0:
                _fail(key, width, f"an even multiple of NUM_ATTN_HEAD={nhead}")
        dropout = config.get("DROPOUT_OF_ATTN", 0.1)
        if isinstance(dropout, bool) or not isinstance(dropout, numbers.Real) or not 0.0 <= dropout < 1.0:
            _fail("DROPOUT_OF_ATTN", dropout, "a number in [0, 1)")
        _require(config, "INTENTION_POINTS_FILE")
        offset = _require(config, "CENTER_OFFSET_OF_MAP")
        if (
            isinstance(offset, str)
            or not isinstance(offset, Sequence)
            or len(offset) != 2
            or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in offset)
        ):
            _fail("CENTER_OFFSET_OF_MAP", offset, "[x, y] in metres, agent frame (upstream [30.0, 0])")
        _positive_int(config, "NUM_WAYPOINT_MAP_POLYLINES")
        _positive_int(config, "NUM_BASE_MAP_POLYLINES")
        weights = _require(config, "LOSS_WEIGHTS")
        if not isinstance(weights, Mapping):
            _fail("LOSS_WEIGHTS", weights, "a mapping like {cls: 1.0, reg: 1.0, vel: 0.5}")
        allowed_weights = cls.declared_keys("LOSS_WEIGHT_KEYS")
        bad = sorted(set(weights) - allowed_weights)
        if bad:
            raise KeyError(
                f"MOTION_DECODER.LOSS_WEIGHTS has unknown key(s) {bad}; allowed keys: {sorted(allowed_weights)}"
            )
        for name, w in weights.items():
            if isinstance(w, bool) or not isinstance(w, numbers.Real) or w < 0:
                _fail(f"LOSS_WEIGHTS.{name}", w, "a non-negative number")

    # -------------------------------------------------------------------------------- builders
    def build_dense_future_prediction_layers(self, hidden_dim: int, num_future_frames: int) -> None:
        """Dense future head of every agent and the MLPs fusing its prediction into the agent token."""
        self.obj_pos_encoding_layer = build_mlps(
            c_in=2, mlp_channels=[hidden_dim] * 3, ret_before_act=True, without_norm=True
        )
        self.dense_future_head = build_mlps(
            c_in=hidden_dim * 2, mlp_channels=[hidden_dim, hidden_dim, num_future_frames * 7], ret_before_act=True
        )
        self.future_traj_mlps = build_mlps(
            c_in=4 * num_future_frames, mlp_channels=[hidden_dim] * 3, ret_before_act=True, without_norm=True
        )
        self.traj_fusion_mlps = build_mlps(
            c_in=hidden_dim * 2, mlp_channels=[hidden_dim] * 3, ret_before_act=True, without_norm=True
        )

    def build_transformer_decoder(
        self,
        in_channels: int,
        d_model: int,
        nhead: int,
        dropout: float = 0.1,
        num_decoder_layers: int = 1,
        use_local_attn: bool = False,
    ) -> Tuple[nn.Sequential, nn.ModuleList]:
        """Input projection ``in_channels -> d_model`` and ``num_decoder_layers`` independent decoder layers."""
        in_proj = nn.Sequential(nn.Linear(in_channels, d_model), nn.ReLU(), nn.Linear(d_model, d_model))
        layer = TransformerDecoderLayer(
            d_model=d_model,
            nhead=nhead,
            dim_feedforward=d_model * 4,
            dropout=dropout,
            activation="relu",
            normalize_before=False,
            keep_query_pos=False,
            rm_self_attn_decoder=False,
            use_local_attn=use_local_attn,
        )
        return in_proj, nn.ModuleList([copy.deepcopy(layer) for _ in range(num_decoder_layers)])

    def build_motion_query(self, d_model: int, use_place_holder: bool = False) -> Tuple[Tensor, None, nn.Sequential]:
        """Load the intention points and build the query MLP.

        Returns:
            ``(points (num_types, Q, 2) float32, None, intention_query_mlps)``; the constructor stores
            the points as the non-persistent buffer ``intention_points_table``.
        """
        if use_place_holder:
            raise NotImplementedError("MOTION_DECODER.USE_PLACE_HOLDER=True is not implemented (nor upstream)")
        path = _resolve_intention_file(self.model_cfg.INTENTION_POINTS_FILE)
        points = load_intention_points(path, self.object_type)
        mlps = build_mlps(c_in=d_model, mlp_channels=[d_model, d_model], ret_before_act=True)
        return points, None, mlps

    def build_motion_head(
        self, in_channels: int, hidden_size: int, num_decoder_layers: int
    ) -> Tuple[nn.ModuleList, nn.ModuleList, None]:
        """Per-layer regression heads (``(R, in) -> (R, F * 7)``) and classification heads (``-> (R, 1)``)."""
        reg = build_mlps(
            c_in=in_channels, mlp_channels=[hidden_size, hidden_size, self.num_future_frames * 7], ret_before_act=True
        )
        cls = build_mlps(c_in=in_channels, mlp_channels=[hidden_size, hidden_size, 1], ret_before_act=True)
        reg_heads = nn.ModuleList([copy.deepcopy(reg) for _ in range(num_decoder_layers)])
        cls_heads = nn.ModuleList([copy.deepcopy(cls) for _ in range(num_decoder_layers)])
        return reg_heads, cls_heads, None

    # -------------------------------------------------------------------------------- intention points
    @property
    def intention_points(self) -> Dict[str, Tensor]:
        """``{type: (Q, 2)}`` views of the intention-point buffer (upstream's dict interface)."""
        return {t: self.intention_points_table[i] for t, i in self._intention_type_index.items()}

    def _type_rows(self, center_objects_type: Sequence[str]) -> Tensor:
        """``(N,)`` row of each centre object's type in ``intention_points_table``, on its device (one small host to
        device copy; the types are host strings, looked up once per distinct type)."""
        types, inverse = np.unique(np.asarray(center_objects_type).astype(str), return_inverse=True)
        unknown = [t for t in types if t not in self._intention_type_index]
        if unknown:
            raise KeyError(
                f"center object type {unknown[0]!r} has no intention points; MOTION_DECODER.OBJECT_TYPE "
                f"allows {self.object_type}"
            )
        rows = np.asarray([self._intention_type_index[t] for t in types], dtype=np.int64)[inverse.reshape(-1)]
        return torch.as_tensor(rows, dtype=torch.long, device=self.intention_points_table.device)

    # -------------------------------------------------------------------------------- forward parts
    def apply_dense_future_prediction(
        self, obj_feature: Tensor, obj_mask: Tensor, obj_pos: Tensor
    ) -> Tuple[Tensor, Tensor]:
        """Predict every valid agent's future and fuse its encoding into the agent token.

        Args:
            obj_feature: ``(N, A, D)`` projected agent tokens; obj_mask: ``(N, A)`` bool;
            obj_pos: ``(N, A, 3)`` last valid past position.

        Returns:
            ``(obj_feature (N, A, D) fused, zero where invalid; pred_dense_trajs (N, A, F, 7))`` with
            channels 0:2 absolute agent-frame positions (offset + the agent's own position).
        """
        num_center, num_obj, _ = obj_feature.shape
        rows = masked_rows(obj_mask)
        pos_xy = take_rows(obj_pos, rows, 2)[:, 0:2]
        feat = take_rows(obj_feature, rows, 2)
        encoded = torch.cat([self.obj_pos_encoding_layer(pos_xy), feat], dim=-1)
        dense = self.dense_future_head(encoded).view(-1, self.num_future_frames, 7)
        dense = torch.cat([dense[..., 0:2] + pos_xy[:, None, :], dense[..., 2:]], dim=-1)

        future_input = dense[..., [0, 1, 5, 6]].flatten(1)  # (valid, 4F): x, y, vx, vy per step
        fused = self.traj_fusion_mlps(torch.cat([feat, self.future_traj_mlps(future_input)], dim=-1))

        out_feature = put_rows(
            fused, rows, (num_center, num_obj), kernels=self.kernels
        )  # dtypes of the computed rows (autocast)
        out_dense = put_rows(dense, rows, (num_center, num_obj), kernels=self.kernels)
        self.forward_ret_dict["pred_dense_trajs"] = out_dense
        return out_feature, out_dense

    def get_motion_query(self, center_objects_type: Sequence[str]) -> Tuple[Tensor, Tensor]:
        """Static queries of each centre object's intention points.

        Returns:
            ``(intention_query (Q, N, D), intention_points (Q, N, 2))``.
        """
        points = self.intention_points_table[self._type_rows(center_objects_type)].transpose(0, 1)  # (Q, N, 2)
        num_query, num_center, _ = points.shape
        embed = gen_sineembed_for_position(points, hidden_dim=self.d_model)
        query = self.intention_query_mlps(embed.reshape(-1, self.d_model)).view(num_query, num_center, self.d_model)
        return query, points

    def apply_cross_attention(
        self,
        kv_feature: Tensor,
        kv_mask: Tensor,
        kv_pos: Tensor,
        query_content: Tensor,
        query_embed: Tensor,
        attention_layer: nn.Module,
        dynamic_query_center: Optional[Tensor] = None,
        layer_idx: int = 0,
        use_local_attn: bool = False,
        query_index_pair: Optional[Tensor] = None,
        query_content_pre_mlp: Optional[nn.Module] = None,
        query_embed_pre_mlp: Optional[nn.Module] = None,
    ) -> Tensor:
        """Cross-attention of the queries to agent or map tokens.

        Args:
            kv_feature: ``(N, K, C)`` tokens; kv_mask: ``(N, K)`` bool; kv_pos: ``(N, K, 3)``.
            query_content, query_embed: ``(Q, N, D)``; projected to C by the pre-MLPs when given.
            attention_layer: a :class:`TransformerDecoderLayer` of width C.
            dynamic_query_center: ``(Q, N, 2)`` anchor point per query.
            layer_idx: decoder layer (positions are added in layer 0).
            use_local_attn: attend through ``query_index_pair`` ``(N, Q, L)`` (indices into K, -1 none).

        Returns:
            ``(Q, N, C)`` attended query features.
        """
        if query_content_pre_mlp is not None:
            query_content = query_content_pre_mlp(query_content)
        if query_embed_pre_mlp is not None:
            query_embed = query_embed_pre_mlp(query_embed)
        num_query, num_center, width = query_content.shape
        query_sine = gen_sineembed_for_position(dynamic_query_center, hidden_dim=width)
        kv_pos_embed = gen_sineembed_for_position(kv_pos[..., 0:2], hidden_dim=width)  # (N, K, C)

        if not use_local_attn:
            return attention_layer(
                tgt=query_content,
                query_pos=query_embed,
                query_sine_embed=query_sine,
                memory=kv_feature.transpose(0, 1),
                memory_key_padding_mask=~kv_mask,
                pos=kv_pos_embed.transpose(0, 1),
                is_first=(layer_idx == 0),
            )

        num_kv = kv_feature.shape[1]
        device = kv_feature.device
        key_batch_cnt = torch.full((num_center,), num_kv, dtype=torch.int32, device=device)
        index_pair = query_index_pair.reshape(num_center * num_query, -1)
        index_pair_batch = torch.arange(num_center, dtype=torch.int32, device=device).repeat_interleave(num_query)
        attended = attention_layer(
            tgt=query_content,
            query_pos=query_embed,
            query_sine_embed=query_sine,
            memory=kv_feature.reshape(num_center * num_kv, -1),
            memory_valid_mask=kv_mask.reshape(-1),
            pos=kv_pos_embed.reshape(num_center * num_kv, -1),
            is_first=(layer_idx == 0),
            key_batch_cnt=key_batch_cnt,
            index_pair=index_pair,
            index_pair_batch=index_pair_batch,
        )
        return attended.view(num_center, num_query, width).transpose(0, 1)

    def apply_dynamic_map_collection(
        self,
        map_pos: Tensor,
        map_mask: Tensor,
        pred_waypoints: Tensor,
        base_region_offset: Sequence[float],
        num_query: int,
        num_waypoint_polylines: int = 128,
        num_base_polylines: int = 256,
        base_map_idxs: Optional[Tensor] = None,
    ) -> Tuple[Tensor, Tensor]:
        """Indices of the map polylines each query attends to.

        The "base" set is the ``num_base_polylines`` polylines nearest to ``base_region_offset``
        (computed once and passed back in later layers); the "dynamic" set is the
        ``num_waypoint_polylines`` polylines nearest to any waypoint of the query's trajectory. The
        union is sorted; repeats and invalid polylines become -1. Indices carry no gradient.

        Args:
            map_pos: ``(N, P, 3)``; map_mask: ``(N, P)`` bool; pred_waypoints: ``(N, Q, T, 2)``.

        Returns:
            ``(collected (N, Q, num_base + num_waypoint) int32, base_map_idxs (N, Q, num_base) int64)``.
        """
        with torch.no_grad():
            pos = map_pos[..., 0:2].masked_fill(~map_mask[..., None], _FAR_AWAY)  # (N, P, 2)
            num_center, num_poly, _ = pos.shape
            if base_map_idxs is None:
                anchor = torch.as_tensor(base_region_offset, dtype=pos.dtype, device=pos.device)
                base_dist = torch.linalg.vector_norm(pos - anchor, dim=-1)
                base_d, base_i = base_dist.topk(k=min(num_poly, num_base_polylines), dim=-1, largest=False)
                base_i = base_i.masked_fill(base_d > _FAR_AWAY, -1)
                base_map_idxs = F.pad(base_i, (0, num_base_polylines - base_i.shape[-1]), value=-1)
                base_map_idxs = base_map_idxs[:, None, :].expand(-1, num_query, -1).contiguous()

            k_dyn = min(num_poly, num_waypoint_polylines)
            # the k_dyn polylines nearest to any waypoint: exactly upstream's set (see ops.point_distance), in
            # no order (sorted below), invalid ones (pushed to _FAR_AWAY) as -1
            if k_dyn > 0:
                dyn_i = nearest_set_to_waypoints(
                    pred_waypoints[..., 0:2], pos, k_dyn, max_distance=_FAR_AWAY, kernels=self.kernels
                )
            else:  # no polylines at all
                dyn_i = pos.new_zeros(num_center, num_query, 0, dtype=torch.long)
            dynamic = F.pad(dyn_i, (0, num_waypoint_polylines - k_dyn), value=-1)

            collected = sorted_union(torch.cat([base_map_idxs, dynamic], dim=-1), num_poly, kernels=self.kernels)
        return collected.int(), base_map_idxs

    def _fuse_queries(
        self, layer_idx: int, center_feature: Tensor, obj_query_feature: Tensor, map_query_feature: Tensor
    ) -> Tensor:
        """``(Q, N, D)``, ``(Q, N, D)``, ``(Q, N, C_map)`` -> next query content ``(Q, N, D)``."""
        num_query, num_center, _ = center_feature.shape
        stacked = torch.cat([center_feature, obj_query_feature, map_query_feature], dim=-1).flatten(0, 1)
        return self.query_feature_fusion_layers[layer_idx](stacked).view(num_query, num_center, -1)

    def _predict_modes(self, layer_idx: int, query_content: Tensor) -> Tuple[Tensor, Tensor]:
        """Heads of decoder layer ``layer_idx``.

        Args:
            query_content: ``(Q, N, D)``.

        Returns:
            ``(pred_scores (N, Q) logits, pred_trajs (N, Q, F, 7))``; the heads see the rows centre-major
            (``N * Q``), and a separate velocity head (when built) supplies channels 5:7.
        """
        num_query, num_center, _ = query_content.shape
        rows = query_content.transpose(0, 1).reshape(num_center * num_query, -1)
        reg_channels = 7 if self.motion_vel_heads is None else 5
        pred_scores = self.motion_cls_heads[layer_idx](rows).view(num_center, num_query)
        pred_trajs = self.motion_reg_heads[layer_idx](rows).view(
            num_center, num_query, self.num_future_frames, reg_channels
        )
        if self.motion_vel_heads is not None:
            vel = self.motion_vel_heads[layer_idx](rows).view(num_center, num_query, self.num_future_frames, 2)
            pred_trajs = torch.cat([pred_trajs, vel], dim=-1)
        return pred_scores, pred_trajs

    def apply_transformer_decoder(
        self,
        center_objects_feature: Tensor,
        center_objects_type: Sequence[str],
        obj_feature: Tensor,
        obj_mask: Tensor,
        obj_pos: Tensor,
        map_feature: Tensor,
        map_mask: Tensor,
        map_pos: Tensor,
    ) -> List[List[Tensor]]:
        """Run the decoder layers.

        Every layer's queries are anchored at a point (layer 0: the intention points; later: the previous
        layer's predicted endpoints, ``(Q, N, 2)``) and collect the map polylines near the previous
        layer's waypoints (layer 0: near the intention points).

        Returns:
            ``pred_list``: one ``[pred_scores (N, Q) logits, pred_trajs (N, Q, F, 7)]`` per layer.
        """
        intention_query, intention_points = self.get_motion_query(center_objects_type)
        num_query = intention_query.shape[0]
        self.forward_ret_dict["intention_points"] = intention_points.transpose(0, 1)  # (N, Q, 2)
        center_feature = center_objects_feature[None].expand(num_query, -1, -1)  # (Q, N, D)
        map_collection = {
            "base_region_offset": self.model_cfg.CENTER_OFFSET_OF_MAP,
            "num_waypoint_polylines": self.model_cfg.NUM_WAYPOINT_MAP_POLYLINES,
            "num_base_polylines": self.model_cfg.NUM_BASE_MAP_POLYLINES,
            "num_query": num_query,
        }

        query_content = torch.zeros_like(intention_query)
        anchors = intention_points  # (Q, N, 2)
        waypoints = intention_points.transpose(0, 1)[:, :, None, :]  # (N, Q, T', 2)
        base_map_idxs = None  # (N, Q, num_base), fixed after the first layer
        pred_list: List[List[Tensor]] = []
        for layer_idx in range(self.num_decoder_layers):
            queries = {
                "query_content": query_content,
                "query_embed": intention_query,
                "dynamic_query_center": anchors,
                "layer_idx": layer_idx,
            }
            obj_query_feature = self.apply_cross_attention(
                kv_feature=obj_feature,
                kv_mask=obj_mask,
                kv_pos=obj_pos,
                attention_layer=self.obj_decoder_layers[layer_idx],
                **queries,
            )
            map_idxs, base_map_idxs = self.apply_dynamic_map_collection(
                map_pos=map_pos,
                map_mask=map_mask,
                pred_waypoints=waypoints,
                base_map_idxs=base_map_idxs,
                **map_collection,
            )
            map_query_feature = self.apply_cross_attention(
                kv_feature=map_feature,
                kv_mask=map_mask,
                kv_pos=map_pos,
                attention_layer=self.map_decoder_layers[layer_idx],
                use_local_attn=True,
                query_index_pair=map_idxs,
                query_content_pre_mlp=None
                if self.map_query_content_mlps is None
                else self.map_query_content_mlps[layer_idx],
                query_embed_pre_mlp=self.map_query_embed_mlps,
                **queries,
            )
            query_content = self._fuse_queries(layer_idx, center_feature, obj_query_feature, map_query_feature)
            pred_scores, pred_trajs = self._predict_modes(layer_idx, query_content)
            pred_list.append([pred_scores, pred_trajs])
            waypoints = pred_trajs[..., 0:2]
            anchors = pred_trajs[:, :, -1, 0:2].transpose(0, 1).contiguous()
        return pred_list

    # -------------------------------------------------------------------------------- losses
    def _loss_weight(self, name: str, default: float) -> float:
        return float(self.model_cfg.LOSS_WEIGHTS.get(name, default))

    def _gt(self, key: str, like: Tensor) -> Tensor:
        """A stashed ground-truth tensor on ``like``'s device (floats in ``like``'s dtype)."""
        value = self.forward_ret_dict[key]
        return value.to(device=like.device, dtype=like.dtype if value.is_floating_point() else None)

    def get_decoder_loss(self, tb_pre_tag: str = "") -> Tuple[Tensor, Dict[str, float], Dict[str, float]]:
        """Per-layer GMM NLL + velocity L1 + classification CE, averaged over layers.

        The positive query of a centre object is the intention point nearest to its last valid GT
        position (the same for every layer). ``layer_loss = mean_n(w_reg * nll_n + w_vel * vel_n) +
        w_cls * sum_n CE_n`` (CE summed over centre objects, as upstream; the tb value reports its mean).
        """
        log, disp_keys = motion_utils.ScalarLog(), []
        loss = self._decoder_loss(log, disp_keys, tb_pre_tag)
        tb_dict = log.floats()
        return loss, tb_dict, {k: tb_dict[k] for k in disp_keys}

    def _decoder_loss(self, log: "motion_utils.ScalarLog", disp_keys: List[str], tb_pre_tag: str) -> Tensor:
        """:meth:`get_decoder_loss`'s loss; its logged values go into ``log`` (read back by the caller in one host
        sync), the keys also shown in the progress bar into ``disp_keys``."""
        pred_list = [[_loss_precision(s), _loss_precision(t)] for s, t in self.forward_ret_dict["pred_list"]]
        like = pred_list[0][1]
        gt = self._gt("center_gt_trajs", like)
        gt_mask = self._gt("center_gt_trajs_mask", like)
        final_idx = self._gt("center_gt_final_valid_idx", like).long()
        if gt.shape[-1] != 4:
            raise ValueError(f"center_gt_trajs must be (N, F, 4) [x, y, vx, vy], got {tuple(gt.shape)}")
        intention_points = self.forward_ret_dict["intention_points"]  # (N, Q, 2)
        rows = torch.arange(gt.shape[0], device=like.device)
        goals = gt[rows, final_idx, 0:2]
        positive = torch.linalg.vector_norm(goals[:, None, :] - intention_points, dim=-1).argmin(dim=-1)

        w_cls, w_reg, w_vel = (
            self._loss_weight("cls", 1.0),
            self._loss_weight("reg", 1.0),
            self._loss_weight("vel", 0.2),
        )
        total = 0.0
        for layer_idx, (pred_scores, pred_trajs) in enumerate(pred_list):
            if pred_trajs.shape[-1] != 7:
                raise ValueError(f"pred_trajs of layer {layer_idx} must have 7 channels, got {tuple(pred_trajs.shape)}")
            nll, positive = losses.nll_loss_gmm_direct(
                pred_scores=pred_scores,
                pred_trajs=pred_trajs[..., 0:5],
                gt_trajs=gt[..., 0:2],
                gt_valid_mask=gt_mask,
                pre_nearest_mode_idxs=positive,
                timestamp_loss_weight=None,
                use_square_gmm=False,
            )
            vel = losses.masked_l1_velocity_loss(pred_trajs[rows, positive, :, 5:7], gt[..., 2:4], gt_mask)
            ce = F.cross_entropy(pred_scores, positive, reduction="none")
            layer_loss = (nll * w_reg + vel * w_vel + ce.sum() * w_cls).mean()
            total = total + layer_loss
            tag = f"{tb_pre_tag}loss_layer{layer_idx}"
            log.add(tag, layer_loss)
            log.add(f"{tag}_reg_gmm", nll.mean(), w_reg)
            log.add(f"{tag}_reg_vel", vel.mean(), w_vel)
            log.add(f"{tag}_cls", ce.mean(), w_cls)
            if layer_idx + 1 == len(pred_list):
                ade = motion_utils.ade_terms_of_each_category(
                    pred_trajs=pred_trajs[..., 0:2],
                    gt_trajs=gt[..., 0:2],
                    gt_trajs_mask=gt_mask,
                    object_types=self.forward_ret_dict["center_objects_type"],
                    valid_type_list=self.object_type,
                    post_tag=f"_layer_{layer_idx}",
                    pre_tag=tb_pre_tag,
                )
                log.add_ade(ade)
                disp_keys.extend(ade)
        return total / self.num_decoder_layers

    def get_dense_future_prediction_loss(
        self,
        tb_pre_tag: str = "",
        tb_dict: Optional[Dict[str, float]] = None,
        disp_dict: Optional[Dict[str, float]] = None,
    ) -> Tuple[Tensor, Dict[str, float], Dict[str, float]]:
        """One-mode GMM NLL + velocity L1 of every agent's dense prediction.

        Averaged over agents with at least one valid future step (per centre object, at least 1),
        then over centre objects; weight 1 (fixed, as upstream).
        """
        log = motion_utils.ScalarLog()
        loss = self._dense_future_prediction_loss(log, tb_pre_tag)
        tb_dict = {} if tb_dict is None else tb_dict
        disp_dict = {} if disp_dict is None else disp_dict
        tb_dict.update(log.floats())
        return loss, tb_dict, disp_dict

    def _dense_future_prediction_loss(self, log: "motion_utils.ScalarLog", tb_pre_tag: str) -> Tensor:
        """:meth:`get_dense_future_prediction_loss`'s loss, its logged value into ``log``."""
        pred = _loss_precision(self.forward_ret_dict["pred_dense_trajs"])  # (N, A, F, 7)
        future = self._gt("obj_trajs_future_state", pred)
        future_mask = self._gt("obj_trajs_future_mask", pred)
        if pred.shape[-1] != 7 or future.shape[-1] != 4:
            raise ValueError(
                f"dense loss expects pred (N, A, F, 7) and future state (N, A, F, 4); got {tuple(pred.shape)}, {tuple(future.shape)}"
            )
        num_center, num_obj, num_steps, _ = pred.shape
        vel = losses.masked_l1_velocity_loss(pred[..., 5:7], future[..., 2:4], future_mask)  # (N, A)
        flat = num_center * num_obj
        nll, _ = losses.nll_loss_gmm_direct(
            pred_scores=pred.new_zeros(flat, 1),
            pred_trajs=pred[..., 0:5].reshape(flat, 1, num_steps, 5),
            gt_trajs=future[..., 0:2].reshape(flat, num_steps, 2),
            gt_valid_mask=future_mask.reshape(flat, num_steps),
            pre_nearest_mode_idxs=torch.zeros(flat, dtype=torch.long, device=pred.device),
        )
        per_obj = vel + nll.view(num_center, num_obj)
        has_future = (future_mask.sum(dim=-1) > 0).to(pred.dtype)
        loss = ((per_obj * has_future).sum(dim=-1) / has_future.sum(dim=-1).clamp_min(1.0)).mean()
        log.add(f"{tb_pre_tag}loss_dense_prediction", loss)
        return loss

    def get_loss(self, tb_pre_tag: str = "") -> Tuple[Tensor, Dict[str, float], Dict[str, float]]:
        """Decoder loss + dense prediction loss, from what the last training ``forward`` stashed.

        The logged values of both are read back from the device in one host sync (a subclass that overrides
        :meth:`get_decoder_loss` or :meth:`get_dense_future_prediction_loss` has its override called instead).

        Returns:
            ``(scalar loss, tb_dict, disp_dict)`` with Python-float values (keys listed in docs/backbone.md).
        """
        if "center_gt_trajs" not in self.forward_ret_dict or "pred_list" not in self.forward_ret_dict:
            raise RuntimeError("MTRDecoder.get_loss() needs a forward() in training mode first (model.train())")
        cls = type(self)
        if (
            cls.get_decoder_loss is not MTRDecoder.get_decoder_loss
            or cls.get_dense_future_prediction_loss is not MTRDecoder.get_dense_future_prediction_loss
        ):
            loss_decoder, tb_dict, disp_dict = self.get_decoder_loss(tb_pre_tag=tb_pre_tag)
            loss_dense, tb_dict, disp_dict = self.get_dense_future_prediction_loss(
                tb_pre_tag=tb_pre_tag, tb_dict=tb_dict, disp_dict=disp_dict
            )
            total = loss_decoder + loss_dense
            tb_dict[f"{tb_pre_tag}loss"] = disp_dict[f"{tb_pre_tag}loss"] = total.item()
            return total, tb_dict, disp_dict
        log, disp_keys = motion_utils.ScalarLog(), []
        total = self._decoder_loss(log, disp_keys, tb_pre_tag) + self._dense_future_prediction_loss(log, tb_pre_tag)
        log.add(f"{tb_pre_tag}loss", total)
        tb_dict = log.floats()
        disp_dict = {k: tb_dict[k] for k in disp_keys}
        disp_dict[f"{tb_pre_tag}loss"] = tb_dict[f"{tb_pre_tag}loss"]
        return total, tb_dict, disp_dict

    # -------------------------------------------------------------------------------- inference
    def generate_final_prediction(
        self, pred_list: List[List[Tensor]], batch_dict: Dict[str, Any]
    ) -> Tuple[Tensor, Tensor]:
        """Last layer -> ``(pred_scores (N, K) softmax probabilities, pred_trajs (N, K, F, 7))``.

        With K < Q modes are chosen by :func:`motion_utils.batch_nms` (not renormalised, not sorted).
        """
        logits, pred_trajs = pred_list[-1]
        pred_scores = torch.softmax(logits, dim=-1)
        if self.num_motion_modes == pred_trajs.shape[1]:
            return pred_scores, pred_trajs
        trajs, scores, _ = motion_utils.batch_nms(
            pred_trajs=pred_trajs,
            pred_scores=pred_scores,
            dist_thresh=self.model_cfg.NMS_DIST_THRESH,
            num_ret_modes=self.num_motion_modes,
        )
        return scores, trajs

    def forward(self, batch_dict: Dict[str, Any]) -> Dict[str, Any]:
        """Decode.

        Reads ``obj_feature (N, A, C)``, ``obj_mask``, ``obj_pos``, ``map_feature (N, P, C)``,
        ``map_mask``, ``map_pos``, ``center_objects_feature (N, C)`` and ``input_dict`` from
        ``batch_dict``. In eval mode writes ``pred_scores (N, K)`` and ``pred_trajs (N, K, F, 7)``; in
        training mode stashes the ground truth (moved to the model's device) for :meth:`get_loss`; an eval
        forward drops it again, so :meth:`get_loss` after it raises instead of scoring stale ground truth.
        ``self.forward_ret_dict`` always holds ``pred_list``, ``pred_dense_trajs`` and ``intention_points``.
        """
        input_dict = batch_dict["input_dict"]
        obj_mask, obj_pos = batch_dict["obj_mask"], batch_dict["obj_pos"]
        map_mask, map_pos = batch_dict["map_mask"], batch_dict["map_pos"]
        center_objects_feature = self.in_proj_center_obj(batch_dict["center_objects_feature"])
        obj_feature = apply_to_valid(
            self.in_proj_obj, batch_dict["obj_feature"], obj_mask, kernels=self.kernels
        )  # (N, A, D)
        map_feature = apply_to_valid(
            self.in_proj_map, batch_dict["map_feature"], map_mask, kernels=self.kernels
        )  # (N, P, C_map)

        obj_feature, _ = self.apply_dense_future_prediction(obj_feature=obj_feature, obj_mask=obj_mask, obj_pos=obj_pos)
        pred_list = self.apply_transformer_decoder(
            center_objects_feature=center_objects_feature,
            center_objects_type=input_dict["center_objects_type"],
            obj_feature=obj_feature,
            obj_mask=obj_mask,
            obj_pos=obj_pos,
            map_feature=map_feature,
            map_mask=map_mask,
            map_pos=map_pos,
        )
        self.forward_ret_dict["pred_list"] = pred_list

        if not self.training:
            for key in _GT_KEYS + ("center_objects_type",):  # a later get_loss() must not pair them with these preds
                self.forward_ret_dict.pop(key, None)
            pred_scores, pred_trajs = self.generate_final_prediction(pred_list=pred_list, batch_dict=batch_dict)
            batch_dict["pred_scores"] = pred_scores
            batch_dict["pred_trajs"] = pred_trajs
        else:
            for key in _GT_KEYS:
                self.forward_ret_dict[key] = torch.as_tensor(input_dict[key], device=obj_feature.device)
            self.forward_ret_dict["center_objects_type"] = input_dict["center_objects_type"]
        return batch_dict
