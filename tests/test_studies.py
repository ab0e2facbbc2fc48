"""The study pipelines at a tiny scale, as real code paths: outputs, --part, resume, aggregate, errors.

Datasize: 1- and 2-sequence subsets of one-frame generated sequences at 64 x 48, one training step each, tested on
two 2-frame sequences (two scenes: the intervals have two units to resample). RotEst vs
EPnP: the controlled part on two real YCB-V meshes with a 5-step RotEst, and the model part on the datasize
study's checkpoint and test shards. Keypoint ablation: BB-8 and IBB-32 models of one training step on one
two-frame sequence, tested on two one-frame sequences; the query analysis on its IBB-32 model.
"""

import ast
import csv
import importlib.util
import io
import json
from pathlib import Path

import numpy as np
import pytest
import tomllib
import yaml
from scipy.spatial.transform import Rotation

from pipelines import datasize, keypoint_ablation, query_analysis, rotest_vs_epnp
from pipelines.studies import STUDIES
from pipelines.study import PARTS_DIR, load_study_config
from tests.test_train import TINY
from yolopose.pose_recovery import RansacConfig, epnp_poses, method_poses

ROOT = Path(__file__).resolve().parents[1]


def write_config(path: Path, tree: dict) -> Path:
    path.write_text(yaml.safe_dump(tree), encoding="utf-8")
    return path


def datasize_tree() -> dict:
    return {
        "base_config": "small",
        "train_overrides": [*TINY, "schedule.epochs=1", "schedule.lr_drop_epochs=[5]", "schedule.eval_every=0"],
        "subsets": [1, 2],
        "generated": {
            "obj_ids": [2, 3],  # non-symmetric only: every prediction of the 1-step model feeds rotest_vs_epnp
            "width": 64,
            "height": 48,
            "frames_per_sequence": 1,
            "test_sequences": 2,
            "test_frames_per_sequence": 2,
            "synthetic_images": 2,
        },  # fmt: skip
        "score_threshold": 0.0,
        "torch_threads": 1,
    }


@pytest.fixture(scope="module")
def datasize_run(tmp_path_factory) -> dict:
    """One part first (as a job-array task), then aggregate, then the whole study (which must skip that part)."""
    root = tmp_path_factory.mktemp("datasize")
    config = write_config(root / "tiny.yaml", datasize_tree())
    out = root / "out"
    logs = {}
    assert datasize.main(["run", str(config), "--out", str(out), "--part", "1"]) == 0
    logs["part_only"] = sorted(p.name for p in (out / PARTS_DIR).iterdir() if (p / "metrics.json").is_file())
    assert datasize.main(["aggregate", str(config), "--out", str(out)]) == 0
    logs["partial_report"] = (out / "report.md").read_text()
    return {"config": config, "out": out, "logs": logs}


def test_datasize_part_runs_one_subset_and_aggregate_collects_what_finished(datasize_run):
    assert datasize_run["logs"]["part_only"] == ["seq002"]
    assert "Unfinished parts (not in the figure): seq001" in datasize_run["logs"]["partial_report"]


def test_datasize_full_run_skips_finished_parts_and_writes_the_figure_table_report(datasize_run, capsys):
    config, out = datasize_run["config"], datasize_run["out"]
    assert datasize.main(["run", str(config), "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert "skip part seq002: done" in log and "run part seq001" in log
    assert "skip data train: done" in log
    for name in ("figure.png", "table.md", "table.csv", "report.md", "parts_metrics.json"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "parts_metrics.json").read_text())
    assert sorted(metrics) == ["seq001", "seq002"]
    small, large = metrics["seq001"], metrics["seq002"]
    assert set(large["scene_ids"]) > set(small["scene_ids"]), "the subsets are nested"
    assert small["synthetic_frames"] == large["synthetic_frames"] == 2
    assert all(0 <= m["auc_adds"] <= 100 and m["cardinality_error"] >= 0 for m in metrics.values())
    # Every model is also scored on the first subset's frames, which both trained on (1 sequence of 1 frame).
    assert small["seen_images"] == large["seen_images"] == 1
    assert all(0 <= m["seen_auc_adds"] <= 100 for m in metrics.values())
    rows = (out / "table.csv").read_text().splitlines()
    assert rows[0].startswith("sequences,real_frames,synthetic_frames,auc_adds") and len(rows) == 3
    report = (out / "report.md").read_text()
    assert "Unfinished" not in report and "On the first subset's 1 training frames" in report
    assert small["test_images"] == 4 and small["test_scenes"] == 2  # test_frames_per_sequence, not the training's 1
    assert "| AUC ADD-S | AUC ADD-S 95% CI | AUC ADD(-S) | AUC ADD(-S) 95% CI | CE | CE 95% CI |" in report
    assert "95% intervals over the 2 test scenes, from 1 to 2 sequences: AUC ADD-S [" in report
    table = list(csv.DictReader(io.StringIO((out / "table.csv").read_text())))
    for row, name in zip(table, ("seq001", "seq002"), strict=True):
        # The part's own evaluation files: the table's interval is metrics.json's, around its point estimate.
        evaluation = json.loads((out / PARTS_DIR / name / "eval" / "metrics.json").read_text())
        assert evaluation["intervals"]["scenes"] == 2
        for key, digits in (("auc_adds", 1), ("auc_add_s", 1), ("cardinality_error", 2)):
            interval = evaluation["intervals"][key]
            assert interval["low"] - 1e-9 <= interval["estimate"] <= interval["high"] + 1e-9, (name, key)
            assert float(row[key]) == pytest.approx(interval["estimate"])
            assert row[f"{key}_ci"] == f"[{interval['low']:.{digits}f}, {interval['high']:.{digits}f}]"
            assert metrics[name]["intervals"][key] == [interval["low"], interval["high"]]


def test_datasize_resumes_inside_a_part(datasize_run, capsys):
    config, out = datasize_run["config"], datasize_run["out"]
    part = out / PARTS_DIR / "seq001"
    assert datasize.main(["run", str(config), "--out", str(out)]) == 0  # after the full run (test order)
    (part / "metrics.json").unlink()
    (part / "evaluated.json").unlink()
    capsys.readouterr()
    assert datasize.main(["run", str(config), "--out", str(out), "--part", "0"]) == 0
    log = capsys.readouterr().out
    assert "skip training seq001: done" in log and "run eval seq001" in log and (part / "metrics.json").is_file()


def test_datasize_errors_are_one_line(datasize_run, tmp_path, capsys):
    bad = write_config(tmp_path / "bad.yaml", {**datasize_tree(), "subsets": [4, 2]})
    assert datasize.main(["run", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "subsets" in err and "ascending" in err
    zero = write_config(tmp_path / "zero.yaml", {**datasize_tree(), "generated": {"test_frames_per_sequence": 0}})
    assert datasize.main(["run", str(zero), "--out", str(tmp_path / "z")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "generated.test_frames_per_sequence" in err
    assert datasize.main(["run", str(datasize_run["config"]), "--out", str(tmp_path / "y"), "--part", "7"]) == 2
    assert "--part 7 is not in 0..1" in capsys.readouterr().err
    other = write_config(tmp_path / "other.yaml", {**datasize_tree(), "score_threshold": 0.5})
    for command in ("run", "aggregate"):
        assert datasize.main([command, str(other), "--out", str(datasize_run["out"])]) == 1
        assert "holds results of another datasize config" in capsys.readouterr().err
    # The thread count is how the results were computed, not which: aggregating with another is the same study.
    threads = ["aggregate", str(datasize_run["config"]), "--out", str(datasize_run["out"]), "torch_threads=2"]
    assert datasize.main(threads) == 0


def test_parts_lists_the_job_array_indices(capsys):
    assert datasize.main(["parts", "smoke"]) == 0
    assert capsys.readouterr().out.splitlines() == ["0\tseq004", "1\tseq008", "2\tseq012", "3\tseq016", "4\tseq020"]


@pytest.mark.parametrize("study", [datasize, keypoint_ablation])
def test_smoke_configs_test_on_many_short_sequences_and_the_test_length_defaults_to_the_training_length(study):
    config_cls, name = study.STUDY.config_cls, study.NAME
    smoke = load_study_config(config_cls, "smoke", name).generated
    assert (smoke.test_sequences, smoke.test_frames, smoke.frames_per_sequence) == (32, 4, 10)
    default = load_study_config(config_cls, "smoke", name, ["generated.test_frames_per_sequence=null"]).generated
    assert default.test_frames == default.frames_per_sequence == 10


def test_error_bins_match_the_papers_figure():
    errors = np.array([0.0, 1.99, 2.0, 19.99, 20.0, 100.0])
    assert rotest_vs_epnp.bin_index(errors, 2.0, 20.0).tolist() == [0, 0, 1, 9, 10, 10]
    assert rotest_vs_epnp.bin_labels(2.0, 20.0) == list(rotest_vs_epnp.PAPER_BINS)


@pytest.mark.parametrize("ransac", [RansacConfig(), None])
def test_epnp_recovers_the_pose_of_exact_keypoints(ransac):
    K = np.array([[1066.8, 0, 313.0], [0, 1067.5, 241.3], [0, 0, 1]])
    points = np.random.default_rng(0).uniform(-0.05, 0.05, (2, 32, 3))
    R = Rotation.random(2, random_state=1).as_matrix()
    t = np.array([[0.05, -0.02, 0.8], [-0.1, 0.05, 1.1]])
    image = np.einsum("nij,nkj->nki", R, points) + t[:, None]
    image = (image @ K.T)[..., :2] / (image @ K.T)[..., 2:]
    R_hat, t_hat = epnp_poses(points, image, K, ransac)
    assert np.allclose(R_hat, R, atol=1e-5) and np.allclose(t_hat, t, atol=1e-5)
    poses = method_poses((R, t), (R_hat, t_hat))
    assert list(poses) == ["heads", "epnp", "epnp_r_head_t"] and poses["epnp_r_head_t"] == (R_hat, t)


def test_a_study_imports_another_only_to_consume_its_declared_parts():
    """The table holds every study of the console scripts, and a study imports exactly the studies it declares in
    `consumes` (query_analysis: keypoint_ablation), so the table shows every dependency between studies."""
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["scripts"]
    study_modules = {target.split(":")[0] for name, target in scripts.items() if name.startswith("yolopose-study-")}
    assert study_modules == {f"pipelines.{name}" for name in STUDIES}
    for name, study in STUDIES.items():
        tree = ast.parse(Path(importlib.util.find_spec(f"pipelines.{name}").origin).read_text(encoding="utf-8"))
        imported = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                imported |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                imported |= {node.module, *(f"{node.module}.{alias.name}" for alias in node.names)}
        assert imported & (study_modules - {f"pipelines.{name}"}) == {f"pipelines.{s.name}" for s in study.consumes}
    assert [s.name for s in STUDIES["query_analysis"].consumes] == ["keypoint_ablation"]


def test_rotest_vs_epnp_both_parts(datasize_run, ycbv_models_dir, tmp_path, capsys):
    data_dir = datasize_run["out"] / "data" / "test"
    checkpoint = datasize_run["out"] / PARTS_DIR / "seq002" / "run" / "last.pt"
    tree = {
        "models_dir": str(ycbv_models_dir),
        "controlled": {"obj_ids": [1, 2], "test_samples": 40, "seed": 3,
                       "rotest": {"hidden_dim": 32, "layers": 2, "steps": 5, "batch_size": 16, "threads": 1}},
        "model": {"checkpoint": str(checkpoint), "data_dir": str(data_dir), "score_threshold": 0.0, "device": "cpu"},
    }  # fmt: skip
    config = write_config(tmp_path / "tiny.yaml", tree)
    out = tmp_path / "out"
    assert rotest_vs_epnp.main(["run", str(config), "--out", str(out), "--part", "0"]) == 0
    assert not (out / PARTS_DIR / "model").exists()
    assert rotest_vs_epnp.main(["run", str(config), "--out", str(out)]) == 0
    assert "skip part controlled: done" in capsys.readouterr().out
    for name in ("figure_controlled.png", "table_controlled.md", "figure_model.png", "table_model.csv", "report.md"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "parts_metrics.json").read_text())
    controlled = metrics["controlled"]
    assert controlled["instances"] == 40 and controlled["bins"][-1]["bin"] == "all"
    assert sum(b["count"] for b in controlled["bins"][:-1]) == 40
    assert {"rotest_add", "epnp_adds", "epnp_own_t_add"} <= set(controlled["bins"][-1])
    assert {"rotest_add", "epnp_add", "epnp_r_head_t_adds"} <= set(metrics["model"]["bins"][-1])
    assert "paper EPnP ADD" in (out / "table_controlled.md").read_text()


def test_rotest_vs_epnp_skips_the_controlled_part_without_meshes(tmp_path, capsys):
    tree = {"models_dir": str(tmp_path / "absent"), "controlled": {"test_samples": 10}}
    config = write_config(tmp_path / "c.yaml", tree)
    assert rotest_vs_epnp.main(["run", str(config), "--out", str(tmp_path / "out"), "--part", "0"]) == 0
    assert f"skip part controlled: no BOP models at {tmp_path / 'absent'}" in capsys.readouterr().out


TINY_TRAINING = [*TINY, "schedule.epochs=1", "schedule.lr_drop_epochs=[5]", "schedule.eval_every=0"]
QUERIES = 6  # fewer panels and EPnP calls than the default 20


@pytest.fixture(scope="module")
def ablation_run(tmp_path_factory) -> dict:
    """The IBB-32 part alone (a job-array task), then the query analysis on it, then the whole ablation."""
    root = tmp_path_factory.mktemp("ablation")
    tree = {
        "base_config": "small",
        "train_overrides": [*TINY_TRAINING, f"model.num_queries={QUERIES}"],
        "representations": ["bb8", "ibb32"],
        "generated": {"obj_ids": [1, 2, 3], "width": 64, "height": 48, "frames_per_sequence": 2,
                      "train_sequences": 1, "test_sequences": 2, "test_frames_per_sequence": 1},
        "eval_device": "cpu",
        "torch_threads": 1,
    }  # fmt: skip
    config = write_config(root / "ablation.yaml", tree)
    out = root / "out"
    assert keypoint_ablation.main(["run", str(config), "--out", str(out), "--part", "1"]) == 0
    part_only = sorted(p.name for p in (out / PARTS_DIR).iterdir())
    query_tree = {"keypoint_ablation": {"config": str(config), "out": str(out)}, "score_threshold": 0.0,
                  "attention_examples": 2, "device": "cpu", "torch_threads": 1}  # fmt: skip
    query_config = write_config(root / "queries.yaml", query_tree)
    return {"config": config, "out": out, "part_only": part_only, "query_config": query_config, "root": root}


def test_keypoint_ablation_trains_one_model_per_representation_and_writes_the_papers_table(ablation_run, capsys):
    config, out = ablation_run["config"], ablation_run["out"]
    assert ablation_run["part_only"] == ["ibb32"]
    assert keypoint_ablation.main(["run", str(config), "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert "skip part ibb32: done" in log and "run training bb8" in log
    for name in ("table.md", "table.csv", "figure.png", "report.md", "parts_metrics.json"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "parts_metrics.json").read_text())
    assert sorted(metrics) == ["bb8", "ibb32"]
    assert [metrics[r]["keypoints"] for r in ("bb8", "ibb32")] == [8, 32]
    for part in metrics.values():
        assert set(part["methods"]) == {"epnp", "epnp_r_head_t", "heads"}
        assert part["test_images"] == 2 and part["epnp_candidates"] == 2 * QUERIES  # every query of every image
        for method in part["methods"].values():
            assert 0 <= method["acc_add_s_01d"] <= 100 and 0 <= method["auc_add_s"] <= 100
    train_config = json.loads((out / PARTS_DIR / "bb8" / "trained.json").read_text())["overrides"]
    assert "model.keypoints=bb8" in train_config
    rows = (out / "table.csv").read_text().splitlines()
    assert rows[0].split(",")[:3] == ["method", "acc_add_s_01d", "auc_add_s"] and len(rows) == 6
    assert rows[1].startswith("FPS-8 + EPnP,,,")  # not a part of this config: no numbers
    assert rows[2].startswith("BB-8 + EPnP,") and rows[2].endswith(",31.5,55.7")
    assert rows[5].startswith("IBB-32 + heads for R and t,") and rows[5].endswith(",65.0,82.6")
    report = (out / "report.md").read_text()
    assert "![figure](figure.png)" in report and "| IBB-32 + EPnP for R; head for t |" in report
    assert "| AUC of ADD(-S) | AUC of ADD(-S) 95% CI | AUC of ADD-S | AUC of ADD-S 95% CI |" in report
    assert "over the 2 test scenes" in report
    table = {row["method"]: row for row in csv.DictReader(io.StringIO((out / "table.csv").read_text()))}
    assert table["FPS-8 + EPnP"]["auc_add_s_ci"] == ""  # no evaluation: no interval
    for representation, method, *_ in keypoint_ablation.PAPER_ROWS[1:]:
        row = table[keypoint_ablation.row_title(representation, method)]
        # Each method's own evaluation files: the table's interval is metrics.json's, around its point estimate.
        evaluation = json.loads((out / PARTS_DIR / representation / f"eval_{method}" / "metrics.json").read_text())
        assert evaluation["intervals"]["scenes"] == 2
        for key in ("auc_add_s", "auc_adds"):
            interval = evaluation["intervals"][key]
            assert interval["low"] - 1e-9 <= interval["estimate"] <= interval["high"] + 1e-9, (row["method"], key)
            assert float(row[key]) == pytest.approx(interval["estimate"])
            assert row[f"{key}_ci"] == f"[{interval['low']:.1f}, {interval['high']:.1f}]"


def test_query_analysis_reuses_the_ablations_model_and_draws_the_papers_figures(ablation_run, capsys):
    out = ablation_run["root"] / "queries"
    assert query_analysis.main(["run", str(ablation_run["query_config"]), "--out", str(out)]) == 0
    assert "skip part ibb32: done" in capsys.readouterr().out
    for name in ("class_vs_query.png", "patch_vs_query.png", "query_centres.png", "attention.png", "report.md"):
        assert (out / name).stat().st_size > 1000, name
    record = json.loads((out / "parts_metrics.json").read_text())["queries"]
    assert record["checkpoint"] == str(ablation_run["out"] / PARTS_DIR / "ibb32" / "run" / "last.pt")
    assert record["images"] == 2 and record["detections"] == 2 * QUERIES  # threshold 0: every query detects
    classes, cells = np.array(record["class_vs_query"]), np.array(record["cell_vs_query"])
    assert classes.shape == (3, QUERIES) and cells.shape == (16, QUERIES)
    np.testing.assert_allclose(classes.sum(0), 1.0, atol=1e-3)
    np.testing.assert_allclose(cells.sum(0), 1.0, atol=1e-3)
    assert record["detections_per_query"] == [2] * QUERIES and record["ground_truth_instances"] > 0


def test_query_statistics_are_per_query_distributions():
    centres = np.array([[0.1, 0.1], [0.99, 0.0], [0.5, 0.74], [1.0, 1.0]])
    assert query_analysis.cell_index(centres, 4).tolist() == [0, 3, 10, 15]
    shares = query_analysis.query_distribution(np.array([0, 1, 1, 2]), np.array([0, 0, 0, 2]), 3, 4)
    assert shares[:, 0].tolist() == pytest.approx([1 / 3, 2 / 3, 0]) and shares[:, 1].tolist() == [0, 0, 0]
    assert shares[:, 2].tolist() == [0, 0, 1]


def test_query_analysis_needs_exactly_one_model_source(tmp_path, capsys):
    config = write_config(tmp_path / "q.yaml", {"checkpoint": "x.pt"})
    assert query_analysis.main(["run", str(config), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "either checkpoint and data_dir, or keypoint_ablation" in err
    assert not (tmp_path / "out").exists()
