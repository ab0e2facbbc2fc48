"""`yolopose evaluate RESULTS.csv DATA`: what the data cannot score is refused (one line naming the CSV line, exit 2,
nothing written) or, with --ignore-unknown-rows, counted in the output; a CSV that matches no frame is an error."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_shards import make_dataset, make_object_set_meta

from datagen.format.shards import DatasetReader
from yolopose.cli import main
from yolopose.evaluate.bop_results import BOP19_HEADER

IDENTITY = "1 0 0 0 1 0 0 0 1"


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two shards of box objects (ids 1, 2, 5): scene 0 images 0-2, scene 1 images 0-1."""
    root = tmp_path_factory.mktemp("refusals") / "data"
    make_dataset(root, make_object_set_meta(), shard_frames=(3, 2))
    return root


def ground_truth_rows(data: Path) -> list[str]:
    """Every instance of the data as a results row (t in mm): a CSV that scores 100."""
    reader = DatasetReader(data)
    rows = []
    for i in range(len(reader)):
        scene_id, im_id, _, labels = reader.labels(i)
        for k in range(len(labels)):
            R = " ".join(f"{v:.9g}" for v in labels.R[k].reshape(9))  # noqa: N806
            t = " ".join(f"{v * 1000:.9g}" for v in labels.t[k])
            rows.append(f"{scene_id},{im_id},{labels.obj_id[k]},0.9,{R},{t},0.05")
    return rows


def write_csv(path: Path, rows: list[str]) -> Path:
    path.write_text("\n".join([BOP19_HEADER, *rows]) + "\n")
    return path


def evaluate(csv: Path, data: Path, out: Path, *flags: str) -> int:
    return main(["evaluate", str(csv), str(data), "--out", str(out), "--score-threshold", "0.0", *flags])


def assert_refused(code: int, err: str, fragment: str, out: Path) -> None:
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and fragment in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    ("row", "message"),
    [
        (f"7,0,1,0.5,{IDENTITY},0 0 500,0.05", "scene_id 7, im_id 0 is not an image of"),
        (f"0,9,1,0.5,{IDENTITY},0 0 500,0.05", "scene_id 0, im_id 9 is not an image of"),
        (f"0,1,99,0.5,{IDENTITY},0 0 500,0.05", "object ids [99] are not in the object set of"),
        (f"0,1,1,nan,{IDENTITY},0 0 500,0.05", "score must be a finite number"),
        ("0,1,1,0.5,nan 0 0 0 1 0 0 0 1,0 0 500,0.05", "R must be finite"),
        (f"0,1,1,0.5,{IDENTITY},0 nan 500,0.05", "t must be finite"),
        ("0,1,1,0.5,2 0 0 0 2 0 0 0 2,0 0 500,0.05", "R is not a rotation"),
        (f"0,1,1,0.5,{IDENTITY},0 0 500,-5", "time must be seconds >= 0 or -1 (unknown), got '-5'"),
    ],
)
def test_a_row_the_data_cannot_score_is_refused_with_its_line(
    data: Path, tmp_path: Path, capsys: pytest.CaptureFixture, row: str, message: str
) -> None:
    """The good rows first, the bad row last: the message names its line."""
    good = ground_truth_rows(data)
    csv = write_csv(tmp_path / "bad.csv", [*good, row])
    out = tmp_path / "out"
    code = evaluate(csv, data, out)
    assert_refused(code, capsys.readouterr().err, f"bad.csv:{len(good) + 2}: {message}", out)


def test_unknown_rows_are_counted_when_asked(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    good = ground_truth_rows(data)
    unknown = [f"7,0,1,0.5,{IDENTITY},0 0 500,0.05", f"7,1,1,0.5,{IDENTITY},0 0 500,0.05"]
    unknown.append(f"0,1,99,0.5,{IDENTITY},0 0 500,0.05")
    csv = write_csv(tmp_path / "extra.csv", [*good, *unknown])
    assert evaluate(csv, data, tmp_path / "out", "--ignore-unknown-rows") == 0
    printed = capsys.readouterr().out
    assert "ignored 3 rows: 2 rows of 2 images not in" in printed
    assert "1 rows of object ids [99] not in its object set" in printed
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["class_mean"]["auc_adds"] > 99.9  # the known rows are scored as without the others


def test_unknown_time_is_accepted(data: Path, tmp_path: Path) -> None:
    rows = [row.rsplit(",", 1)[0] + ",-1" for row in ground_truth_rows(data)]
    assert evaluate(write_csv(tmp_path / "untimed.csv", rows), data, tmp_path / "out") == 0


@pytest.mark.parametrize("flags", [(), ("--ignore-unknown-rows",)])
def test_a_csv_that_matches_no_frame_is_always_an_error(data: Path, tmp_path: Path, flags: tuple[str, ...]) -> None:
    """In a real process: rows of another dataset only (or none at all) would score AUC 0 without a word."""
    out = tmp_path / "out"
    for name, rows in (("other.csv", [f"7,0,1,0.5,{IDENTITY},0 0 500,0.05"]), ("empty.csv", [])):
        csv = write_csv(tmp_path / name, rows)
        command = [sys.executable, "-m", "yolopose.cli", "evaluate", str(csv), str(data), "--out", str(out), *flags]
        result = subprocess.run(command, capture_output=True, text=True, timeout=300)
        fragment = "no row is of one of the 5 evaluated frames of" if flags or not rows else "is not an image of"
        assert_refused(result.returncode, result.stderr, f"{name}", out)
        assert fragment in result.stderr, result.stderr
