"""torchrun-native data parallelism in a few lines (nanoGPT style), or one plain process.

torchrun sets RANK, LOCAL_RANK and WORLD_SIZE; without them the run is a single process.
The process group uses NCCL on GPUs and gloo on the CPU.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Processes:
    """Where this process sits: rank among world_size, and the torch device it drives."""

    rank: int
    local_rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def share_niceness_with_autogroup(autogroup: str = "/proc/self/autogroup") -> bool:
    """Give this process's scheduling autogroup its own nice value; True when it changed.

    Under autogroup scheduling (Linux's default on many machines) nice only ranks processes
    within one session, and torchrun starts every worker in a session of its own: a run
    started with `nice -n 19` would otherwise take as much CPU as any foreground job."""
    niceness = os.nice(0)
    if niceness <= 0:
        return False
    try:
        with open(autogroup, "w") as file:
            file.write(str(niceness))
    except OSError:  # no autogroup scheduling here, or not allowed: plain nice still applies
        return False
    return True


def start(device: str = "auto") -> Processes:
    """Join torchrun's process group if there is one; pick this process's device.

    device: "auto" (CUDA when available, else CPU), "cpu", "cuda" or "cuda:N"; under torchrun
    "cuda" means this process's local GPU.
    """
    if device not in ("auto", "cpu", "cuda") and not device.startswith("cuda:"):
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but torch sees no CUDA GPU")
    share_niceness_with_autogroup()
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if world_size > 1:
        if device.startswith("cuda"):
            device = f"cuda:{local_rank}"
            torch.cuda.set_device(local_rank)
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return Processes(rank=rank, local_rank=local_rank, world_size=world_size, device=torch.device(device))


def stop(processes: Processes) -> None:
    if processes.distributed and dist.is_initialized():
        dist.destroy_process_group()


def all_gather_objects(processes: Processes, value):
    """[value of rank 0, value of rank 1, ...] on every rank (a one-element list alone)."""
    if not processes.distributed:
        return [value]
    gathered = [None] * processes.world_size
    dist.all_gather_object(gathered, value)
    return gathered


def mean_over_ranks(processes: Processes, value: torch.Tensor) -> torch.Tensor:
    """The mean of a tensor over all ranks (the tensor itself in one process)."""
    if not processes.distributed:
        return value
    value = value.clone()
    dist.all_reduce(value, op=dist.ReduceOp.SUM)
    return value / processes.world_size


def barrier(processes: Processes) -> None:
    if processes.distributed:
        dist.barrier()
