"""yolopose.runtime: FreeCoreThreads against a real CPU-bound neighbour process, and run.threads fixing the count."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from test_shards import make_dataset, make_object_set_meta

from tests.test_train import SMALL, TINY
from yolopose import runtime
from yolopose.config import load_train_config
from yolopose.runtime import FreeCoreThreads, fix_threads, follow_free_cores
from yolopose.train.trainer import train

CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1


def test_mixed_precision_dtypes():
    """float32 (None) on the CPU or with amp off; 'auto' is bfloat16 where the GPU computes in it, else float16."""
    from yolopose.runtime import amp_dtype

    cpu, cuda = torch.device("cpu"), torch.device("cuda", 0)
    assert amp_dtype(cpu, True, "auto") is None and amp_dtype(cuda, False, "bfloat16") is None
    assert amp_dtype(cuda, True, "float16") == torch.float16 and amp_dtype(cuda, True, "bfloat16") == torch.bfloat16
    if torch.cuda.is_available():
        expected = torch.bfloat16 if torch.cuda.is_bf16_supported(including_emulation=False) else torch.float16
        assert amp_dtype(cuda, True, "auto") == expected


def settle(threads: FreeCoreThreads, seconds: float) -> None:
    """Let one load reading span `seconds` of the machine's present state."""
    threads.update()  # starts a fresh reading window if one is due
    time.sleep(seconds)
    threads.update()


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.mark.skipif(CORES < 2 or not os.path.exists("/proc/stat"), reason="needs Linux /proc and 2 or more cores")
def test_threads_step_aside_for_a_busy_neighbour_and_come_back(two_threads) -> None:
    threads = FreeCoreThreads()
    threads.INTERVAL_S = 0.5
    assert threads.limit == 2
    neighbours = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(CORES - 1)]
    try:
        settle(threads, 1.5)
        settle(threads, 1.5)
        assert torch.get_num_threads() == 1  # one core is left: one thread, not two fighting over it
    finally:
        for neighbour in neighbours:
            neighbour.kill()
            neighbour.wait()
    settle(threads, 1.5)
    settle(threads, 1.5)
    assert torch.get_num_threads() == 2  # back to the ceiling once the neighbours are gone


def test_a_count_set_by_the_user_becomes_the_ceiling(two_threads) -> None:
    threads = FreeCoreThreads()
    torch.set_num_threads(1)
    threads.update()
    assert threads.limit == 1


@pytest.mark.skipif(CORES < 2 or not os.path.exists("/proc/stat"), reason="needs Linux /proc and 2 or more cores")
def test_fixed_threads_stay_beside_a_busy_neighbour_and_follow_again_when_released(two_threads, monkeypatch) -> None:
    monkeypatch.setattr(FreeCoreThreads, "INTERVAL_S", 0.3)
    monkeypatch.setattr(runtime, "_free_core_threads", None)
    cpu = torch.device("cpu")

    def follow_for(seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            follow_free_cores(cpu)
            time.sleep(0.05)

    neighbours = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(CORES - 1)]
    try:
        fix_threads(2)
        follow_for(2.0)
        assert torch.get_num_threads() == 2  # fixed: the busy core does not change the split of the work
        fix_threads(None)
        follow_for(2.0)
        assert torch.get_num_threads() == 1  # following the free cores again
    finally:
        fix_threads(None)
        for neighbour in neighbours:
            neighbour.kill()
            neighbour.wait()


def test_run_threads_fixes_the_training_thread_count(tmp_path: Path, two_threads) -> None:
    data = tmp_path / "data"
    make_dataset(data, make_object_set_meta(), shard_frames=(2, 2))
    overrides = [*TINY, f"data.sources.0.path={data}", f"run.dir={tmp_path / 'run'}", "schedule.max_steps=1"]
    try:
        train(load_train_config(SMALL, [*overrides, "run.threads=1"]))
        assert torch.get_num_threads() == 1 and runtime._threads_fixed
    finally:
        fix_threads(None)
