"""Building blocks of the portable MTR backbone (same module names and parameters as upstream)."""
from .attention import MultiheadAttention, MultiheadAttentionLocal
from .encoder_layer import TransformerEncoderLayer
from .mlp import build_mlps
from .polyline_encoder import PointNetPolylineEncoder
from .position_encoding import gen_sineembed_for_position

__all__ = [
    "MultiheadAttention",
    "MultiheadAttentionLocal",
    "PointNetPolylineEncoder",
    "TransformerEncoderLayer",
    "build_mlps",
    "gen_sineembed_for_position",
]

try:  # the decoder layer is written separately; expose it once it exists
    from .decoder_layer import TransformerDecoderLayer  # noqa: F401
except ImportError as _exc:  # pragma: no cover - only while decoder_layer.py is missing
    if getattr(_exc, "name", None) != f"{__name__}.decoder_layer":
        raise
else:
    __all__.append("TransformerDecoderLayer")
