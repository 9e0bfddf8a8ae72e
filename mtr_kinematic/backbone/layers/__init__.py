"""Building blocks of the portable MTR backbone (same module names and parameters as upstream)."""

from .attention import MultiheadAttention, MultiheadAttentionLocal
from .decoder_layer import TransformerDecoderLayer
from .encoder_layer import TransformerEncoderLayer
from .mlp import build_mlps
from .polyline_encoder import PointNetPolylineEncoder
from .position_encoding import gen_sineembed_for_position

__all__ = [
    "MultiheadAttention",
    "MultiheadAttentionLocal",
    "PointNetPolylineEncoder",
    "TransformerDecoderLayer",
    "TransformerEncoderLayer",
    "build_mlps",
    "gen_sineembed_for_position",
]
