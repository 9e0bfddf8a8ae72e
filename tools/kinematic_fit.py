#!/usr/bin/env python
"""Representation error of the kinematic formulations: fit F1-F4 to every track to predict.

Usage::

    python tools/kinematic_fit.py DATA_ROOT [--split validation] --out DIR [--cfg_file CFG]
                                  [--tracks predict|all] [--max_scenes N] [--batch_size 32] [--workers 0]
                                  [--no_free_init] [--no_plots]

DATA_ROOT is a folder written by ``tools/preprocess_waymo.py`` (or by ``tools/make_synthetic_womd.py``).
For every track to predict of the split (``--tracks all``: every vehicle, pedestrian and cyclist valid
at the current step with a valid future step, each as its own centre object), each formulation is fitted by inverse kinematics
(:func:`mtr_kinematic.kinematics.inverse`) to the ground-truth future in the agent frame, from the state
the heads read (``KINEMATICS.INITIAL_STATE`` channels and wheelbase rule of ``--cfg_file``, default the
paper's configs) and from the best free initial state; see :mod:`mtr_kinematic.evaluation.representation`.
Writes ``DIR/kinematic_fit.md`` (the table, also printed), ``DIR/kinematic_fit.json`` (every summary
number) and ``DIR/ade_hist.png`` / ``DIR/fde8_hist.png``. Runs from any working directory.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))

DEFAULT_CFG = "cfgs/waymo/mtr_f4_100pct.yaml"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data_root", type=Path, help="preprocessed root (holds processed_scenarios_<split>/ and the infos)")
    p.add_argument("--split", default="validation", help="training, validation (default) or another preprocessed split")
    p.add_argument("--out", type=Path, required=True, help="folder for kinematic_fit.md / .json and the histograms")
    p.add_argument(
        "--cfg_file",
        default=DEFAULT_CFG,
        help=f"config whose MODEL.MOTION_DECODER.KINEMATICS gives INITIAL_STATE, the wheelbase rule and the "
        f"steering bound (default {DEFAULT_CFG}; any kinematic config of cfgs/waymo has the same)",
    )
    p.add_argument(
        "--tracks",
        choices=("predict", "all"),
        default="predict",
        help="predict: the scenes' tracks to predict (default); all: every vehicle, pedestrian and cyclist "
        "valid now with a valid future step",
    )
    p.add_argument("--max_scenes", type=int, default=None, help="only the first N scenes of the split")
    p.add_argument("--batch_size", type=int, default=32, help="scenes per batch (default 32)")
    p.add_argument("--workers", type=int, default=0, help="data loader workers (default 0)")
    p.add_argument("--no_free_init", action="store_true", help="skip the fits from free initial states")
    p.add_argument("--no_plots", action="store_true", help="skip the histogram PNGs")
    p.add_argument("--title", default=None, help="the table's caption (default: the data root and split)")
    return p


def _dataset(args):
    import copy

    from mtr_kinematic.config import load_config
    from mtr_kinematic.data.dataset import WaymoDataset
    from mtr_kinematic.data.preprocess import SPLITS

    if args.split not in SPLITS:
        raise ValueError(f"--split {args.split!r} is not one of {list(SPLITS)}")
    layout = SPLITS[args.split]
    cfg = load_config(args.cfg_file)
    data_cfg = copy.deepcopy(cfg.DATA_CONFIG)
    data_cfg.DATA_ROOT = str(args.data_root.resolve())
    data_cfg.SPLIT_DIR = {"train": layout.dir_name, "test": layout.dir_name}
    data_cfg.INFO_FILE = {"train": layout.infos_name, "test": layout.infos_name}
    data_cfg.SAMPLE_INTERVAL = {"train": 1, "test": 1}
    data_cfg.WITHOUT_HDMAP = True  # the fits need the tracks only
    data_cfg.INPUT_NOISE = {"ENABLED": False}
    dataset = WaymoDataset(data_cfg, training=False)
    kin = cfg.MODEL.MOTION_DECODER.get("KINEMATICS")
    if kin is None:
        raise ValueError(
            f"--cfg_file {args.cfg_file} has no MODEL.MOTION_DECODER.KINEMATICS block; give a kinematic "
            "config (e.g. cfgs/waymo/mtr_f4_100pct.yaml)"
        )
    from mtr_kinematic.heads.config import parse_kinematics_config

    return dataset, parse_kinematics_config(kin)


class _AllTracks:
    """The dataset's scenes with every vehicle, pedestrian and cyclist valid at the current step (and at one
    future step at least) as a centre object."""

    def __init__(self, dataset) -> None:
        self.dataset = dataset
        self.collate_batch = dataset.collate_batch

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int):
        import numpy as np

        from mtr_kinematic.data.dataset import build_scene_sample

        scene = self.dataset.load_scene(index)
        tracks = scene["track_infos"]
        trajs = np.asarray(tracks["trajs"])
        cur = int(scene["current_time_index"])
        types = np.asarray(tracks["object_type"])
        keep = (
            np.isin(types, ["TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"])
            & (trajs[:, cur, 9] > 0)
            & (trajs[:, cur + 1 :, 9] > 0).any(axis=1)
        )
        centers = np.flatnonzero(keep)
        if centers.size == 0:
            centers = np.asarray(scene["tracks_to_predict"]["track_index"])
        return build_scene_sample(scene, self.dataset.sample_cfg, centers)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("max_scenes", "batch_size"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name} must be >= 1, got {value}")
    if args.workers < 0:
        parser.error(f"--workers must be >= 0, got {args.workers}")
    import numpy as np
    import torch
    from tqdm import tqdm

    from mtr_kinematic.evaluation import representation as rep
    from mtr_kinematic.heads.initial_state import center_initial_state, center_type_rows

    try:
        dataset, kin = _dataset(args)
    except (FileNotFoundError, KeyError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.max_scenes is not None:
        dataset.infos = dataset.infos[: args.max_scenes]
    if len(dataset) == 0:
        print(f"error: no scene with a track to predict in {args.data_root} ({args.split})", file=sys.stderr)
        return 2
    source = _AllTracks(dataset) if args.tracks == "all" else dataset
    loader = torch.utils.data.DataLoader(
        source, batch_size=args.batch_size, shuffle=False, num_workers=args.workers, collate_fn=source.collate_batch
    )
    steer = (kin.per_type[0] if kin.per_type else kin.default_rollout).steer_bound
    parts, types = [], []
    for batch in tqdm(loader, desc="fitting", unit="batch"):
        inp = batch["input_dict"]
        rows = center_type_rows(inp, torch.device("cpu")) if kin.per_type else None
        init = center_initial_state(inp, kin, torch.device("cpu"), torch.float64, rows)
        gt = torch.as_tensor(inp["center_gt_trajs"]).double()
        parts.append(
            rep.fit_tracks(
                gt[..., 0:2],
                torch.as_tensor(inp["center_gt_trajs_mask"]) > 0,
                init,
                dt=kin.dt,
                steer_bound=steer,
                free_init=not args.no_free_init,
            )
        )
        types.append(np.asarray(inp["center_objects_type"]))
    fits, types = rep.merge(parts), np.concatenate(types)
    summary = rep.summarize(fits, types)
    which = "tracks to predict" if args.tracks == "predict" else "tracks (every valid vehicle, pedestrian, cyclist)"
    title = args.title or (
        f"Representation error of the best fit, {args.data_root.resolve().name} ({args.split}, "
        f"{len(dataset)} scenes, {len(types)} {which})"
    )
    table = rep.markdown_table(summary, title)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "kinematic_fit.md").write_text(table)
    record = {
        "data_root": str(args.data_root.resolve()),
        "split": args.split,
        "scenes": len(dataset),
        "tracks": args.tracks,
        "cfg_file": args.cfg_file,
        "dt": kin.dt,
        "steer_bound": steer,
        "summary": summary,
    }
    (args.out / "kinematic_fit.json").write_text(json.dumps(record, indent=1))
    hists = [] if args.no_plots else rep.save_histograms(fits, types, args.out)
    print(table)
    print(
        f"wrote {args.out / 'kinematic_fit.md'}, {args.out / 'kinematic_fit.json'}" + "".join(f", {h}" for h in hists)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
