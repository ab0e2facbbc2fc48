"""Where a process runs: its device, mixed precision on it, its place in the torchrun job and the few collectives.

torchrun (single node, multi-node, elastic) exports RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT; a plain
`python -m yolopose.cli train ...` has none of them and runs as a world of one without a process group.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

AMP_DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16}


@dataclass(frozen=True)
class DistEnv:
    """Where this process sits in the job."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r} is not an integer") from None


def select_device(preference: str, local_rank: int) -> torch.device:
    """'auto' picks this process's GPU (LOCAL_RANK) when CUDA is available, else the CPU."""
    if preference == "cpu" or (preference == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(f"run.device is {preference!r} but CUDA is not available on this machine")
    return torch.device("cuda", local_rank % torch.cuda.device_count())


def amp_dtype(device: torch.device, enabled: bool, dtype_name: str) -> torch.dtype | None:
    """The autocast dtype of a run (RunConfig.amp, .amp_dtype) on `device`; None (full precision) if off or not CUDA."""
    if not enabled or device.type != "cuda":
        return None
    return AMP_DTYPES[dtype_name]


def autocast(device: torch.device, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    """Mixed precision on CUDA when a dtype is given; a no-op elsewhere."""
    if dtype is None or device.type != "cuda":
        return contextlib.nullcontext()
    return torch.autocast(device_type="cuda", dtype=dtype)


def init_distributed(device_preference: str = "auto", timeout_minutes: float = 30.0) -> DistEnv:
    """Join the torchrun job (NCCL on GPU, gloo on CPU) or return a world of one when not launched by torchrun."""
    world_size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    device = select_device(device_preference, local_rank)
    if device.type == "cuda":
        # Set before the process group exists so NCCL binds each rank to its own GPU.
        torch.cuda.set_device(device)
    if world_size > 1 and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(
            backend=backend,
            rank=rank,
            world_size=world_size,
            timeout=timedelta(minutes=timeout_minutes),
            device_id=device if device.type == "cuda" else None,
        )
    return DistEnv(rank=rank, world_size=world_size, local_rank=local_rank, device=device)


def cleanup_distributed() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    if dist.is_initialized():
        dist.barrier()


def all_reduce_sum(values: torch.Tensor) -> torch.Tensor:
    """Sum of a tensor over all ranks (a copy; identity in a world of one)."""
    values = values.clone()
    if dist.is_initialized():
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values
