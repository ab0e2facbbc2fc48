"""The `datagen` CLI in real subprocesses: generate / verify / info / preview, SIGKILL + resume, and bad input."""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest
from test_generate import assert_same_dataset, leftovers, manifest_shards

from datagen.cli import build_parser
from datagen.format.shards import init_dataset
from datagen.format.verify import verify_dataset
from datagen.workers import usable_cores, worker_count

BACKEND = "egl"
# 3 built-in objects, 160x120 (intrinsics scaled), one sequence per shard.
TINY = ["--objects", "builtin", "--obj-ids", "1,2,5", "--width", "160", "--height", "120", "--seed", "3",
        "--backend", BACKEND, "--sequences-per-shard", "1", "--no-progress"]  # fmt: skip
SMALL = [*TINY, "--sequences", "2", "--frames-per-sequence", "3"]
# Enough shards that a kill after the first commit lands in the middle of the run.
KILLABLE_SHARDS = 16
KILLABLE = [*TINY, "--sequences", str(KILLABLE_SHARDS), "--frames-per-sequence", "6"]


def datagen(*args: str | Path, timeout: float = 110) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "datagen.cli", *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def assert_one_line_error(result: subprocess.CompletedProcess) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("datagen: error: "), result.stderr
    assert "Traceback" not in result.stderr


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cli") / "small"
    result = datagen("generate", root, *SMALL)
    assert result.returncode == 0, result.stderr
    assert "2 shard(s), 6 frames" in result.stdout
    return root


@pytest.fixture(scope="module")
def killable_reference(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cli") / "reference"
    result = datagen("generate", root, *KILLABLE)
    assert result.returncode == 0, result.stderr
    return root


def test_console_script_is_installed():
    script = shutil.which("datagen")
    assert script, "run `pip install -e . --no-deps` to install the datagen console script"
    result = subprocess.run([script, "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0
    for command in ("generate", "verify", "info", "preview", "import-bop", "export-bop"):
        assert command in result.stdout


def test_verify_info_preview(small: Path, tmp_path: Path):
    verify = datagen("verify", small)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert "ok" in verify.stdout

    info = datagen("info", small)
    assert info.returncode == 0, info.stderr
    assert info.stdout.strip()
    assert datagen("info", small, "--json").returncode == 0

    sheet = tmp_path / "sheet.png"
    preview = datagen("preview", small, "--out", sheet, "--columns", "4")
    assert preview.returncode == 0, preview.stderr
    image = cv2.imread(str(sheet))
    assert image.shape == (2 * 120, 4 * 160, 3)  # 6 frames in rows of 4
    assert [p.name for p in tmp_path.iterdir()] == ["sheet.png"]


def test_preview_reads_a_shard_of_another_checksum_with_no_verify_checksums(small: Path, tmp_path: Path):
    root = tmp_path / "data"
    shutil.copytree(small, root)
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["shards"][0]["sha256"] = "0" * 64
    (root / "manifest.json").write_text(json.dumps(manifest))
    sheet = tmp_path / "sheet.png"
    refused = datagen("preview", root, "--out", sheet)
    assert_one_line_error(refused)
    assert "sha256 checksum does not match the manifest" in refused.stderr
    assert not sheet.exists()
    preview = datagen("preview", root, "--out", sheet, "--columns", "4", "--no-verify-checksums")
    assert preview.returncode == 0, preview.stderr
    assert cv2.imread(str(sheet)).shape == (2 * 120, 4 * 160, 3)


def test_yaml_config_with_flag_overrides_equals_flags_only(small: Path, tmp_path: Path):
    config = tmp_path / "gen.yaml"
    config.write_text("num_sequences: 2\nframes_per_sequence: 3\nseed: 99\nobj_ids: [1, 2, 5]\n")
    root = tmp_path / "data"
    result = datagen("generate", root, "--config", config, *TINY)  # TINY's --seed 3 overrides the file's 99
    assert result.returncode == 0, result.stderr
    assert_same_dataset(root, small)


def test_verify_names_a_corrupt_shard(small: Path, tmp_path: Path):
    root = tmp_path / "data"
    shutil.copytree(small, root)
    shard = root / "shard_000001.h5"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)
    shard.write_bytes(bytes(data))
    result = datagen("verify", root)
    assert result.returncode == 1
    assert "shard_000001.h5" in result.stdout + result.stderr
    assert "shard_000000.h5" not in result.stdout


def _wait_for_first_commit(proc: subprocess.Popen, root: Path, timeout: float = 90) -> int:
    """Poll the manifest until the running generator has committed at least one shard; returns how many."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the generator finished before it could be killed"
        try:
            committed = len(manifest_shards(root))
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            committed = 0
        if committed:
            return committed
        time.sleep(0.01)
    raise AssertionError("no shard was committed in time")


def _live_processes_in_group(pgid: int) -> list[int]:
    """Pids of the non-zombie processes of a process group (from /proc: state and pgrp follow the command name)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, _ppid, pgrp = stat.read_text().rpartition(")")[2].split()[:3]
        except OSError:
            continue
        if int(pgrp) == pgid and state != "Z":
            pids.append(int(stat.parent.name))
    return pids


def _wait_until_group_is_gone(pgid: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while _live_processes_in_group(pgid):
        assert time.monotonic() < deadline, f"processes {_live_processes_in_group(pgid)} outlived the killed driver"
        time.sleep(0.1)


def _start_and_kill(root: Path, sig: int, workers: str) -> list[str]:
    """Start `datagen generate`, send `sig` to the driver once a shard is committed; returns the command."""
    command = [sys.executable, "-m", "datagen.cli", "generate", str(root), *KILLABLE, "--workers", workers]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_for_first_commit(proc, root)
        os.kill(proc.pid, sig)  # the driver only: after a SIGKILL its workers must notice and stop by themselves
        expected = -sig if sig == signal.SIGKILL else 128 + sig  # SIGTERM unwinds to exit code 128 + 15
        assert proc.wait(timeout=30) == expected
        _wait_until_group_is_gone(proc.pid)  # no orphaned worker keeps writing into the directory
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert len(manifest_shards(root)) < KILLABLE_SHARDS, "the kill came too late to interrupt anything"
    return command


@pytest.mark.parametrize("workers", ["1", "2"])
def test_sigkill_then_rerun_equals_an_uninterrupted_run(killable_reference: Path, tmp_path: Path, workers: str):
    root = tmp_path / "data"
    command = _start_and_kill(root, signal.SIGKILL, workers)
    rerun = subprocess.run(command, capture_output=True, text=True, timeout=110)
    assert rerun.returncode == 0, rerun.stderr
    assert_same_dataset(root, killable_reference)
    assert leftovers(root) == []
    assert verify_dataset(root, progress=False) == []


def test_sigterm_stops_the_workers_and_leaves_no_temp_files(tmp_path: Path):
    root = tmp_path / "data"
    _start_and_kill(root, signal.SIGTERM, "2")
    assert leftovers(root) == [], "SIGTERM must remove the temp files of the shards in progress"
    assert verify_dataset(root, allow_partial=True, progress=False) == []  # what was written is whole


def _bad_models_dir(tmp_path: Path) -> Path:
    models = tmp_path / "models"
    models.mkdir()
    (models / "models_info.json").write_text("{not json")
    return models


def _a_file(tmp_path: Path) -> Path:
    path = tmp_path / "a_file"
    path.write_text("not a directory")
    return path


def _bad_yaml(tmp_path: Path) -> Path:
    path = tmp_path / "bad.yaml"
    path.write_text("num_sequences: [1, 2\n")
    return path


@pytest.mark.parametrize(
    "case",
    [
        "missing_models_dir",
        "malformed_models_dir",
        "unknown_obj_id",
        "negative_frames",
        "unwritable_output",
        "shard_range_outside",
        "malformed_shard_range",
        "bad_yaml",
        "unknown_yaml_field",
        "zero_width",
    ],
)
def test_bad_generate_input_is_one_line_and_writes_nothing(case: str, tmp_path: Path):
    out = tmp_path / "out"
    flags = list(SMALL)
    if case == "missing_models_dir":
        flags += ["--objects", str(tmp_path / "no_such_models")]
    elif case == "malformed_models_dir":
        flags += ["--objects", str(_bad_models_dir(tmp_path))]
    elif case == "unknown_obj_id":
        flags += ["--obj-ids", "1,99"]
    elif case == "negative_frames":
        flags += ["--frames-per-sequence", "-3"]
    elif case == "unwritable_output":
        out = _a_file(tmp_path) / "out"
    elif case == "shard_range_outside":
        flags += ["--shard-range", "5:9"]
    elif case == "malformed_shard_range":
        flags += ["--shard-range", "five"]
    elif case == "bad_yaml":
        flags += ["--config", str(_bad_yaml(tmp_path))]
    elif case == "zero_width":  # was silently the default 640
        flags += ["--width", "0"]
    elif case == "unknown_yaml_field":
        (tmp_path / "extra.yaml").write_text("num_sequences: 2\ncolour: blue\n")
        flags += ["--config", str(tmp_path / "extra.yaml")]
    assert_one_line_error(datagen("generate", out, *flags))
    assert not out.exists()
    assert not list(tmp_path.rglob("shard_*")) and not list(tmp_path.rglob("*.tmp*"))


def test_resume_with_another_config_is_refused(small: Path, tmp_path: Path):
    root = tmp_path / "data"
    shutil.copytree(small, root)
    before = {p.name: p.read_bytes() for p in root.iterdir()}
    assert_one_line_error(datagen("generate", root, *SMALL, "--seed", "4"))
    assert {p.name: p.read_bytes() for p in root.iterdir()} == before


@pytest.mark.parametrize("command", ["verify", "info", "preview"])
def test_reading_commands_reject_a_missing_dataset(command: str, tmp_path: Path):
    extra = ["--out", str(tmp_path / "sheet.png")] if command == "preview" else []
    result = datagen(command, tmp_path / "nothing", *extra)
    assert_one_line_error(result)
    assert "not a dataset directory (make one with datagen generate or datagen import-bop)" in result.stderr
    assert not (tmp_path / "sheet.png").exists()


def test_a_negative_shard_range_is_read_as_a_range(tmp_path: Path):
    """Was: argparse took `-1:2` for a flag ("expected one argument")."""
    result = datagen("generate", tmp_path / "out", *SMALL, "--shard-range", "-1:2")
    assert_one_line_error(result)
    assert "shard range -1:2 must be START:STOP with 0 <= START < STOP" in result.stderr
    assert not (tmp_path / "out").exists()


def _rerun_command(stderr: str) -> list[str]:
    """The `datagen ...` command a failed verify names (between backticks), as arguments of datagen()."""
    command = re.search(r"rerun `([^`]+)`", stderr)
    assert command, stderr
    words = shlex.split(command.group(1))
    assert words[0] == "datagen", words
    return words[1:]


def test_verify_names_the_missing_shards_of_a_job_array_and_the_command_that_completes_it(small: Path, tmp_path: Path):
    root = tmp_path / "array"
    first = datagen("generate", root, *SMALL, "--shard-range", "0:1", "--workers", "3")  # task 0 of a 2-task array
    assert first.returncode == 0, first.stderr
    assert "datagen: note: --workers 3 is more than the 1 shard(s) to write; using 1" in first.stderr
    assert "resuming" not in first.stdout and "already complete" not in first.stdout

    partial = datagen("verify", root, "--no-progress")
    assert partial.returncode == 1, partial.stdout + partial.stderr
    assert "manifest.json: shards not written yet: 1 (1 of the 2 planned)" in partial.stdout
    rerun = _rerun_command(partial.stderr)
    assert rerun == ["generate", str(root)]  # the manifest holds the config: no flags to repeat

    info = datagen("info", root)
    assert info.returncode == 0 and "shards      1 of 2 planned (" in info.stdout, info.stdout + info.stderr
    allowed = datagen("verify", root, "--no-progress", "--allow-partial")
    assert allowed.returncode == 0, allowed.stdout + allowed.stderr
    assert f"{root}: ok as a partial set (1 of 2 planned shards; missing 1)" in allowed.stdout

    again = datagen("generate", root, *SMALL, "--shard-range", "0:1")
    assert again.returncode == 0, again.stderr
    assert "already complete: nothing to do (all 1 shards in range 0:1 present)" in again.stdout

    completed = datagen(*rerun, "--no-progress")
    assert completed.returncode == 0, completed.stderr
    assert "resuming: 1 of 2 shards present" in completed.stdout
    complete = datagen("verify", root, "--no-progress")
    assert complete.returncode == 0, complete.stdout + complete.stderr
    assert f"{root}: ok (2 of 2 planned shards)" in complete.stdout
    assert_same_dataset(root, small)  # the array's two runs give the one-run dataset

    finished = datagen("generate", root, "--no-progress")
    assert finished.returncode == 0, finished.stderr
    assert "already complete: nothing to do (all 2 shards present)" in finished.stdout


def test_generate_without_flags_refuses_a_dataset_it_did_not_make(tmp_path: Path):
    root = tmp_path / "other"
    init_dataset(root, {"benchmark": True}, planned_shards=1)
    result = datagen("generate", root, "--no-progress")
    assert_one_line_error(result)
    assert "is a dataset that datagen generate did not make" in result.stderr


def test_every_option_of_every_subcommand_states_its_default():
    subcommands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    switches = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._HelpAction)
    for name, parser in subcommands.choices.items():
        for action in parser._actions:
            if not action.option_strings or isinstance(action, switches) or action.required:
                continue
            assert "(default" in (action.help or ""), f"datagen {name} {action.option_strings[0]}: {action.help!r}"
    shown = datagen("generate", "--help")
    assert shown.returncode == 0
    text = " ".join(shown.stdout.split())
    for fragment in ("number of sequences (scenes) (default: 100)", "JPEG quality 1..100 (default: 90)",
                     "(default: 640)", "store depth maps (default: no)"):  # fmt: skip
        assert fragment in text, fragment


def test_worker_count_notes_a_request_beyond_the_cores(capsys: pytest.CaptureFixture):
    cores = usable_cores()
    assert worker_count(cores + 5, 10 * cores) == cores
    assert capsys.readouterr().err == (
        f"datagen: note: --workers {cores + 5} is more than the {cores} usable CPU cores; using {cores}\n"
    )
    assert worker_count(1, 10) == 1 and worker_count(3, 0) == 1  # nothing to write: nothing to say
    assert capsys.readouterr().err == ""


def test_info_compare_gives_units(small: Path):
    result = datagen("info", small, "--compare", small)
    assert result.returncode == 0, result.stderr
    for row in ("visib_fract mean (0-1)", "occluded > 10 % (share)", "clipped pixels (share)",
                "brightness luma 0-255 p10/50/90", "cam distance m p10/50/90", "elevation deg p10/50/90",
                "upright per object (share):"):  # fmt: skip
        assert row in result.stdout, row
