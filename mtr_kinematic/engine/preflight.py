"""Checks that run before any model is built: the data, the info files and the intention points exist.

Each failure is one :class:`PreflightError` whose message names the config key, the path it expected
and the command that produces it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, List, Mapping

__all__ = ["PreflightError", "expected_data_paths", "check_inputs"]

PREPROCESS_CMD = "python tools/preprocess_waymo.py RAW_WOMD_ROOT {root}"
INTENTION_CMD = (
    "python tools/compute_intention_points.py {root} --out {path} (or copy upstream MTR's "
    "data/waymo/cluster_64_center_dict.pkl there)"
)


class PreflightError(FileNotFoundError):
    """Input data or intention points that a run needs are missing."""


def _mode_value(section: Any, key: str, mode: str) -> Any:
    value = section.get(key) if isinstance(section, Mapping) else None
    if isinstance(value, Mapping):
        return value.get(mode)
    return value


def expected_data_paths(data_cfg: Mapping[str, Any], mode: str) -> List[tuple]:
    """``[(config key, path), ...]`` that the dataset of ``mode`` (``'train'`` / ``'test'``) reads."""
    from mtr_kinematic.config import resolve_path

    if "DATA_ROOT" not in data_cfg:
        raise PreflightError(
            "DATA_CONFIG.DATA_ROOT is missing from the config (the folder written by tools/preprocess_waymo.py)"
        )
    root = resolve_path(data_cfg["DATA_ROOT"])
    out = [("DATA_CONFIG.DATA_ROOT", root)]
    for key in ("SPLIT_DIR", "INFO_FILE"):
        value = _mode_value(data_cfg, key, mode)
        if value is None:
            raise PreflightError(f"DATA_CONFIG.{key}.{mode} is missing from the config")
        out.append((f"DATA_CONFIG.{key}.{mode}", root / str(value)))
    return out


def check_inputs(cfg: Mapping[str, Any], modes: List[str]) -> None:
    """Raise :class:`PreflightError` for the first missing input of the splits in ``modes``.

    Checks ``DATA_ROOT``, ``SPLIT_DIR[mode]``, ``INFO_FILE[mode]`` and
    ``MODEL.MOTION_DECODER.INTENTION_POINTS_FILE``.
    """
    from mtr_kinematic.config import resolve_path

    data_cfg = cfg["DATA_CONFIG"]
    for mode in modes:
        for key, path in expected_data_paths(data_cfg, mode):
            exists = path.is_file() if key.startswith("DATA_CONFIG.INFO_FILE") else path.is_dir()
            if not exists:
                root = expected_data_paths(data_cfg, mode)[0][1]
                raise PreflightError(
                    f"{key}: {path} does not exist. Create it with `{PREPROCESS_CMD.format(root=root)}`, or point "
                    f"the config at your preprocessed data with --set DATA_CONFIG.DATA_ROOT /path/to/data"
                )
    decoder = cfg.get("MODEL", {}).get("MOTION_DECODER", {})
    ip = decoder.get("INTENTION_POINTS_FILE")
    if ip is not None:
        path = resolve_path(ip)
        if not Path(path).is_file():
            root = expected_data_paths(data_cfg, "train")[0][1]
            raise PreflightError(
                f"MODEL.MOTION_DECODER.INTENTION_POINTS_FILE: {path} does not exist. Create it with "
                f"`{INTENTION_CMD.format(root=root, path=path)}`, or --set MODEL.MOTION_DECODER."
                "INTENTION_POINTS_FILE /path/to/cluster_64_center_dict.pkl"
            )
