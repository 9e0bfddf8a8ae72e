"""The rollout plot writes a readable PNG, from the function and from tools/plot_rollouts.py in any directory."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import torch

from mtr_kinematic.visualization.rollout_demo import demo_inputs, demo_rollouts, run_rollout_demo

REPO_ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_demo_inputs_share_one_mean_path():
    """F1-F3 inputs are derived from F4's mean path, so all four mean trajectories coincide."""
    res = demo_rollouts("ekf")
    for f in ("F1", "F2", "F3"):
        torch.testing.assert_close(res[f].mu, res["F4"].mu, rtol=1e-9, atol=1e-9)
    assert set(demo_inputs()) == {"F1", "F2", "F3", "F4"}
    assert all(torch.isfinite(r.to_mtr()).all() for r in res.values())


def test_run_rollout_demo_writes_png(tmp_path):
    out = run_rollout_demo(tmp_path / "nested" / "demo.png")
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 50_000


def test_tools_plot_rollouts_from_another_directory(tmp_path):
    out = tmp_path / "d.png"
    proc = subprocess.run(
        [sys.executable, str(REPO_ROOT / "tools" / "plot_rollouts.py"), "--out", str(out)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert str(out.resolve()) in proc.stdout
    assert out.read_bytes()[:8] == PNG_MAGIC


def test_visualization_package_import_does_not_import_matplotlib():
    code = "import sys, mtr_kinematic.visualization; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
