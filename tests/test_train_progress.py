"""What a person watching a training run sees: lines in a log file, a bar on a terminal, resume and finish notes.

Real trainings of the tiny test model (tests/test_train.py) on real generated shards; stderr under pytest is not a
terminal, so the runs print the non-interactive lines.
"""

import io

import pytest

from tests.test_train import SMALL, TINY, make_dataset
from yolopose import progress as progress_module
from yolopose.cli import main
from yolopose.progress import progress_over
from yolopose.train.logger import TrainingProgress


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("progress") / "shards", sequences=1, frames=4)


def _train(dataset, run_dir, *extra):
    return main(["train", str(SMALL), *TINY, f"data.sources.0.path={dataset}", f"run.dir={run_dir}",
                 "run.progress=true", f"val.data.sources=[{{path: {dataset}}}]", *extra])  # fmt: skip


def test_a_run_in_a_log_file_prints_epochs_evaluations_resume_and_finish(dataset, tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert _train(dataset, run_dir, "schedule.epochs=1", "schedule.eval_every=1") == 0
    out, err = capsys.readouterr()
    # 4 frames / batch 2 = 2 steps per epoch; epochs count from 1 in every line.
    assert "epoch 1/1 done, step 2: mean loss" in err
    assert "eval after epoch 1/1: AUC ADD-S" in err
    assert "\r" not in err  # no bar fragments in a log file
    assert out.strip().startswith(f"finished after epoch 1/1, step 2; checkpoints in {run_dir}")

    assert _train(dataset, run_dir, "schedule.epochs=2", "schedule.eval_every=1") == 0
    out, err = capsys.readouterr()
    assert f"resuming {run_dir / 'last.pt'} from step 2 (epoch 2/2, batch 0/2)" in err
    assert "epoch 2/2 done, step 4" in err and "eval after epoch 2/2" in err
    assert "finished after epoch 2/2, step 4" in out

    assert _train(dataset, run_dir, "schedule.epochs=2", "schedule.eval_every=1") == 0
    out, err = capsys.readouterr()
    assert f"{run_dir} already finished (2 of 2 epochs done, step 4): nothing to do; raise schedule.epochs" in err
    assert "eval after" not in err and "finished after epoch 2/2, step 4" in out


def test_an_interactive_terminal_gets_a_bar_numbered_like_the_lines():
    stream = io.StringIO()
    progress = TrainingProgress(3, stream=stream, interactive=True)
    progress.start_epoch(0, batches=2)
    progress.step(1, 1, {"loss": 0.5, "images_per_s": 10.0})
    progress.step(2, 2, None)
    progress.end_epoch(2, 0.5)
    text = stream.getvalue()
    assert "epoch 1/3" in text and "2/2" in text and "loss=0.5000" in text
    assert "done" not in text  # the bar is the epoch's record on a terminal


def test_progress_off_prints_nothing():
    stream = io.StringIO()
    progress = TrainingProgress(3, enabled=False, stream=stream, interactive=False)
    progress.start_epoch(0, batches=2)
    progress.step(1, 1, {"loss": 0.5, "images_per_s": 10.0})
    progress.end_epoch(1, 0.5)
    progress.message("eval")
    assert stream.getvalue() == ""


def test_a_long_loop_in_a_log_file_prints_lines_and_its_end(monkeypatch):
    monkeypatch.setattr(progress_module, "LINE_INTERVAL_S", 0.0)  # a line at every item
    stream = io.StringIO()
    assert list(progress_over(range(3), 3, "evaluate: batches", stream=stream, interactive=False)) == [0, 1, 2]
    lines = stream.getvalue().splitlines()
    assert [line.split(" (")[0] for line in lines[:3]] == [f"evaluate: batches {i}/3" for i in (1, 2, 3)]
    assert lines[3].startswith("evaluate: batches 3/3 done in") and "\r" not in stream.getvalue()
    bar = io.StringIO()
    assert list(progress_over(iter("ab"), 2, "predict: images", stream=bar, interactive=True)) == ["a", "b"]
    assert "predict: images" in bar.getvalue() and "2/2" in bar.getvalue()


def test_a_missing_dataset_names_the_override_and_the_command_that_makes_one(dataset, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the cpu config's data/train and data/test do not exist here
    assert main(["train", "cpu", f"run.dir={tmp_path / 'run'}"]) == 2
    err = capsys.readouterr().err
    assert "data.sources.0.path: data/train does not exist: give data.sources.0.path=DIR" in err
    assert "`datagen generate DIR --sequences 8`" in err and len(err.strip().splitlines()) == 1
    bad_val = [f"data.sources.0.path={dataset}", "loader.batch_size=2", f"val.data.sources.0.path={tmp_path}"]
    assert main(["train", "cpu", *bad_val]) == 2
    assert f"val.data.sources.0.path: {tmp_path} is not a dataset (no manifest.json)" in capsys.readouterr().err
    assert not (tmp_path / "run").exists() and not (tmp_path / "runs").exists()
