"""Reads check the manifest: one flipped bit in a shard is refused by every reader (info, export-bop, evaluate,
predict, training) in one line naming the shard, unless --no-verify-checksums / data.verify_checksums: false; a
rerun of datagen generate regenerates missing, truncated and flipped shards byte for byte."""

from __future__ import annotations

import filecmp
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_shards import make_dataset, make_object_set_meta

import datagen.format.shards.manifest as manifest
from datagen.cli import main as datagen_main
from datagen.format.shards import DatasetError, DatasetReader, completed_shards
from datagen.generate import generate_dataset
from tests.test_generate import tiny_config
from tests.test_train import SMALL, TINY
from yolopose.checkpoint import atomic_save, build_checkpoint
from yolopose.cli import main as yolopose_main
from yolopose.config import load_train_config
from yolopose.model.detector import build_model
from yolopose.train.trainer import train

DAMAGED = "shard_000001.h5"
REFUSAL = f"{DAMAGED}: sha256 checksum does not match the manifest"


def flip_a_bit_of_t(path: Path) -> tuple[float, float]:
    """Flip an exponent bit of the first instance's t_z in place (same size): z becomes z / 4 or z * 4."""
    with h5py.File(path, "r") as shard:
        offset = shard["t"].id.get_offset() + 2 * 4 + 3  # little-endian float32: byte 3 holds the exponent
        before = float(shard["t"][0, 2])
    with open(path, "r+b") as stream:
        stream.seek(offset)
        byte = stream.read(1)[0]
        stream.seek(offset)
        stream.write(bytes([byte ^ 0x01]))
    with h5py.File(path, "r") as shard:
        return before, float(shard["t"][0, 2])


@pytest.fixture(scope="module")
def damaged(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two shards of box objects; shard 1 has one flipped bit in a label, which still reads without error."""
    root = tmp_path_factory.mktemp("checksums") / "data"
    make_dataset(root, make_object_set_meta(), shard_frames=(3, 2))
    before, after = flip_a_bit_of_t(root / DAMAGED)
    assert after in (before / 4, before * 4)
    return root


@pytest.fixture(scope="module")
def checkpoint(damaged: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained checkpoint of the data's objects: reading the data is refused before the model runs."""
    config = load_train_config(SMALL, [*TINY, f"data.sources.0.path={damaged}"])
    meta = make_object_set_meta()
    path = tmp_path_factory.mktemp("checkpoint") / "model.pt"
    state = build_checkpoint(model=build_model(config.model, meta), config_json=config.model_dump_json(), meta=meta)
    atomic_save(state, path)
    return path


def assert_one_line_refusal(code: int, err: str, tool: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{tool}: error: ") and REFUSAL in lines[0], err


def test_the_reader_refuses_a_flipped_bit_and_reads_it_when_told_not_to_hash(damaged: Path):
    with pytest.raises(DatasetError, match=REFUSAL):
        DatasetReader(damaged)
    assert len(DatasetReader(damaged, verify_checksums=False)) == 5


@pytest.mark.parametrize(
    "args",
    [["info", "{data}"], ["info", "--realism", "{data}"], ["export-bop", "{data}", "{out}"]],
    ids=["info", "info-realism", "export-bop"],
)
def test_datagen_readers_refuse_a_flipped_bit(damaged: Path, tmp_path: Path, capsys, args: list[str]):
    out = tmp_path / "bop"
    code = datagen_main([a.format(data=damaged, out=out) for a in args])
    assert_one_line_refusal(code, capsys.readouterr().err, "datagen")
    assert not out.exists()


def test_datagen_info_reads_a_flipped_bit_with_no_verify_checksums(damaged: Path, capsys):
    assert datagen_main(["info", "--no-verify-checksums", str(damaged)]) == 0
    assert "frames      5 in 2 sequences" in capsys.readouterr().out


def test_evaluate_and_predict_refuse_a_flipped_bit(damaged: Path, checkpoint: Path, tmp_path: Path, capsys):
    out = tmp_path / "out"
    for args in (
        ["evaluate", str(checkpoint), str(damaged), "--out", str(out), "--workers", "0"],
        ["predict", str(checkpoint), str(damaged), "--out", str(out)],
    ):
        assert_one_line_refusal(yolopose_main(args), capsys.readouterr().err, "yolopose")
        assert not out.exists()


def test_evaluating_a_results_csv_refuses_a_flipped_bit(damaged: Path, tmp_path: Path, capsys):
    csv = tmp_path / "results.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n0,0,1,0.9,1 0 0 0 1 0 0 0 1,0 0 500,0.05\n")
    code = yolopose_main(["evaluate", str(csv), str(damaged), "--out", str(tmp_path / "out")])
    assert_one_line_refusal(code, capsys.readouterr().err, "yolopose")


def test_training_refuses_a_flipped_bit_unless_the_config_says_it_was_verified(damaged: Path, tmp_path: Path):
    base = [*TINY, f"data.sources.0.path={damaged}", f"run.dir={tmp_path / 'run'}", "schedule.max_steps=1"]
    with pytest.raises(DatasetError, match=REFUSAL):
        train(load_train_config(SMALL, base))
    result = train(load_train_config(SMALL, [*base, "data.verify_checksums=false"]))
    assert result.progress.step == 1


def test_a_truncated_shard_is_refused_even_without_hashing(damaged: Path, tmp_path: Path):
    root = tmp_path / "data"
    shutil.copytree(damaged, root)
    path = root / DAMAGED
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(DatasetError, match=rf"{DAMAGED}: size is \d+ bytes, the manifest says \d+"):
        DatasetReader(root, verify_checksums=False)


def test_a_shard_is_hashed_once_per_process_and_again_after_a_change(tmp_path: Path, monkeypatch):
    written, root = tmp_path / "written", tmp_path / "copied"
    make_dataset(written, make_object_set_meta(), shard_frames=(2, 2))
    shutil.copytree(written, root)  # other files: this process has not hashed them
    hashed: list[str] = []
    real_sha256 = manifest.file_sha256
    monkeypatch.setattr(manifest, "file_sha256", lambda path: hashed.append(Path(path).name) or real_sha256(path))
    DatasetReader(written)  # the writer hashed these when it committed them
    assert hashed == []
    DatasetReader(root)
    DatasetReader(root)
    assert sorted(hashed) == ["shard_000000.h5", "shard_000001.h5"]
    flip_a_bit_of_t(root / DAMAGED)  # a write: a new modification time
    with pytest.raises(DatasetError, match=REFUSAL):
        DatasetReader(root)
    assert hashed[-1] == DAMAGED


def test_generate_rerun_regenerates_missing_truncated_and_flipped_shards(tmp_path: Path, capsys):
    config = tiny_config(num_sequences=4, sequences_per_shard=1, frames_per_sequence=1)
    untouched, repaired = tmp_path / "untouched", tmp_path / "repaired"
    generate_dataset(config, untouched, progress=False)
    shutil.copytree(untouched, repaired)
    names = [record.file for record in completed_shards(repaired).values()]
    (repaired / names[0]).unlink()
    (repaired / names[1]).write_bytes((untouched / names[1]).read_bytes()[:1000])
    flip_a_bit_of_t(repaired / names[2])

    reports: list[str] = []
    generate_dataset(config, repaired, progress=False, report=reports.append)
    damaged = [line for line in reports if line.endswith("generating it again")]
    assert damaged == [
        f"{repaired / names[0]}: listed in the manifest but the file is missing; generating it again",
        f"{repaired / names[1]}: size is 1000 bytes, the manifest says "
        f"{(untouched / names[1]).stat().st_size}; generating it again",
        f"{repaired / names[2]}: sha256 checksum does not match the manifest (corrupted or replaced file); "
        "generating it again",
    ]
    for name in [*names, "manifest.json"]:
        assert filecmp.cmp(untouched / name, repaired / name, shallow=False), name
    np.testing.assert_array_equal(DatasetReader(repaired).scene_ids, [0, 1, 2, 3])
