"""Figures: the per-scenario prediction PNG (real scenario with its map) and the training curves from
tensorboardX event files; both are written and are valid, non-blank PNGs."""

from __future__ import annotations

import importlib.util
import pickle
from pathlib import Path

import numpy as np
import pytest

from mtr_kinematic.testing import synthetic_result
from mtr_kinematic.testing.womd_predictions import real_predictions
from mtr_kinematic.visualization.curves import plot_training_curves, read_scalars
from mtr_kinematic.visualization.scenario import plot_result_file, plot_scenario, plot_scenario_panels

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def assert_png(path: Path, min_colours: int = 5) -> np.ndarray:
    from matplotlib.image import imread

    assert path.is_file() and path.read_bytes()[:8] == PNG_MAGIC
    img = imread(str(path))
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    colours = np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) >= min_colours  # not blank
    return img


def test_real_scenario_figure_with_map(womd_scenario_path, tmp_path):
    ds, pred_dicts, root = real_predictions(womd_scenario_path, tmp_path)
    scene = ds.load_scene(0)
    out = plot_scenario(pred_dicts[0], tmp_path / "fig" / "real.png", scene=scene, num_modes=3)
    img = assert_png(out, min_colours=50)
    # the figure draws map polylines (several greys) and the mode colours
    assert img.shape[:2] == (990, 990)
    paths = plot_result_file(pred_dicts, tmp_path / "fig2", root / "processed_scenarios_validation", num=1)
    assert [p.name for p in paths] == [f"{pred_dicts[0][0]['scenario_id']}.png"]
    assert_png(paths[0], min_colours=50)


def test_scenario_panels_share_one_scenario_and_view(tmp_path):
    import copy

    a = synthetic_result(2, seed=4)
    b = copy.deepcopy(a)
    for obj in b[0]:
        obj["pred_trajs"] = obj["pred_trajs"][:1] + 1.0  # another predictor: one mode, no covariance
        obj["pred_scores"] = obj["pred_scores"][:1]
        obj.pop("pred_covs", None)
    out = plot_scenario_panels(
        [("six modes", a[0]), ("one mode", b[0])], tmp_path / "panels.png", panel_inches=4, dpi=50
    )
    img = assert_png(out)
    assert img.shape[:2] == (int((4 + 0.4) * 50), 2 * 4 * 50)
    with pytest.raises(ValueError, match="one scenario"):
        plot_scenario_panels([("a", a[0]), ("b", a[1])], tmp_path / "bad.png")
    with pytest.raises(ValueError, match="at least one panel"):
        plot_scenario_panels([("a", [])], tmp_path / "bad.png")


def tool(name: str):
    spec = importlib.util.spec_from_file_location(f"tool_{name}", REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_figures_without_scene_pickles_and_cli(tmp_path, monkeypatch, capsys):
    result = synthetic_result(3, seed=8)
    (tmp_path / "result.pkl").write_bytes(pickle.dumps(result))
    (tmp_path / "scenes").mkdir()
    monkeypatch.chdir(tmp_path)
    assert tool("plot_predictions").main(["result.pkl", "--scenes", "scenes", "--out", "figs", "--num", "2"]) == 0
    written = sorted((tmp_path / "figs").glob("*.png"))
    assert len(written) == 2 and capsys.readouterr().out.count("wrote") == 2
    for path in written:
        assert_png(path)


def _write_run(root: Path, loss_scale: float, ade0: float) -> Path:
    from tensorboardX import SummaryWriter

    with SummaryWriter(log_dir=str(root / "tensorboard")) as tb:
        for it in range(0, 200, 10):
            tb.add_scalar("train/loss", loss_scale * (1.0 + 5.0 / (1 + it / 20)), it)
        tb.add_scalar("eval/minADE", ade0, 1)
        tb.add_scalar("eval/mAP", 0.1, 1)
    with SummaryWriter(log_dir=str(root / "eval" / "eval_with_train" / "tensorboard_val")) as tb:
        for epoch in (2, 3, 4):
            tb.add_scalar("eval/minADE", ade0 / epoch, epoch)
            tb.add_scalar("eval/mAP", 0.1 * epoch, epoch)
    return root


def test_training_curves(tmp_path, monkeypatch, capsys):
    a = _write_run(tmp_path / "mtr", 1.0, 2.0)
    b = _write_run(tmp_path / "f3", 0.8, 1.6)
    scalars = read_scalars(a)
    assert [s for s, _ in scalars["eval/minADE"]] == [1, 2, 3, 4]
    assert scalars["eval/minADE"][-1][1] == pytest.approx(0.5) and len(scalars["train/loss"]) == 20
    out = plot_training_curves([a, b], tmp_path / "curves.png", names=["MTR", "F3"], iters_per_epoch=50)
    assert_png(out, min_colours=20)
    with pytest.raises(ValueError, match=r"none of the tags \['eval/brierFDE'.*found \['eval/mAP'"):
        plot_training_curves([a], tmp_path / "x.png", eval_keys=["eval/brierFDE"], train_key="train/nothing")
    monkeypatch.chdir(tmp_path)
    assert tool("plot_curves").main(["mtr", "f3", "--out", "c2.png"]) == 0
    assert "wrote c2.png" in capsys.readouterr().out
    assert_png(tmp_path / "c2.png", min_colours=20)


def test_mean_curves_average_seeds(tmp_path):
    from mtr_kinematic.visualization.curves import mean_curve, mean_curves, plot_mean_curves

    s0 = _write_run(tmp_path / "s0", 1.0, 2.0)
    s1 = _write_run(tmp_path / "s1", 1.0, 4.0)
    curve = mean_curve([s0, s1], "eval/minADE")
    assert [p[0] for p in curve] == [1, 2, 3, 4] and all(p[4] == 2 for p in curve)
    assert curve[1][1:4] == pytest.approx((1.5, 1.0, 2.0))  # epoch 2: mean, min, max of 2/2 and 4/2
    both = mean_curves([s0, s1], ["eval/minADE", "eval/mAP"])
    assert both["eval/minADE"] == curve and [p[1] for p in both["eval/mAP"]] == pytest.approx([0.1, 0.2, 0.3, 0.4])
    keys = ["eval/minADE", "eval/mAP"]
    panels = {"100pct": {"base": both}, "10pct": {"base": mean_curves([s0], keys), "f3_ekf": mean_curves([s1], keys)}}
    assert_png(plot_mean_curves(panels, tmp_path / "m.png"), min_colours=20)
    with pytest.raises(ValueError, match="none of the tags"):
        plot_mean_curves({"x": {"base": both}}, tmp_path / "y.png", eval_keys=["eval/brierFDE"])


def test_curve_looks_tell_every_study_method_apart():
    """The cpu suite's 13 groups: no two share colour and style, every method (a variant's family) has its own
    colour, and a variant keeps its method's colour."""
    from mtr_kinematic.study import ALL_METHODS
    from mtr_kinematic.visualization.curves import line_looks

    looks = line_looks(ALL_METHODS)
    assert len(set(looks.values())) == len(ALL_METHODS)
    plain = {m: looks[m][0] for m in ALL_METHODS if looks[m][1] == "-"}
    assert len(set(plain.values())) == len(plain)
    assert looks["f4_ekf"][0] == looks["f4"][0] and looks["f4_ekf"][1] == "--"
    assert looks["f3_residual"][0] == looks["f3"][0] and looks["f3_residual"][1] == ":"
    assert looks["base"][0] != looks["f4"][0]
