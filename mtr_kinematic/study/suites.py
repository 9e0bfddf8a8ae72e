"""The suites: which runs (method x data fraction x seed) a suite holds, and what each is trained and evaluated with.

Suites (:data:`SUITES`):

* ``paper``: WOMD, the 7 methods of ``cfgs/waymo`` x ``100pct`` / ``1pct``, seed 0, the configs'
  schedules, on ``--gpus N`` through ``tools/dist_train.sh`` (one process without ``--gpus``);
* ``cpu``: a miniature on synthetic WOMD that fits 2 CPU cores (a smaller model and set, a short
  schedule that ends settled, 3 seeds, two runs at a time; see :data:`CPU_MINIATURE`), plus, beyond the
  paper (:data:`VARIANTS`, 100pct): F2-F4 with the ``ekf`` variance propagation instead of the printed
  one, F1 and F3 with ``KINEMATICS.RESIDUAL``, and the per-type head of ``cfgs/waymo/mtr_mixed_*.yaml``;
* ``converged``: the same miniature trained to convergence (:data:`CONVERGED`: ten times the scenes, 12 epochs,
  one run at a time), the 7 methods, seeds 0 and 1, and one more reading (:data:`WINDOWED_READING`);
* ``smoke``: two methods for a few iterations on a tiny synthetic set (CI).

Every run is evaluated clean and under each reading of the input noise in :data:`CONDITIONS`; a run's folder is
:func:`run_folder` (the engine's layout under ``OUT/runs/``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

__all__ = [
    "REPO_ROOT",
    "RunSpec",
    "SuiteSpec",
    "SUITES",
    "METHODS",
    "VARIANTS",
    "REFERENCES",
    "SINGLE_FORMULATIONS",
    "ALL_METHODS",
    "READINGS",
    "CONDITIONS",
    "CPU_MINIATURE",
    "CONVERGED",
    "WINDOWED_READING",
    "READING_LABELS",
    "build_suite",
    "run_folder",
]

#: The repository root (this file is ``mtr_kinematic/study/suites.py``): the configs' paths are relative to it and
#: the runs are launched from it.
REPO_ROOT = Path(__file__).resolve().parents[2]
METHODS = ("base", "dkm_uniform", "dkm_learnable", "f1", "f2", "f3", "f4")
#: Beyond the paper: ``name -> (config cfgs/waymo/mtr_<name>_<fraction>.yaml it starts from, extra --set
#: pairs)``. The printed F2/F4 variance recursions are over-confident against Monte Carlo (docs/kinematics.md);
#: ``ekf`` propagates the first-order covariance of the same integrator. ``*_residual`` predict relative to
#: the current state (``KINEMATICS.RESIDUAL``: they start at constant velocity, as F2 and F4 do); ``mixed``
#: is the per-type head (``KINEMATICS.PER_TYPE``) of ``cfgs/waymo/mtr_mixed_*.yaml``.
_RESIDUAL = ("MODEL.MOTION_DECODER.KINEMATICS.RESIDUAL", "True")
VARIANTS: Dict[str, tuple] = {
    **{f"{m}_ekf": (m, ("MODEL.MOTION_DECODER.KINEMATICS.VARIANCE", "ekf")) for m in ("f2", "f3", "f4")},
    **{f"{m}_residual": (m, _RESIDUAL) for m in ("f1", "f3")},
    "mixed": ("mixed", ()),
}
#: What each variant is compared with, paired by seed (``mixed``: the single formulation F1-F4 with the
#: lowest seed-mean minADE, chosen per fraction and per epoch kind).
REFERENCES: Dict[str, str] = {
    "f2_ekf": "f2",
    "f3_ekf": "f3",
    "f4_ekf": "f4",
    "f1_residual": "f1",
    "f3_residual": "f3",
    "mixed": "best single formulation",
}
SINGLE_FORMULATIONS = ("f1", "f2", "f3", "f4")
ALL_METHODS = METHODS + tuple(VARIANTS)
NOISE = ["DATA_CONFIG.INPUT_NOISE.ENABLED", "True", "DATA_CONFIG.INPUT_NOISE.STD", "1.0"]
#: The readings of the input noise every run is evaluated under: eval tag -> (label, extra --set pairs).
#: ``noisy`` (the world frame): the agent frame is built from the noisy current position (the frame, hence
#: every rollout's origin, moves with the noise); ``noisy_clean_frame``: the frame from the clean state;
#: ``noisy_consistent_velocity``: the world frame, and velocities (so the kinematic initial state) as finite
#: differences of the noisy positions (docs/dataset.md). The position noise is the same in all three.
READINGS: Dict[str, tuple] = {
    "noisy": ("world frame", tuple(NOISE)),
    "noisy_clean_frame": ("clean frame", tuple(NOISE) + ("DATA_CONFIG.INPUT_NOISE.KEEP_CLEAN_FRAME", "True")),
    "noisy_consistent_velocity": (
        "consistent velocity",
        tuple(NOISE) + ("DATA_CONFIG.INPUT_NOISE.CONSISTENT_VELOCITY", "True"),
    ),
}
CONDITIONS: Dict[str, tuple] = {"clean": (), **{k: v[1] for k, v in READINGS.items()}}

#: The CPU miniature's model and schedule (the same for every method, so only the head differs).
CPU_MINIATURE = {
    "model": [
        "MODEL.CONTEXT_ENCODER.D_MODEL",
        "64",
        "MODEL.CONTEXT_ENCODER.NUM_ATTN_LAYERS",
        "1",
        "MODEL.CONTEXT_ENCODER.NUM_CHANNEL_IN_MLP_AGENT",
        "64",
        "MODEL.MOTION_DECODER.D_MODEL",
        "64",
        "MODEL.MOTION_DECODER.NUM_DECODER_LAYERS",
        "1",
        "MODEL.MOTION_DECODER.MAP_D_MODEL",
        "32",
        "DATA_CONFIG.NUM_OF_SRC_POLYLINES",
        "256",
        "MODEL.MOTION_DECODER.NUM_BASE_MAP_POLYLINES",
        "64",
        "MODEL.MOTION_DECODER.NUM_WAYPOINT_MAP_POLYLINES",
        "32",
    ],
    # the configs' 1e-4 barely moves a model this small in a few hundred iterations (minADE stays ~11 m); at a
    # constant 3e-3 the last epoch is luck (F3, seed 0: last 3.03 m, best 2.33 m at epoch 7); decayed linearly
    # to 1e-6 over the run, the last epoch is the best one (F3 2.28 m, base 8.28 m; measured against two step
    # decays, see the commit that set it)
    "schedule": ["OPTIMIZATION.LR", "0.003", "OPTIMIZATION.SCHEDULER", "linearLR", "OPTIMIZATION.LR_CLIP", "0.000001"],
    "scenes": {"train": 96, "val": 48},
    "fractions": {"100pct": 1, "10pct": 10},
    "variant_fractions": ("100pct",),
    "epochs": 8,
    "batch": 4,
    "seeds": (0, 1, 2),
    "jobs": 2,
    "workers": 1,
}

#: The converged miniature (``--suite converged``): the same model and LR schedule as :data:`CPU_MINIATURE` on ten
#: times the training scenes and a four times larger validation split, for 12 epochs (2,880 iterations at batch 4),
#: one run at a time on all cores. Sized by the MTR head's learning curve: on 960 scenes its validation minADE
#: falls below half of constant velocity's by epoch 10 and moves by a few per cent over the last epochs
#: (docs/results.md, "The converged suite"), at most 45 minutes a run on 2 cores.
CONVERGED = {
    "model": CPU_MINIATURE["model"],
    "schedule": CPU_MINIATURE["schedule"],
    "scenes": {"train": 960, "val": 192},
    "fractions": {"100pct": 1, "10pct": 10},
    "variant_fractions": ("100pct",),
    "epochs": 12,
    "batch": 4,
    "seeds": (0, 1),
    "jobs": 1,
    "workers": 1,
}
#: The converged suite's extra reading: velocities consistent with the noisy positions over the whole history
#: (``VELOCITY_WINDOW`` 10 steps, 1 s: sigma sqrt(2) m/s per axis at STD 1 m, a tracker-like smoothing) instead of
#: one step (sigma 14 m/s).
WINDOWED_READING = (
    "noisy_consistent_velocity_w10",
    (
        "consistent velocity over 1 s",
        tuple(NOISE)
        + ("DATA_CONFIG.INPUT_NOISE.CONSISTENT_VELOCITY", "True", "DATA_CONFIG.INPUT_NOISE.VELOCITY_WINDOW", "10"),
    ),
)
#: eval tag -> the label the tables give it, for every reading of the noise (:data:`READINGS` and
#: :data:`WINDOWED_READING`)
READING_LABELS: Dict[str, str] = {**{k: v[0] for k, v in READINGS.items()}, WINDOWED_READING[0]: WINDOWED_READING[1][0]}


@dataclass(frozen=True)
class RunSpec:
    """One training run and its evaluations."""

    method: str
    fraction: str
    seed: int
    cfg_file: str
    sets: tuple = ()
    epochs: Optional[int] = None
    batch_size: Optional[int] = None
    max_iters: Optional[int] = None
    workers: int = 2

    @property
    def name(self) -> str:
        return f"{self.method}_{self.fraction}_s{self.seed}"

    @property
    def tag(self) -> str:
        return Path(self.cfg_file).stem


@dataclass
class SuiteSpec:
    """A suite: its runs and where their data comes from."""

    name: str
    runs: List[RunSpec] = field(default_factory=list)
    gpus: int = 0
    jobs: int = 1  # runs at a time (CPU: the cores are split between them)
    #: eval tag -> extra --set pairs of every evaluation (default :data:`CONDITIONS`)
    conditions: Dict[str, tuple] = field(default_factory=lambda: dict(CONDITIONS))
    #: synthetic scenes per split (``{"train": n, "val": n}``; None: a real dataset), recorded with every run
    scenes: Optional[Dict[str, int]] = None


def _synthetic(out: Path, train: int, val: int, preset: Optional[str]) -> List[str]:
    from mtr_kinematic.synthetic.workspace import build_synthetic_workspace, workspace_overrides

    ws = build_synthetic_workspace(
        out / "data", num_train=train, num_val=val, seed=0, workers=2, preset=preset, progress=True
    )
    return workspace_overrides(ws)


def _method_config(method: str, fraction: str) -> tuple:
    """(config file, extra --set pairs) of a method or variant."""
    base, extra = VARIANTS.get(method, (method, ()))
    return f"cfgs/waymo/mtr_{base}_{fraction}.yaml", tuple(extra)


def build_suite(
    name: str, out: Path, gpus: int = 0, methods: Optional[Sequence[str]] = None, seeds: Optional[Sequence[int]] = None
) -> SuiteSpec:
    """The runs of suite ``name`` (one of :data:`SUITES`); builds the synthetic data it needs.

    ``methods`` defaults to the suite's own (paper, converged: :data:`METHODS`; cpu: those and :data:`VARIANTS`;
    smoke: base and f3). Runs are ordered seed by seed, so an interrupted suite has whole seeds.
    """
    if name not in SUITES:
        raise ValueError(f"--suite must be one of {', '.join(SUITES)}; got {name!r}")
    if methods is not None:
        unknown = [m for m in methods if m not in ALL_METHODS]
        if unknown:
            raise ValueError(f"unknown method(s) {unknown}; allowed: {list(ALL_METHODS)}")
    suite = SuiteSpec(name, gpus=gpus)
    if name == "paper":
        for seed in seeds or (0,):
            for fraction in ("100pct", "1pct"):
                for method in methods or METHODS:
                    cfg, extra = _method_config(method, fraction)
                    suite.runs.append(RunSpec(method, fraction, seed, cfg, extra))
        return suite
    small = CPU_MINIATURE["model"] + CPU_MINIATURE["schedule"]
    if name == "smoke":
        suite.scenes = {"train": 4, "val": 2}
        data = _synthetic(out, suite.scenes["train"], suite.scenes["val"], "simple")
        for seed in seeds or (0,):
            for method in methods or ("base", "f3"):
                cfg, extra = _method_config(method, "100pct")
                suite.runs.append(
                    RunSpec(
                        method, "100pct", seed, cfg, tuple(data + small) + extra, epochs=1, batch_size=2, max_iters=None
                    )
                )
        return suite
    mini = CONVERGED if name == "converged" else CPU_MINIATURE
    if name == "converged":
        suite.conditions[WINDOWED_READING[0]] = WINDOWED_READING[1][1]
    suite.jobs = 1 if gpus > 1 else mini["jobs"]
    suite.scenes = dict(mini["scenes"])
    data = _synthetic(out, mini["scenes"]["train"], mini["scenes"]["val"], None)
    for seed in seeds or mini["seeds"]:
        for fraction, interval in mini["fractions"].items():
            for method in methods or (METHODS if name == "converged" else ALL_METHODS):
                if method in VARIANTS and fraction not in mini["variant_fractions"] and methods is None:
                    continue
                cfg, extra = _method_config(method, "100pct")  # the fraction is the sampling interval
                sets = tuple(data + small + ["DATA_CONFIG.SAMPLE_INTERVAL.train", str(interval)]) + extra
                suite.runs.append(
                    RunSpec(
                        method,
                        fraction,
                        seed,
                        cfg,
                        sets,
                        epochs=mini["epochs"],
                        batch_size=mini["batch"],
                        workers=mini["workers"],
                    )
                )
    return suite


SUITES = ("paper", "cpu", "converged", "smoke")


def run_folder(out: Path, run: RunSpec) -> Path:
    """The folder of ``run`` in the suite folder ``out`` (the engine's layout: ``runs/waymo/<config>/<run name>``)."""
    return out / "runs" / "waymo" / run.tag / run.name
