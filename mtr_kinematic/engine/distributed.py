"""Process-group set-up for the launchers, and the few collectives the engine needs.

``--launcher none`` runs one process. ``--launcher pytorch`` expects the environment torchrun sets
(``LOCAL_RANK``, ``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``); ``--launcher slurm``
derives them from ``SLURM_*`` as upstream MTR does. The backend is NCCL when CUDA is available and
gloo otherwise, so two CPU processes on a laptop train through the same code.

Unlike upstream's ``init_dist_pytorch``, :class:`DistInfo` carries the true world size (not the
number of visible GPUs) and the local rank (not the global one) picks the GPU.

Elastic restarts (``torchrun --max-restarts``): torchrun's static rendezvous keeps one key-value store
for all attempts, so a restarted group could read the dead group's connection keys (gloo's addresses,
NCCL's unique id) and wait for peers that are gone; :func:`init_distributed` therefore prefixes the
store with the attempt (``TORCHELASTIC_RESTART_COUNT``).
"""

from __future__ import annotations

import datetime
import os
import subprocess
import time
import weakref
from dataclasses import dataclass
from typing import Any, List, Optional, Tuple

import torch
import torch.distributed as dist

__all__ = [
    "DistInfo",
    "LAUNCHERS",
    "LaunchError",
    "init_distributed",
    "barrier",
    "gather_to_main",
    "broadcast_object",
    "any_rank",
    "shutdown",
]

LAUNCHERS = ("none", "pytorch", "slurm")

_TORCHRUN_VARS = ("LOCAL_RANK", "RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


class LaunchError(RuntimeError):
    """A launch that cannot work (missing torchrun environment, bad launcher, batch not divisible...)."""


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands.

    Attributes:
        rank: global rank (0 for a single process).
        world_size: number of processes in the job.
        local_rank: rank on this node; selects the GPU.
        device: the device this process computes on.
        backend: ``'nccl'``, ``'gloo'`` or ``None`` (no process group).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: Optional[str] = None

    @property
    def distributed(self) -> bool:
        """True when a process group is initialised (also for a world of one)."""
        return self.backend is not None

    @property
    def is_main(self) -> bool:
        """True on global rank 0."""
        return self.rank == 0


def _pick_device(local_rank: int, device: Optional[str]) -> torch.device:
    if device not in (None, "auto", "cpu", "cuda"):
        raise LaunchError(f"--device must be one of auto, cpu, cuda; got {device!r}")
    if device == "cpu" or (device in (None, "auto") and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise LaunchError("--device cuda was asked for, but torch.cuda.is_available() is False on this machine")
    index = local_rank % torch.cuda.device_count()
    torch.cuda.set_device(index)
    return torch.device("cuda", index)


def _int_env(name: str) -> int:
    value = os.environ.get(name)
    if value is None:
        raise LaunchError(
            f"--launcher pytorch needs the environment variable {name} (set by torchrun); start the job with "
            "bash tools/dist_train.sh N ... (or torchrun --nproc_per_node=N tools/train.py --launcher pytorch ...)"
        )
    try:
        return int(value)
    except ValueError as err:
        raise LaunchError(f"environment variable {name}={value!r} is not an integer") from err


def _slurm_environment(tcp_port: int) -> None:
    """Fill torchrun's variables from SLURM's, as upstream's ``init_dist_slurm`` does."""
    try:
        proc_id = int(os.environ["SLURM_PROCID"])
        ntasks = int(os.environ["SLURM_NTASKS"])
        node_list = os.environ["SLURM_NODELIST"]
    except KeyError as err:
        raise LaunchError(f"--launcher slurm needs {err.args[0]} (run the job through srun)") from err
    num_gpus = max(torch.cuda.device_count(), 1)
    try:
        addr = subprocess.getoutput(f"scontrol show hostname {node_list} | head -n1").strip()
    except OSError as err:
        raise LaunchError(f"--launcher slurm: could not run scontrol to find the master node ({err})") from err
    os.environ.setdefault("MASTER_PORT", str(tcp_port))
    os.environ.setdefault("MASTER_ADDR", addr or "127.0.0.1")
    os.environ["WORLD_SIZE"] = str(ntasks)
    os.environ["RANK"] = str(proc_id)
    os.environ["LOCAL_RANK"] = str(proc_id % num_gpus)


def _attempt_store(timeout: datetime.timedelta) -> Optional[Any]:
    """Under torchrun's agent store, a client of it whose keys are this attempt's alone (None otherwise)."""
    if os.environ.get("TORCHELASTIC_USE_AGENT_STORE") != str(True):
        return None
    attempt = os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")
    base = dist.TCPStore(
        os.environ["MASTER_ADDR"],
        int(os.environ["MASTER_PORT"]),
        int(os.environ["WORLD_SIZE"]),
        is_master=False,
        timeout=timeout,
    )
    return dist.PrefixStore(f"mtr_kinematic/attempt_{attempt}", base)


def init_distributed(
    launcher: str = "none",
    tcp_port: int = 18888,
    local_rank: Optional[int] = None,
    device: Optional[str] = None,
    timeout_min: float = 30.0,
) -> DistInfo:
    """Initialise the process group for ``launcher`` and return this process's :class:`DistInfo`.

    Args:
        launcher: ``'none'``, ``'pytorch'`` (torchrun) or ``'slurm'``.
        tcp_port: master port for slurm (torchrun passes its own).
        local_rank: overrides ``LOCAL_RANK`` (upstream's ``--local_rank``); ``None`` reads the environment.
        device: ``'auto'`` / ``None`` (CUDA when available), ``'cpu'`` or ``'cuda'``.
        timeout_min: how long a collective (and the rendezvous) may wait for the other processes, minutes;
            past it the waiting process raises (gloo and NCCL), and torchrun restarts the group.

    Raises:
        LaunchError: unknown launcher, or the launcher's environment is missing.
    """
    if launcher not in LAUNCHERS:
        raise LaunchError(f"--launcher must be one of {', '.join(LAUNCHERS)}; got {launcher!r}")
    if launcher == "none":
        return DistInfo(device=_pick_device(0, device))
    if launcher == "slurm":
        _slurm_environment(tcp_port)
    _int_env("RANK"), _int_env("WORLD_SIZE")  # present and integers (init_process_group reads them)
    for name in ("MASTER_ADDR", "MASTER_PORT"):
        if name not in os.environ:
            raise LaunchError(f"--launcher {launcher} needs {name} in the environment (torchrun sets it)")
    lrank = _int_env("LOCAL_RANK") if local_rank is None else int(local_rank)
    dev = _pick_device(lrank, device)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if not dist.is_initialized():
        timeout = datetime.timedelta(minutes=timeout_min)
        kwargs: dict[str, Any] = {"backend": backend, "timeout": timeout}
        store = _attempt_store(timeout)
        if store is not None:
            kwargs.update(store=store, rank=int(os.environ["RANK"]), world_size=int(os.environ["WORLD_SIZE"]))
        if backend == "nccl":
            kwargs["device_id"] = dev
        try:
            dist.init_process_group(**kwargs)
        except TypeError:  # torch without device_id
            kwargs.pop("device_id", None)
            dist.init_process_group(**kwargs)
    return DistInfo(
        rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=lrank, device=dev, backend=backend
    )


def barrier(info: DistInfo) -> None:
    """A barrier across the job (no-op for a single process)."""
    if info.distributed and info.world_size > 1:
        if info.backend == "nccl":
            dist.barrier(device_ids=[info.device.index])
        else:
            dist.barrier()


def gather_to_main(obj: Any, info: DistInfo) -> Optional[List[Any]]:
    """Pickle-gather ``obj`` from every rank; rank 0 gets the list in rank order, the others ``None``."""
    if not (info.distributed and info.world_size > 1):
        return [obj]
    out: Optional[List[Any]] = [None] * info.world_size if info.is_main else None
    dist.gather_object(obj, out, dst=0)
    return out


def broadcast_object(obj: Any, info: DistInfo) -> Any:
    """Rank 0's ``obj`` on every rank."""
    if not (info.distributed and info.world_size > 1):
        return obj
    box = [obj if info.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def any_rank(info: DistInfo, *flags: Any) -> Tuple[bool, ...]:
    """Each flag OR-ed over the ranks: one all-reduce (MAX) of ``len(flags)`` values and one host sync.

    A flag is a Python bool or a 0-d tensor on any device (e.g. ``~torch.isfinite(loss)``: no sync before
    the collective). Every rank must call it at the same point with the same number of flags.
    """
    values = torch.stack([torch.as_tensor(f, device=info.device).reshape(()).to(torch.float32) for f in flags])
    if info.distributed and info.world_size > 1:
        dist.all_reduce(values, op=dist.ReduceOp.MAX)
    return tuple(bool(v) for v in values.tolist())


def shutdown(info: DistInfo, synchronize: bool = False) -> None:
    """Destroy the process group (if this process created one).

    ``synchronize``: first let every collective's work be released (:func:`_drain_collectives`); pass it only on a
    path that every rank takes (a finished run), never after an error.
    """
    if info.distributed and dist.is_initialized():
        if synchronize and info.world_size > 1:
            _drain_collectives(info)
        dist.destroy_process_group()


def _drain_collectives(info: DistInfo, limit_s: float = 10.0) -> None:
    """Meet every rank, then wait (GIL released) until gloo's worker threads have released the work of a last
    collective.

    A gloo worker thread releases a finished collective's work, and with it the Python tensors the work holds,
    which takes the GIL. The group's destructor joins those threads while holding the GIL (it runs when the last
    reference goes, e.g. with the DDP wrapper): if a thread still had a work to release, neither could go on, and a
    finished rank never exited. A barrier (its work holds the works still pending), then one all-reduce of a
    tensor watched through a weak reference: once the tensor is gone, the threads have caught up.
    """
    barrier(info)
    probe = torch.zeros(1, device=info.device)
    gone = weakref.ref(probe)
    dist.all_reduce(probe)
    del probe
    deadline = time.monotonic() + limit_s
    while gone() is not None and time.monotonic() < deadline:
        time.sleep(0.002)
    time.sleep(0.02)  # the other worker thread, if it still held a work of its own
