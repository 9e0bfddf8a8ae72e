"""Shared pytest fixtures: paths to ../shared data and the optional upstream MTR checkout."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"
WOMD_SCENARIO = SHARED_DIR / "data" / "womd" / "motion_data_one_scenario.tfrecord"
UPSTREAM_INTENTION_POINTS = SHARED_DIR / "data" / "mtr" / "cluster_64_center_dict.pkl"

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


@pytest.fixture
def womd_scenario_path() -> Path:
    """The one real WOMD scenario in ../shared/data/womd (skips when absent)."""
    if not WOMD_SCENARIO.is_file():
        pytest.skip(f"real WOMD scenario not available at {WOMD_SCENARIO} (only in the developers' shared folder)")
    return WOMD_SCENARIO


@pytest.fixture
def upstream_intention_points_path() -> Path:
    """Upstream MTR's cluster_64_center_dict.pkl in ../shared/data/mtr (skips when absent)."""
    if not UPSTREAM_INTENTION_POINTS.is_file():
        pytest.skip(f"upstream intention points not available at {UPSTREAM_INTENTION_POINTS}")
    return UPSTREAM_INTENTION_POINTS


@pytest.fixture
def mtr_root() -> Path:
    """An upstream MTR work tree named by $MTR_ROOT (tests marked `upstream` skip without it)."""
    root = os.environ.get("MTR_ROOT")
    if not root:
        pytest.skip("MTR_ROOT is not set: fetch sshaoshuai/MTR, clone it outside the repo and set MTR_ROOT")
    path = Path(root).expanduser().resolve()
    if not (path / "mtr" / "models" / "motion_decoder" / "mtr_decoder.py").is_file():
        pytest.skip(
            f"MTR_ROOT={path} is not an upstream MTR work tree (mtr/models/motion_decoder/mtr_decoder.py missing)"
        )
    return path


def pytest_terminal_summary(terminalreporter) -> None:
    """The counts of faults injected, inputs fuzzed and refusals checked by this run (tests/fault_report.py)."""
    import sys

    report = getattr(sys.modules.get("fault_report"), "REPORT", None)
    if not report:
        return
    from collections import Counter

    terminalreporter.write_sep("-", "faults injected, inputs fuzzed, refusals checked")
    for category, items in sorted(report.items()):
        outcomes = Counter(item for item in items if item.startswith("outcome "))
        detail = ", ".join(f"{k[len('outcome ') :]}: {n}" for k, n in sorted(outcomes.items()))
        terminalreporter.write_line(f"{category}: {len(items)}" + (f" ({detail})" if detail else ""))
