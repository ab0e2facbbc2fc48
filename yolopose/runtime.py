"""Where a process runs: its device, mixed precision on it, its CPU threads, its place in the torchrun job and the
few collectives.

torchrun (single node, multi-node, elastic) exports RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT; a plain
`python -m yolopose.cli train ...` has none of them and runs as a world of one without a process group.
"""

from __future__ import annotations

import contextlib
import gc
import os
import time
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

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
    """The autocast dtype of a run (RunConfig.amp, .amp_dtype) on `device`; None (float32) if off or not CUDA.

    'auto' is bfloat16 where the GPU computes in it (Ampere and later), else float16 (which adds a GradScaler).
    """
    if not enabled or device.type != "cuda":
        return None
    if dtype_name == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported(including_emulation=False) else torch.float16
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
        # What still holds the group (a DDP wrapper in a reference cycle) goes first: gloo work that outlives the
        # group is torn down during interpreter exit, where it can abort the process (SIGABRT, exit -6).
        gc.collect()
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


class FreeCoreThreads:
    """Keeps torch's intra-op threads at the cores that other processes leave free, up to the count set before.

    Two torch threads beside one CPU-bound neighbour on 2 cores trained 2.8x to 12x slower than alone, evaluation
    5x to 61x: every parallel op waits at its barrier for the thread the neighbour keeps off its core. Threads that
    follow the free cores stayed within 1.4x (benchmarks/busy_bench.py, docs/training.md). Other processes' load is
    read from /proc (Linux), as the busy time of the cores this process may use minus its own CPU time; elsewhere the
    count is left as it is.
    """

    INTERVAL_S = 2.0  # between load readings: a few steps, so a neighbour that starts or stops is followed quickly

    def __init__(self) -> None:
        self.cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        self.limit = torch.get_num_threads()  # the user's (or torch's default) choice: never exceeded
        self._set = self.limit
        self._ticks_per_s = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        self._last = self._reading()

    def _reading(self) -> tuple[float, float, float] | None:
        """(wall s, busy s of this process's cores, this process's CPU s), or None where /proc is not readable."""
        try:
            lines = Path("/proc/stat").read_text().splitlines()
            own = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return None
        wanted = {f"cpu{core}" for core in self.cores}
        busy = 0
        for line in lines:
            fields = line.split()
            if fields and fields[0] in wanted:
                user, nice, system, _idle, _iowait, irq, softirq = map(int, fields[1:8])
                busy += user + nice + system + irq + softirq
        own_ticks = int(own[11]) + int(own[12])  # utime + stime, all threads
        return time.monotonic(), busy / self._ticks_per_s, own_ticks / self._ticks_per_s

    def update(self) -> None:
        """Call once per step or batch; acts at most every INTERVAL_S."""
        if torch.get_num_threads() != self._set:  # set by the user meanwhile: that is the new ceiling
            self.limit = self._set = torch.get_num_threads()
        if self._last is None or time.monotonic() - self._last[0] < self.INTERVAL_S:
            return
        now = self._reading()
        if now is None:
            return
        wall, busy, own = (b - a for a, b in zip(self._last, now, strict=True))
        self._last = now
        others = max(0.0, (busy - own) / wall)  # cores' worth of other processes' work
        free = len(self.cores) - others
        threads = max(1, min(self.limit, int(free + 0.5)))
        if threads != self._set:
            torch.set_num_threads(threads)
            self._set = threads


_free_core_threads: FreeCoreThreads | None = None
_threads_fixed = False


def fix_threads(threads: int | None) -> None:
    """`run.threads`: torch's CPU threads set to `threads` and left there (follow_free_cores stops following the free
    cores), so every step's floating-point reductions split the same way: a resumed CPU run then repeats the
    losses bit for bit. None: threads follow the free cores."""
    global _threads_fixed
    if threads is not None:
        torch.set_num_threads(threads)
    _threads_fixed = threads is not None


def follow_free_cores(device: torch.device) -> None:
    """Once per training step or inference batch on the CPU: torch's threads follow the free cores
    (FreeCoreThreads), unless fix_threads fixed them; one controller per process, as torch's thread count is per
    process."""
    global _free_core_threads
    if device.type != "cpu" or _threads_fixed:
        return
    if _free_core_threads is None:
        _free_core_threads = FreeCoreThreads()
    _free_core_threads.update()
