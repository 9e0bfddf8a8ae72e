"""MTR's context encoder in pure PyTorch: polyline encoders + a transformer over agent and map tokens.

``MTREncoder(config)`` takes the ``MODEL.CONTEXT_ENCODER`` section of an MTR config (upstream's keys and
defaults) and has upstream's module tree, so encoder weights of an upstream checkpoint load with
``strict=True``. Differences from upstream, none of which changes the numbers of the local-attention
path that MTR's configs use:

* device-agnostic: inputs arriving on the CPU are moved to the parameters' device;
* kNN and local attention run on the pure-PyTorch ops of :mod:`mtr_kinematic.backbone.ops`;
* ``USE_LOCAL_ATTN: False`` works (upstream crashes): dense attention over all valid tokens of a
  sample, with the same xy sine embedding as the local path and zeros for invalid tokens;
* config values are validated with errors naming the key.
"""

from __future__ import annotations

from typing import Any, Mapping

import torch
import torch.nn as nn

from .kernels import UsesKernels, form, register_form, resolve_path
from .layers.encoder_layer import TransformerEncoderLayer
from .layers.masked_rows import masked_rows, put_rows, take_rows
from .layers.polyline_encoder import PointNetPolylineEncoder
from .layers.position_encoding import gen_sineembed_for_position
from .ops.knn import knn_dense

__all__ = ["MTREncoder", "ENCODER_CONFIG_KEYS", "validate_encoder_config"]

_SECTION = "MODEL.CONTEXT_ENCODER"
_POSITIVE_INT_KEYS = (
    "NUM_INPUT_ATTR_AGENT",
    "NUM_INPUT_ATTR_MAP",
    "NUM_CHANNEL_IN_MLP_AGENT",
    "NUM_CHANNEL_IN_MLP_MAP",
    "NUM_LAYER_IN_MLP_AGENT",
    "NUM_LAYER_IN_MLP_MAP",
    "NUM_LAYER_IN_PRE_MLP_MAP",
    "D_MODEL",
    "NUM_ATTN_LAYERS",
    "NUM_ATTN_HEAD",
)
#: Optional keys and their defaults (upstream's ``.get`` defaults; ``LOCAL_ATTN_KERNEL`` is ours).
_OPTIONAL_DEFAULTS: dict[str, Any] = {
    "USE_LOCAL_ATTN": False,
    "DROPOUT_OF_ATTN": 0.1,
    "NUM_OF_ATTN_NEIGHBORS": None,
    "LOCAL_ATTN_KERNEL": "gather",
}
#: Every key ``MTREncoder`` understands.
ENCODER_CONFIG_KEYS = ("NAME",) + _POSITIVE_INT_KEYS + tuple(_OPTIONAL_DEFAULTS)
_INPUT_KEYS = (
    "obj_trajs",
    "obj_trajs_mask",
    "map_polylines",
    "map_polylines_mask",
    "obj_trajs_last_pos",
    "map_polylines_center",
    "track_index_to_predict",
)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def validate_encoder_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """Check a ``CONTEXT_ENCODER`` section and return its values with defaults filled in.

    Raises:
        KeyError: a required key is missing or an unknown key is present (typos).
        ValueError / TypeError: a value is out of range or of the wrong type.
    """
    if not isinstance(config, Mapping):
        raise TypeError(f"{_SECTION} must be a mapping (EasyDict/dict), got {type(config).__name__}")
    unknown = sorted(set(config) - set(ENCODER_CONFIG_KEYS))
    if unknown:
        raise KeyError(f"{_SECTION}: unknown key(s) {unknown}; allowed keys are {list(ENCODER_CONFIG_KEYS)}")
    missing = [k for k in _POSITIVE_INT_KEYS if k not in config]
    if missing:
        raise KeyError(f"{_SECTION}: missing required key(s) {missing} (MTR's yaml sets e.g. D_MODEL: 256)")
    cfg = {k: config[k] for k in _POSITIVE_INT_KEYS}
    for k, default in _OPTIONAL_DEFAULTS.items():
        cfg[k] = config.get(k, default)
    for k in _POSITIVE_INT_KEYS:
        if not _is_int(cfg[k]) or cfg[k] <= 0:
            raise ValueError(f"{_SECTION}.{k} must be a positive integer, got {cfg[k]!r}")
    if not isinstance(cfg["USE_LOCAL_ATTN"], bool):
        raise TypeError(f"{_SECTION}.USE_LOCAL_ATTN must be true or false, got {cfg['USE_LOCAL_ATTN']!r}")
    p = cfg["DROPOUT_OF_ATTN"]
    if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= float(p) < 1.0:
        raise ValueError(f"{_SECTION}.DROPOUT_OF_ATTN must be a number in [0, 1), got {p!r}")
    if cfg["D_MODEL"] % cfg["NUM_ATTN_HEAD"] != 0:
        raise ValueError(
            f"{_SECTION}: D_MODEL={cfg['D_MODEL']} must be a multiple of NUM_ATTN_HEAD={cfg['NUM_ATTN_HEAD']}"
        )
    if cfg["NUM_LAYER_IN_MLP_AGENT"] < 2:
        raise ValueError(
            f"{_SECTION}.NUM_LAYER_IN_MLP_AGENT must be >= 2 (one layer before and at least one "
            f"after the pooling), got {cfg['NUM_LAYER_IN_MLP_AGENT']}"
        )
    if cfg["NUM_LAYER_IN_PRE_MLP_MAP"] >= cfg["NUM_LAYER_IN_MLP_MAP"]:
        raise ValueError(
            f"{_SECTION}: NUM_LAYER_IN_PRE_MLP_MAP={cfg['NUM_LAYER_IN_PRE_MLP_MAP']} must be smaller "
            f"than NUM_LAYER_IN_MLP_MAP={cfg['NUM_LAYER_IN_MLP_MAP']}"
        )
    if cfg["USE_LOCAL_ATTN"]:
        k = cfg["NUM_OF_ATTN_NEIGHBORS"]
        if k is None:
            raise KeyError(f"{_SECTION}.NUM_OF_ATTN_NEIGHBORS is required when USE_LOCAL_ATTN is true (MTR uses 16)")
        if not _is_int(k) or k <= 0:
            raise ValueError(f"{_SECTION}.NUM_OF_ATTN_NEIGHBORS must be a positive integer, got {k!r}")
    if cfg["LOCAL_ATTN_KERNEL"] not in ("auto", "gather", "dense"):
        raise ValueError(
            f"{_SECTION}.LOCAL_ATTN_KERNEL must be 'auto', 'gather' or 'dense', got {cfg['LOCAL_ATTN_KERNEL']!r}"
        )
    return cfg


EMPTY_ROWS = (
    "have no valid agent or map token (obj_trajs_mask and map_polylines_mask are all False); every "
    "centre-object row needs one"
)


def check_rows_have_tokens(token_mask: torch.Tensor, kernels: str = "auto") -> None:
    """Every row of ``token_mask (N, T)`` has a valid token: a ``ValueError`` naming the rows (``reference``, ``cpu``)
    or an asynchronous device assert (``device``: no host sync; on a GPU a failure surfaces as a device-side
    assert). ``kernels``: the requested kernel path (one of :data:`.kernels.KERNELS`)."""
    form("check_rows_have_tokens", resolve_path(kernels, token_mask))(token_mask)


@register_form("check_rows_have_tokens", "reference")
def rows_have_tokens_or_raise(token_mask: torch.Tensor) -> None:
    """``ValueError`` naming the first rows of ``token_mask (N, T)`` without a valid token (a host sync)."""
    empty = (~token_mask.any(dim=1)).nonzero().flatten()
    if empty.numel():
        raise ValueError(f"MTREncoder: centre-object rows {empty.tolist()[:10]} {EMPTY_ROWS}")


class MTREncoder(UsesKernels, nn.Module):
    """Context encoder: agent/map polyline encoders and ``NUM_ATTN_LAYERS`` transformer encoder layers.

    Args:
        config: the ``CONTEXT_ENCODER`` section (EasyDict or dict) with upstream's keys; see
            :data:`ENCODER_CONFIG_KEYS` and ``docs/backbone_ops.md``.

    Attributes:
        num_out_channels: ``D_MODEL``, the width of every output token.
    """

    def __init__(self, config: Mapping[str, Any]) -> None:
        super().__init__()
        cfg = validate_encoder_config(config)
        self.model_cfg = config
        self._cfg = cfg
        d_model = cfg["D_MODEL"]
        self.agent_polyline_encoder = PointNetPolylineEncoder(
            in_channels=cfg["NUM_INPUT_ATTR_AGENT"] + 1,  # + the validity channel appended in forward
            hidden_dim=cfg["NUM_CHANNEL_IN_MLP_AGENT"],
            num_layers=cfg["NUM_LAYER_IN_MLP_AGENT"],
            num_pre_layers=1,
            out_channels=d_model,
        )
        self.map_polyline_encoder = PointNetPolylineEncoder(
            in_channels=cfg["NUM_INPUT_ATTR_MAP"],
            hidden_dim=cfg["NUM_CHANNEL_IN_MLP_MAP"],
            num_layers=cfg["NUM_LAYER_IN_MLP_MAP"],
            num_pre_layers=cfg["NUM_LAYER_IN_PRE_MLP_MAP"],
            out_channels=d_model,
        )
        self.use_local_attn = cfg["USE_LOCAL_ATTN"]
        self.self_attn_layers = nn.ModuleList(
            TransformerEncoderLayer(
                d_model=d_model,
                nhead=cfg["NUM_ATTN_HEAD"],
                dim_feedforward=4 * d_model,
                dropout=float(cfg["DROPOUT_OF_ATTN"]),
                normalize_before=False,
                use_local_attn=self.use_local_attn,
            )
            for _ in range(cfg["NUM_ATTN_LAYERS"])
        )
        if self.use_local_attn:
            for layer in self.self_attn_layers:
                layer.self_attn.kernel = cfg["LOCAL_ATTN_KERNEL"]
        self.num_out_channels = d_model

    # ------------------------------------------------------------------ token transformer
    def apply_local_attn(
        self, x: torch.Tensor, x_mask: torch.Tensor, x_pos: torch.Tensor, num_of_neighbors: int
    ) -> torch.Tensor:
        """Local self-attention of every valid token over its ``num_of_neighbors`` nearest valid tokens.

        Args:
            x: ``(B, N, d)`` token features.
            x_mask: ``(B, N)`` bool, valid tokens (every row needs one).
            x_pos: ``(B, N, 3)`` token positions (agent frame, metres); kNN uses xyz, the sine
                embedding uses xy.
            num_of_neighbors: k of the kNN.

        Returns:
            ``(B, N, d)``; zeros at invalid tokens.
        """
        batch_size, num_tokens, d_model = x.shape
        rows = masked_rows(x_mask)  # (T,) flat rows of the valid tokens, row-major order of (sample, token)
        neighbours = take_rows(
            knn_dense(x_pos, x_mask, num_of_neighbors, kernels=self.kernels), rows, 2
        )  # (T, k), local to the sample
        tokens = take_rows(x, rows, 2)  # (T, d)
        token_batch = torch.div(rows, num_tokens, rounding_mode="floor")
        counts = x_mask.sum(dim=1).int()
        pos_embedding = gen_sineembed_for_position(take_rows(x_pos, rows, 2)[:, 0:2], hidden_dim=d_model)
        for layer in self.self_attn_layers:
            tokens = layer(
                src=tokens,
                pos=pos_embedding,
                index_pair=neighbours,
                query_batch_cnt=counts,
                key_batch_cnt=counts,
                index_pair_batch=token_batch,
            )
        return put_rows(
            tokens, rows, (batch_size, num_tokens), kernels=self.kernels
        )  # tokens' dtype (bf16/fp16 under autocast)

    def apply_global_attn(self, x: torch.Tensor, x_mask: torch.Tensor, x_pos: torch.Tensor) -> torch.Tensor:
        """Dense self-attention over the valid tokens of each sample (``USE_LOCAL_ATTN: False``).

        Shapes as :meth:`apply_local_attn`; invalid tokens are excluded as keys and zeroed at the output.
        """
        d_model = x.shape[-1]
        pos_embedding = gen_sineembed_for_position(x_pos[..., 0:2], hidden_dim=d_model).transpose(0, 1)
        tokens = x.transpose(0, 1)  # (N, B, d)
        for layer in self.self_attn_layers:
            tokens = layer(src=tokens, src_key_padding_mask=~x_mask, pos=pos_embedding)
        return tokens.transpose(0, 1).masked_fill(~x_mask[:, :, None], 0.0)

    # ------------------------------------------------------------------ inputs
    def _device_and_dtype(self) -> tuple[torch.device, torch.dtype]:
        w = self.agent_polyline_encoder.pre_mlps[0].weight
        return w.device, w.dtype

    def _read_inputs(self, input_dict: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        missing = [k for k in _INPUT_KEYS if k not in input_dict]
        if missing:
            raise KeyError(f"MTREncoder: batch_dict['input_dict'] lacks {missing}; it needs {list(_INPUT_KEYS)}")
        device, dtype = self._device_and_dtype()
        t = {}
        for k in _INPUT_KEYS:
            v = input_dict[k]
            if not isinstance(v, torch.Tensor):
                raise TypeError(f"MTREncoder: input_dict['{k}'] must be a torch.Tensor, got {type(v).__name__}")
            if v.is_floating_point():
                v = v.to(device=device, dtype=dtype)
            else:
                v = v.to(device=device)
            t[k] = v
        cfg = self._cfg
        self._check(t, "obj_trajs", 4, last=cfg["NUM_INPUT_ATTR_AGENT"], what="NUM_INPUT_ATTR_AGENT")
        n, a, steps = t["obj_trajs"].shape[:3]
        self._check(t, "map_polylines", 4, last=cfg["NUM_INPUT_ATTR_MAP"], what="NUM_INPUT_ATTR_MAP")
        p, pts = t["map_polylines"].shape[1:3]
        expected = {
            "obj_trajs_mask": (n, a, steps),
            "map_polylines_mask": (n, p, pts),
            "obj_trajs_last_pos": (n, a, 3),
            "map_polylines_center": (n, p, 3),
            "track_index_to_predict": (n,),
        }
        for k, shape in expected.items():
            if tuple(t[k].shape) != shape:
                raise ValueError(f"MTREncoder: input_dict['{k}'] must have shape {shape}, got {tuple(t[k].shape)}")
        for k in ("obj_trajs_mask", "map_polylines_mask"):
            if t[k].dtype != torch.bool:
                raise TypeError(f"MTREncoder: input_dict['{k}'] must be torch.bool, got {t[k].dtype}")
        if t["track_index_to_predict"].is_floating_point():
            raise TypeError("MTREncoder: input_dict['track_index_to_predict'] must be an integer tensor")
        return t

    @staticmethod
    def _check(t, key, ndim, last, what):
        v = t[key]
        if v.dim() != ndim or v.shape[-1] != last:
            raise ValueError(
                f"MTREncoder: input_dict['{key}'] must be {ndim}-D with last dim {last} "
                f"(CONTEXT_ENCODER.{what}), got shape {tuple(v.shape)}"
            )

    # ------------------------------------------------------------------ forward
    def forward(self, batch_dict: dict) -> dict:
        """Encode a batch.

        Args:
            batch_dict: with ``input_dict`` holding (N centre objects, A agents, T past steps, P polylines,
                S points): ``obj_trajs (N, A, T, NUM_INPUT_ATTR_AGENT)``, ``obj_trajs_mask (N, A, T) bool``,
                ``map_polylines (N, P, S, NUM_INPUT_ATTR_MAP)``, ``map_polylines_mask (N, P, S) bool``,
                ``obj_trajs_last_pos (N, A, 3)``, ``map_polylines_center (N, P, 3)``,
                ``track_index_to_predict (N,) int``; all in the agent frame of each row's centre object,
                metres; any device.

        Returns:
            ``batch_dict`` with, on the model's device: ``obj_feature (N, A, D)`` (0 for invalid agents),
            ``obj_mask (N, A) bool``, ``obj_pos (N, A, 3)``, ``map_feature (N, P, D)``,
            ``map_mask (N, P) bool``, ``map_pos (N, P, 3)``, ``center_objects_feature (N, D)``.
        """
        t = self._read_inputs(batch_dict["input_dict"])
        obj_trajs, obj_mask_t = t["obj_trajs"], t["obj_trajs_mask"]
        num_center, num_objects = obj_trajs.shape[:2]
        agent_in = torch.cat([obj_trajs, obj_mask_t[..., None].to(obj_trajs.dtype)], dim=-1)
        obj_feat = self.agent_polyline_encoder(agent_in, obj_mask_t)  # (N, A, D)
        map_feat = self.map_polyline_encoder(t["map_polylines"], t["map_polylines_mask"])  # (N, P, D)

        obj_valid = obj_mask_t.any(dim=-1)
        map_valid = t["map_polylines_mask"].any(dim=-1)
        token_feat = torch.cat([obj_feat, map_feat], dim=1)
        token_mask = torch.cat([obj_valid, map_valid], dim=1)
        token_pos = torch.cat([t["obj_trajs_last_pos"], t["map_polylines_center"]], dim=1)
        check_rows_have_tokens(token_mask, kernels=self.kernels)
        if self.use_local_attn:
            token_feat = self.apply_local_attn(
                token_feat, token_mask, token_pos, num_of_neighbors=self._cfg["NUM_OF_ATTN_NEIGHBORS"]
            )
        else:
            token_feat = self.apply_global_attn(token_feat, token_mask, token_pos)

        obj_feat = token_feat[:, :num_objects]
        map_feat = token_feat[:, num_objects:]
        rows = torch.arange(num_center, device=obj_feat.device)
        batch_dict["center_objects_feature"] = obj_feat[rows, t["track_index_to_predict"].long()]
        batch_dict["obj_feature"] = obj_feat
        batch_dict["map_feature"] = map_feat
        batch_dict["obj_mask"] = obj_valid
        batch_dict["map_mask"] = map_valid
        batch_dict["obj_pos"] = t["obj_trajs_last_pos"]
        batch_dict["map_pos"] = t["map_polylines_center"]
        return batch_dict
