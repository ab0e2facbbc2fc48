"""One lock implementation (datagen.format.locks) for the generator, the trainer and the study parts: a second
process is refused naming the holder, a lock left by a killed process is taken over. Holders are real processes."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from datagen.format.locks import RUN_LOCK_NAME, LockHeldError, held_lock, run_folder_lock
from pipelines.study import PARTS_LOCK_NAME
from tests.test_train import SMALL, TINY, cli_args, make_dataset, train_losses, wait_for_step
from yolopose.cli import main
from yolopose.config import load_train_config
from yolopose.train.trainer import train

HOLDER = """
import sys, time
from datagen.format.locks import held_lock
with held_lock(sys.argv[1], "test lock", index=int(sys.argv[2])):
    print("held", flush=True)
    time.sleep(600)
"""


def start_holder(lock_file: Path, index: int = 0) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(lock_file), str(index)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def kill_9(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)


def test_a_second_process_is_refused_naming_the_holder_and_takes_over_after_kill_9(tmp_path: Path):
    lock_file = tmp_path / "some.lock"
    holder = start_holder(lock_file)
    try:
        host = socket.gethostname()
        with pytest.raises(
            LockHeldError, match=rf"^busy \(pid {holder.pid} on {host} since 20\d\d-\d\d-\d\dT[\d:]+Z; "
        ):
            with held_lock(lock_file, "busy"):
                pass
    finally:
        kill_9(holder)
    # The kernel dropped the killed holder's lock; its record is overwritten by the new holder.
    with held_lock(lock_file, "busy"):
        assert lock_file.read_bytes().split()[0] == str(os.getpid()).encode()


def test_ranges_of_one_lock_file_are_independent(tmp_path: Path):
    lock_file = tmp_path / "writers.lock"
    holder = start_holder(lock_file, index=3)
    try:
        with held_lock(lock_file, "range 2", index=2):  # another range: free
            pass
        with pytest.raises(LockHeldError, match=rf"range 3 \(pid {holder.pid} "):
            with held_lock(lock_file, "range 3", index=3):
                pass
    finally:
        kill_9(holder)


def test_this_process_is_refused_a_lock_it_holds_and_another_thread_waits_for_it(tmp_path: Path):
    lock_file = tmp_path / "a.lock"
    order = []
    with held_lock(lock_file, "first"):
        with pytest.raises(LockHeldError, match=r"second \(held by this process; lock file "):
            with held_lock(lock_file, "second"):
                pass

        def waiter() -> None:
            with held_lock(lock_file, "waiting", wait=True):
                order.append("waiter")

        thread = threading.Thread(target=waiter)
        thread.start()
        time.sleep(0.2)
        order.append("holder done")
    thread.join(10)
    assert order == ["holder done", "waiter"]


def test_run_folder_lock_creates_the_folder_and_names_an_unusable_one(tmp_path: Path):
    with run_folder_lock(tmp_path / "new" / "run", "training"):
        assert (tmp_path / "new" / "run" / RUN_LOCK_NAME).is_file()
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OSError, match=rf"cannot create training: .*{blocker / 'run'}"):
        with run_folder_lock(blocker / "run", "training"):
            pass


def test_a_run_folder_lock_whose_block_fails_leaves_no_folder_it_made(tmp_path: Path):
    with pytest.raises(ValueError, match="bad input"):
        with run_folder_lock(tmp_path / "a" / "b" / "run", "training"):
            raise ValueError("bad input")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "kept").mkdir()
    with pytest.raises(ValueError, match="bad input"):
        with run_folder_lock(tmp_path / "kept", "training"):
            raise ValueError("bad input")
    assert [p.name for p in (tmp_path / "kept").iterdir()] == [RUN_LOCK_NAME]


def test_a_second_training_into_one_run_folder_is_refused_and_the_first_goes_on(tmp_path: Path, capsys):
    dataset = make_dataset(tmp_path / "data", sequences=1)
    run_dir = tmp_path / "run"
    first = subprocess.Popen(cli_args(dataset, run_dir, "schedule.epochs=100"), stderr=subprocess.PIPE, text=True)
    try:
        wait_for_step(first, run_dir, 1)
        # The second `yolopose train` (in this process: its imports are done) is refused before it builds anything.
        assert main(cli_args(dataset, run_dir, "schedule.epochs=100")[3:]) == 2
        err = capsys.readouterr().err
        assert re.fullmatch(
            rf"yolopose: error: {run_dir} is in use by another training \(pid {first.pid} on {socket.gethostname()} "
            rf"since [\dT:-]+Z; lock file {run_dir / RUN_LOCK_NAME}\)\n",
            err,
        ), err
        # The first run is unaffected: it goes on stepping, one record per step.
        wait_for_step(first, run_dir, max(train_losses(run_dir)) + 1)
        steps = sorted(train_losses(run_dir))
        assert steps == list(range(1, len(steps) + 1))
    finally:
        kill_9(first)
    # A run folder whose training was killed is free again: the same command runs (resuming last.pt if one was saved).
    overrides = [*TINY, f"data.sources.0.path={dataset}", f"run.dir={run_dir}", "schedule.max_steps=1"]
    assert train(load_train_config(SMALL, overrides)).progress.step >= 1


def test_a_study_part_in_progress_refuses_a_second_process(tmp_path: Path):
    from pipelines.study import PartSkipped, Study, StudyConfig, run_study

    def run_part(config: StudyConfig, out: Path, name: str) -> dict:
        raise PartSkipped("not reached")

    study = Study("lock_test", "a study of one part", StudyConfig, lambda c: ["only"], lambda c, o: None, run_part,
                  lambda c, o, m, missing: [])  # fmt: skip
    out = tmp_path / "study"
    out.mkdir()
    holder = start_holder(out / PARTS_LOCK_NAME, index=0)
    try:
        with pytest.raises(LockHeldError, match=rf"part only of {out} is being run \(pid {holder.pid} "):
            run_study(study, StudyConfig(out=str(out)), out, part=0)
    finally:
        kill_9(holder)
    run_study(study, StudyConfig(out=str(out)), out, part=0)  # the killed holder's part runs (and skips) here
