"""Two-process DDP on CPU (gloo) with a real `torchrun --nproc_per_node 2`.

Checks: the parameters stay identical across ranks; the logged loss of a 2 x 2 run equals that of one process with a
batch of 4 over the same images (the loss normalisation, number of target objects and class-loss mean, is global);
distributed evaluation gathers every val image; only rank 0 writes.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_train import SMALL, TINY, make_dataset, train_losses
from yolopose.config import load_train_config
from yolopose.train.trainer import train

# Dropout off (masks differ per rank by design) and the no-object weight at 1, so the class loss is a plain mean
# over queries and a mean of per-rank means equals the global mean exactly.
SAME_MATH = ["model.dropout=0.0", "model.rotest_dropout=0.0", "loss.no_object_weight=1.0", "schedule.max_steps=3"]

WORKER = """
import json, sys
from contextlib import nullcontext
import torch
import torch.distributed as dist
from datagen.format.locks import run_folder_lock
from yolopose.config import load_train_config
from yolopose.runtime import barrier, cleanup_distributed, init_distributed
from yolopose.train.trainer import Trainer

config = load_train_config(sys.argv[1], sys.argv[3:])
env = init_distributed("cpu")
# As `yolopose train` does: rank 0 holds the run folder's lock for the job.
with run_folder_lock(config.run.dir, "training") if env.is_main else nullcontext():
    trainer = Trainer(config, env)
    result = trainer.fit()
flat = torch.cat([p.detach().flatten() for p in trainer.model.module.parameters()])
gathered = [torch.zeros_like(flat) for _ in range(env.world_size)]
dist.all_gather(gathered, flat)
if env.rank == 0:
    report = {"max_param_diff": float((gathered[0] - gathered[1]).abs().max()), "world_size": env.world_size,
              "last_eval": result.last_eval, "step": result.progress.step}
    open(sys.argv[2], "w").write(json.dumps(report))
del trainer  # as `yolopose train` leaves it: the DDP wrapper released, all ranks done, then the group destroyed
barrier()
cleanup_distributed()
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("ddp") / "shards")


def run_two_processes(tmp_path: Path, overrides: list[str]) -> dict:
    """WORKER under `torchrun --nproc_per_node 2` with the small config and `overrides`; rank 0's report."""
    script, report_path = tmp_path / "worker.py", tmp_path / "report.json"
    script.write_text(WORKER)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    ddp = subprocess.run(
        [*torchrun, str(script), str(SMALL), str(report_path), *overrides],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    return json.loads(report_path.read_text())


def test_two_process_gloo_ddp_matches_one_process(dataset, tmp_path):
    common = [*TINY, *SAME_MATH, f"data.sources.0.path={dataset}", f"val.data.sources=[{{path: {dataset}}}]",
              "val.score_threshold=0.0", "schedule.eval_every=1"]  # fmt: skip
    ddp_dir, single_dir = tmp_path / "ddp", tmp_path / "single"
    report = run_two_processes(tmp_path, [*common, "loader.batch_size=4", f"run.dir={ddp_dir}"])
    assert report["world_size"] == 2 and report["step"] == 3
    assert report["max_param_diff"] == 0.0
    # Epoch 0 (2 steps of 2 x 2 images) ended with an evaluation over all 8 frames gathered from both ranks.
    assert report["last_eval"] is not None and 0.0 <= report["last_eval"]["auc_adds"] <= 100.0

    train(load_train_config(SMALL, [*common, "loader.batch_size=4", f"run.dir={single_dir}"]))  # one process
    ddp_losses, single_losses = train_losses(ddp_dir), train_losses(single_dir)
    assert sorted(ddp_losses) == sorted(single_losses) == [1, 2, 3]
    # Step 1 is before any update: the same images give the same global loss to float rounding.
    assert ddp_losses[1] == pytest.approx(single_losses[1], rel=1e-5)
    for step in (2, 3):
        assert ddp_losses[step] == pytest.approx(single_losses[step], rel=1e-3)
    assert sorted(p.name for p in ddp_dir.iterdir()) == sorted(p.name for p in single_dir.iterdir())


def test_two_process_ddp_with_denoising_queries_and_the_dense_pose_head(dataset, tmp_path):
    """Both heads take part in every step's graph except on a rank whose batch has no objects: DDP finds them."""
    levers = ["model.backbone_stride=16", "model.num_queries=6", "model.dense_class_head=true",
              "model.query_selection=true", "model.reference_points=true", "model.dn_groups=2",
              "model.dense_pose_head=true"]  # fmt: skip
    overrides = [*TINY, *SAME_MATH, *levers, f"data.sources.0.path={dataset}", "val=null", "loader.batch_size=2"]
    report = run_two_processes(tmp_path, [*overrides, f"run.dir={tmp_path / 'run'}"])
    assert report["step"] == 3 and report["max_param_diff"] == 0.0
    losses = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert any("loss_kp_dn" in r and "loss_dense_pose" in r for r in losses if r["kind"] == "train")
