"""A machine-independent fingerprint of a generated ``Scenario`` proto, for the synthetic generator's regression check.

The generator's floats go through NumPy routines whose BLAS kernel depends on the machine (``OPENBLAS_CORETYPE``,
the CPU, the thread count), so the last bits of a scenario's bytes are a property of one machine: measured with
OpenBLAS 0.3.21 on one AMD EPYC, Cooperlake against Haswell, Zen and Prescott kernels, the four golden scenarios'
coordinates differed by at most 9.1e-13 m (about 1e-15 of their magnitude) and nothing else differed. A fingerprint
therefore keeps two parts:

* ``exact``: the SHA-256 of every non-float field (ids, object types, valid flags, enums, strings, the sdc index,
  the tracks to predict) and of the length of every float field, in the proto's own order: integers do not depend
  on a BLAS kernel, so these must match exactly;
* ``floats``: per float field path (``tracks.states.center_x``, ``map_features.lane.polyline.x``, ...) its count,
  largest magnitude and the mean and mean square of :data:`CHUNKS` contiguous chunks of its values in proto order,
  compared with a tolerance relative to the field's largest magnitude (:data:`RTOL`).

Why the tolerances are enough and still catch a change: a double field moves by ~1e-15 of its magnitude between
kernels (9.1e-13 m on coordinates of up to 5.4 km) and ``RTOL['double']`` is 1e-11, ten thousand times that; a
float32 field (``length``, ``heading``, ``velocity_x``, ...) can flip by one float32 ulp (1.2e-7 relative) when its
double value sits on a rounding edge, and ``RTOL['float']`` is 1e-6, eight ulps of the largest value. A chunk mean
moves by a change's size over the chunk's length, so a change shows once it exceeds ``RTOL x max_abs x n / CHUNKS``:
0.02 mm on one coordinate of a scene 5.4 km from the origin with 5,867 states, or 7 mm/s on one velocity of a 20 m/s
scene; any change to the generator's logic moves many values by far more.
"""

from __future__ import annotations

import hashlib
from typing import Any, Dict, List

import numpy as np
from google.protobuf.descriptor import FieldDescriptor

#: chunks per float field (the fingerprint's resolution along the proto's order)
CHUNKS = 16
#: tolerance of a chunk statistic, relative to the field's largest magnitude (its square for the mean square)
RTOL = {"double": 1e-11, "float": 1e-6}

_FLOAT_TYPES = {FieldDescriptor.TYPE_DOUBLE: "double", FieldDescriptor.TYPE_FLOAT: "float"}


def _walk(msg: Any, path: str, exact: "hashlib._Hash", floats: Dict[str, Dict[str, Any]]) -> None:
    for desc, value in msg.ListFields():  # set fields, in field-number order (proto2: zeros that were set included)
        key = f"{path}.{desc.name}" if path else desc.name
        repeated = desc.label == FieldDescriptor.LABEL_REPEATED
        items = list(value) if repeated else [value]
        if desc.type == FieldDescriptor.TYPE_MESSAGE:
            for item in items:
                _walk(item, key, exact, floats)
        elif desc.type in _FLOAT_TYPES:
            slot = floats.setdefault(key, {"dtype": _FLOAT_TYPES[desc.type], "values": []})
            slot["values"].extend(float(v) for v in items)
            exact.update(f"{key}#{len(items)};".encode())
        else:
            for item in items:
                exact.update(f"{key}={item!r};".encode())


def _chunk_stats(values: List[float]) -> Dict[str, Any]:
    v = np.asarray(values, dtype=np.float64)
    parts = np.array_split(v, min(CHUNKS, len(v)))
    return {
        "n": len(v),
        "max_abs": float(np.abs(v).max()),
        "chunk_mean": [float(p.mean()) for p in parts],
        "chunk_mean_sq": [float((p * p).mean()) for p in parts],
    }


def scenario_fingerprint(scenario: Any) -> Dict[str, Any]:
    """``{"exact": sha256 hex, "floats": {path: {"dtype", "n", "max_abs", "chunk_mean", "chunk_mean_sq"}}}`` of a
    ``scenario_pb2.Scenario`` (any proto2 message works)."""
    exact = hashlib.sha256()
    floats: Dict[str, Dict[str, Any]] = {}
    _walk(scenario, "", exact, floats)
    out = {}
    for key in sorted(floats):
        out[key] = {"dtype": floats[key]["dtype"], **_chunk_stats(floats[key]["values"])}
    return {"exact": exact.hexdigest(), "floats": out}


def fingerprint_differences(got: Dict[str, Any], want: Dict[str, Any]) -> List[str]:
    """What differs between two fingerprints beyond :data:`RTOL` (an empty list when they agree)."""
    problems = []
    if got["exact"] != want["exact"]:
        problems.append("the non-float fields (ids, types, valid flags, enums, float counts) differ")
    if set(got["floats"]) != set(want["floats"]):
        problems.append(f"float fields differ: {sorted(set(got['floats']) ^ set(want['floats']))}")
    for key in sorted(set(got["floats"]) & set(want["floats"])):
        g, w = got["floats"][key], want["floats"][key]
        if g["n"] != w["n"] or g["dtype"] != w["dtype"]:
            problems.append(f"{key}: {g['n']} {g['dtype']} values, expected {w['n']} {w['dtype']}")
            continue
        scale = max(w["max_abs"], 1e-300)
        rtol = RTOL[w["dtype"]]
        for stat, tol in (("max_abs", rtol * scale), ("chunk_mean", rtol * scale), ("chunk_mean_sq", rtol * scale**2)):
            a, b = np.atleast_1d(g[stat]), np.atleast_1d(w[stat])
            worst = float(np.abs(a - b).max())
            if not worst <= tol:
                problems.append(f"{key}.{stat}: off by {worst:.3g} (tolerance {tol:.3g})")
    return problems
