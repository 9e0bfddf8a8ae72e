"""The GPU checks as one run (``bash scripts/gpu_checks.sh``): one JSON file and a printed table.

Steps, each timed and recorded with its command and exit code (a failed step does not stop the others):

1. ``tests``: ``tests/test_cuda.py`` (outputs and every gradient of a training step against the CPU float64
   reference for the ``device`` and ``reference`` kernels, base / F3 / F4; bf16 / fp16 autocast) and the kinematics'
   CUDA test;
2. ``data``: a small synthetic WOMD set (generated, preprocessed, intention points);
3. ``train fp32`` / ``train bf16``: ``tools/train.py`` for 20 iterations on it (``--device cuda``, ``--amp bf16``);
4. ``test``: ``tools/test.py`` on the float32 run's checkpoint (official Waymo metrics);
5. ``upstream build``: with ``MTR_ROOT`` set and ``nvcc`` on the PATH, upstream's two CUDA extensions built in a
   scratch copy of that checkout (``python setup.py build_ext --inplace``); otherwise recorded as not done, and why;
6. ``bench 2M`` / ``bench full``: ``benchmarks/bench_train_step.py``: iterations per second and
   ``torch.cuda.max_memory_allocated`` of the portable model and of upstream's (with its real CUDA ops, when step 5
   built them), 10 scenes of 128 agents and 768 polylines, at the 2M and the full MTR config.

``--dry-run`` runs the same steps on the CPU with the ``device`` kernels forced (``MTR_KINEMATIC_KERNELS=device``),
at toy sizes (the base decoder's tests only, 3 training iterations, one-scene benchmarks), and skips the upstream
build: the default test suite runs it, so the script cannot rot on machines without a GPU.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

REPO = Path(__file__).resolve().parents[1]


def _tail(text: str, lines: int = 15) -> str:
    return "\n".join(text.strip().splitlines()[-lines:])


class Checks:
    """Runs the steps and collects their records."""

    def __init__(self, out: Path, dry_run: bool, python: str) -> None:
        self.out, self.dry_run, self.python = out, dry_run, python
        self.steps: List[Dict[str, Any]] = []
        self.env = dict(os.environ)
        self.env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
        self.env["PYTHONPATH"] = os.pathsep.join([str(REPO), self.env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        if dry_run:
            self.env["MTR_KINEMATIC_KERNELS"] = "device"
            self.env["MTR_KINEMATIC_TEST_DEVICE"] = "cpu"

    def run(
        self,
        name: str,
        argv: List[str],
        timeout: int,
        extra_env: Optional[Dict[str, str]] = None,
        cwd: Path = REPO,
        **fields: Any,
    ) -> Dict[str, Any]:
        env = dict(self.env, **(extra_env or {}))
        print(f"\n== {name}: {' '.join(argv)}", flush=True)
        t = time.perf_counter()
        try:
            res = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
            rc, output = res.returncode, res.stdout + res.stderr
        except subprocess.TimeoutExpired as err:
            rc, output = 124, f"timed out after {timeout} s\n{(err.stdout or b'')!s}"
        record = {
            "name": name,
            "command": " ".join(argv),
            "rc": rc,
            "seconds": round(time.perf_counter() - t, 1),
            **fields,
        }
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        log = self.out / "logs" / (re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_") + ".log")
        log.write_text(output)
        record["log"] = str(log)
        print(_tail(output), flush=True)
        self.steps.append(record)
        return record

    def skip(self, name: str, why: str) -> None:
        print(f"\n== {name}: not done: {why}", flush=True)
        self.steps.append({"name": name, "rc": None, "seconds": 0.0, "skipped": why})


def _pytest_counts(output: str) -> Dict[str, int]:
    counts = {}
    for number, word in re.findall(r"(\d+) (passed|failed|skipped|deselected|error|errors)", output):
        counts[word.rstrip("s") if word == "errors" else word] = int(number)
    return counts


def _device_line(python: str, env: Dict[str, str], dry_run: bool) -> Dict[str, Any]:
    code = (
        "import json, torch; c = torch.cuda.is_available(); print(json.dumps({'torch': torch.__version__, "
        "'cuda': torch.version.cuda, 'available': c, 'name': torch.cuda.get_device_name(0) if c else None, "
        "'memory_gib': round(torch.cuda.get_device_properties(0).total_memory / 2**30, 1) if c else None}))"
    )
    res = subprocess.run([python, "-c", code], capture_output=True, text=True, env=env, cwd=REPO)
    info = json.loads(res.stdout.strip().splitlines()[-1]) if res.returncode == 0 else {"error": _tail(res.stderr)}
    info["dry_run"] = dry_run
    info["host"] = platform.node()
    info["nvcc"] = shutil.which("nvcc")
    return info


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--dry-run", action="store_true", help="the same steps on the CPU, device kernels forced, toy sizes"
    )
    ap.add_argument(
        "--out", type=Path, default=REPO / "output" / "gpu_checks", help="folder of the JSON, logs and runs"
    )
    ap.add_argument("--python", default=sys.executable, help="the interpreter of the checks (default: this one)")
    args = ap.parse_args(argv)
    out = args.out.resolve()
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    checks = Checks(out, args.dry_run, args.python)
    py, dry = args.python, args.dry_run
    device = "cpu" if dry else "cuda"
    info = _device_line(py, checks.env, dry)
    print(
        f"gpu_checks: {'DRY RUN on the CPU (device kernels forced)' if dry else info.get('name')}; "
        f"torch {info.get('torch')}, CUDA {info.get('cuda')}, nvcc {info.get('nvcc') or 'not found'}",
        flush=True,
    )
    if not dry and not info.get("available"):
        print("gpu_checks: no CUDA device (use --dry-run to exercise the steps on the CPU)", file=sys.stderr)
        return 2
    started = time.perf_counter()

    # 1. the CUDA tests
    rec = checks.run(
        "tests",
        [
            py,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "-m",
            "not slow",
            "tests/test_cuda.py",
            "tests/test_kinematics_robustness.py",
            "-k",
            "base and float64 or auto_is or autocast and bf16" if dry else "cuda",
        ],
        timeout=600,
    )
    rec.update(_pytest_counts(open(rec["log"]).read()))

    # 2. data, 3. training, 4. evaluation
    data = out / "data"
    sizes = (4, 2) if dry else (40, 16)
    rec = checks.run(
        "data",
        [
            py,
            "-c",
            (
                "import json, sys; "
                "from mtr_kinematic.synthetic.workspace import build_synthetic_workspace, workspace_overrides; "
                f"ws = build_synthetic_workspace({str(data)!r}, num_train={sizes[0]}, num_val={sizes[1]}, seed=0, workers=2, "
                "progress=False); print('OVERRIDES ' + json.dumps(workspace_overrides(ws)))"
            ),
        ],
        timeout=600,
    )
    overrides: List[str] = []
    for line in open(rec["log"]).read().splitlines():
        if line.startswith("OVERRIDES "):
            overrides = json.loads(line[len("OVERRIDES ") :])
    iters, batch = (2, 2) if dry else (20, 8)
    common = [
        "--cfg_file",
        "cfgs/waymo/mtr_f3_100pct.yaml",
        "--output_root",
        str(out / "runs"),
        "--workers",
        "2",
        "--device",
        device,
        "--batch_size",
        str(batch),
        "--max_iters",
        str(iters),
        "--ckpt_save_interval",
        "1",
        "--not_eval_with_train",
    ]
    ckpts: Dict[str, Optional[str]] = {}
    for amp in ("off", "bf16"):
        tag = f"gpu_check_{'fp32' if amp == 'off' else amp}"
        if not overrides:
            checks.skip(f"train {amp}", "the data step failed")
            continue
        rec = checks.run(
            f"train {'fp32' if amp == 'off' else amp}",
            [py, "tools/train.py", *common, "--amp", amp, "--extra_tag", tag, "--set", *overrides],
            timeout=900,
            iterations=iters,
        )
        found = sorted((out / "runs").glob(f"**/{tag}/ckpt/checkpoint_epoch_*.pth")) or sorted(
            (out / "runs").glob(f"**/{tag}/ckpt/latest_model.pth")
        )
        ckpts[amp] = str(found[-1]) if found else None
        rec["checkpoint"] = ckpts[amp]
        if rec["rc"] == 0 and not found:
            rec["rc"] = 1
            rec["error"] = "no checkpoint written"
    if ckpts.get("off"):
        rec = checks.run(
            "test",
            [
                py,
                "tools/test.py",
                "--cfg_file",
                "cfgs/waymo/mtr_f3_100pct.yaml",
                "--output_root",
                str(out / "runs"),
                "--workers",
                "2",
                "--device",
                device,
                "--batch_size",
                str(batch),
                "--extra_tag",
                "gpu_check_fp32",
                "--ckpt",
                ckpts["off"],
                "--set",
                *overrides,
            ],
            timeout=900,
        )
        metrics = sorted((out / "runs").glob("**/gpu_check_fp32/eval/**/eval_metrics.json"))
        rec["metrics_file"] = str(metrics[-1]) if metrics else None
        if metrics:
            values = json.loads(Path(metrics[-1]).read_text()).get("metrics", {})
            rec["metrics"] = {k: values[k] for k in ("mAP", "minADE", "minFDE", "MissRate") if k in values}
    else:
        checks.skip("test", "no float32 checkpoint to evaluate")

    # 5. upstream's CUDA extensions
    upstream_root = None
    mtr_root = os.environ.get("MTR_ROOT")
    if dry:
        checks.skip("upstream build", "dry run (the CUDA extensions need a GPU machine)")
    elif not mtr_root:
        checks.skip("upstream build", "MTR_ROOT is not set (upstream is not measured)")
    elif not info.get("nvcc"):
        checks.skip(
            "upstream build",
            "no nvcc on this machine: upstream's CUDA extensions cannot be built here, so upstream is not measured",
        )
    else:
        scratch = out / "upstream_mtr"
        shutil.copytree(mtr_root, scratch, ignore=shutil.ignore_patterns(".git", "output", "data"))
        rec = checks.run("upstream build", [py, "setup.py", "build_ext", "--inplace"], timeout=900, cwd=scratch)
        if rec["rc"] == 0:
            upstream_root = str(scratch)

    # 6. the benchmarks
    bench_sizes = (
        ["--scenes", "1", "--centers", "2", "--objects", "16", "--polylines", "32", "--steps", "1", "--warmup", "1"]
        if dry
        else ["--steps", "10", "--warmup", "3"]
    )
    for name, extra in (("bench 2M", []), ("bench full", ["--full"])):
        json_path = out / (name.replace(" ", "_") + ".json")
        env = {"MTR_ROOT": upstream_root} if upstream_root else {}
        argv = [
            py,
            "benchmarks/bench_train_step.py",
            "--device",
            device,
            *extra,
            *bench_sizes,
            "--json",
            str(json_path),
        ]
        if not upstream_root:
            argv.append("--no-upstream")
        rec = checks.run(name, argv, timeout=900, extra_env=env)
        if json_path.is_file():
            rec["results"] = json.loads(json_path.read_text())["results"]

    summary = {
        "device": info,
        "started": datetime.datetime.now().isoformat(timespec="seconds"),
        "seconds": round(time.perf_counter() - started, 1),
        "steps": checks.steps,
        "ok": all(s["rc"] in (0, None) for s in checks.steps),
    }
    (out / "gpu_checks.json").write_text(json.dumps(summary, indent=2))
    print(f"\n{'step':16s} {'rc':>4s} {'seconds':>8s}  result")
    for s in checks.steps:
        if s.get("skipped"):
            result = f"not done: {s['skipped']}"
        elif s["name"] == "tests":
            result = ", ".join(f"{k} {v}" for k, v in s.items() if k in ("passed", "failed", "skipped", "error"))
        elif s["name"] == "test":
            result = ", ".join(f"{k} {v:.3f}" for k, v in (s.get("metrics") or {}).items()) or "no metrics"
        elif s.get("results"):
            result = "; ".join(
                f"{k}: {r['it_per_s']:.2f} it/s"
                + (f", {r['peak_bytes'] / 2**30:.2f} GiB" if r.get("peak_bytes") else "")
                for k, r in s["results"].items()
            )
        else:
            result = "ok" if s["rc"] == 0 else f"FAILED (log: {s.get('log')})"
        print(f"{s['name']:16s} {str(s['rc']):>4s} {s['seconds']:8.1f}  {result}")
    print(
        f"\ngpu_checks: {'all steps passed' if summary['ok'] else 'SOME STEPS FAILED'} in {summary['seconds']:.0f} s; "
        f"wrote {out / 'gpu_checks.json'}"
    )
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
