"""Compatibility shims for code outside this package (an upstream MTR checkout patched by ``patches/``).

- :mod:`.upstream_ops`: pure-torch stand-ins with the exact signatures of upstream's compiled-op
  wrappers (``mtr.ops.knn.knn_utils`` and ``mtr.ops.attention.attention_utils{,_v2}``), which patch
  0001 imports when ``knn_cuda`` / ``attention_cuda`` were not built.
"""
