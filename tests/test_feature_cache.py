"""The frozen backbone's feature cache on real generated shards: same batches and losses as images, saved and reused
by a resumed run, keyed by the backbone's weights, refused where the features would not be fixed."""

import json

import pytest
import torch

from tests.test_train import SMALL, TINY, make_dataset
from yolopose.config import load_train_config
from yolopose.data.dataset import build_dataset, build_loader
from yolopose.model.backbone import BackboneFeatures
from yolopose.runtime import init_distributed
from yolopose.train.feature_cache import CACHE_NAME, FINGERPRINT_NAME, cached_feature_loader, fingerprint
from yolopose.train.trainer import Trainer, train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "shards")


def config(dataset, run_dir, *extra):
    return load_train_config(SMALL, [*TINY, f"data.sources.0.path={dataset}", f"run.dir={run_dir}", *extra])


def test_features_stand_in_for_their_images(dataset, tmp_path):
    trainer = Trainer(config(dataset, tmp_path / "run"), init_distributed("cpu"))
    model = trainer.model.eval()
    images, K, _ = next(iter(trainer.loader))
    with torch.no_grad():
        direct = model(images, K)
        cached = model(BackboneFeatures(model.backbone_features(images), tuple(images.shape[-2:])), K)
    for name in ("pred_logits", "pred_boxes", "pred_keypoints", "pred_centroid", "pred_depth", "pred_R"):
        assert torch.equal(direct[name], cached[name]), name


def test_cached_batches_and_losses_match_the_images(dataset, tmp_path):
    env = init_distributed("cpu")
    plain = Trainer(config(dataset, tmp_path / "plain"), env)
    cached = Trainer(config(dataset, tmp_path / "cached", "loader.cache_backbone_features=true"), env)
    assert (tmp_path / "cached" / CACHE_NAME).is_file()
    plain.model.load_state_dict(cached.model.state_dict())
    for (images, K, targets), (features, cached_K, cached_targets) in zip(plain.loader, cached.loader, strict=True):
        assert isinstance(features, BackboneFeatures) and features.image_hw == tuple(images.shape[-2:])
        assert torch.equal(K, cached_K)
        assert [t["im_id"].item() for t in targets] == [t["im_id"].item() for t in cached_targets]
        loss = plain.criterion(plain.model(images, K), targets)["loss"]
        cached_loss = cached.criterion(cached.model(features, K), cached_targets)["loss"]
        # The cache stores float16: the losses agree to its precision, not bit for bit.
        assert cached_loss.item() == pytest.approx(loss.item(), rel=1e-3)


def test_cache_is_reused_and_keyed_by_the_backbone_weights(dataset, tmp_path):
    env = init_distributed("cpu")
    run_config = config(dataset, tmp_path / "run", "loader.cache_backbone_features=true", "schedule.max_steps=2")
    result = train(run_config)
    cache = tmp_path / "run" / CACHE_NAME
    written = cache.stat().st_mtime_ns
    assert result.progress.step == 2
    resumed = Trainer(run_config, env)  # resumes last.pt
    assert resumed.progress.step == 2
    assert cache.stat().st_mtime_ns == written  # read, not recomputed
    frames = build_dataset(
        run_config.data, input_size=run_config.model.input_size, keypoints=run_config.model.keypoints
    )
    key = fingerprint(resumed.model, frames)
    with torch.no_grad():
        next(resumed.model.backbone.parameters()).add_(1.0)
    assert fingerprint(resumed.model, frames) != key


def test_a_stale_cache_is_rebuilt_without_being_loaded(dataset, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    run_config = config(dataset, run_dir, "loader.cache_backbone_features=true")
    model = Trainer(run_config, init_distributed("cpu")).model  # writes the cache
    cache, stored = run_dir / CACHE_NAME, run_dir / FINGERPRINT_NAME
    written = json.loads(stored.read_text())["fingerprint"]
    loader = build_loader(
        run_config.data,
        input_size=run_config.model.input_size,
        batch_size=run_config.loader.batch_size,
        keypoints=run_config.model.keypoints,
    )
    loaded = []
    load = torch.load
    monkeypatch.setattr(torch, "load", lambda path, **kwargs: loaded.append(path) or load(path, **kwargs))
    with torch.no_grad():
        next(model.backbone.parameters()).add_(1.0)  # other weights: the cache is stale
    cached_feature_loader(loader, model, torch.device("cpu"), run_dir, write=True, progress=False)
    assert loaded == []  # its fingerprint file said so
    assert json.loads(stored.read_text())["fingerprint"] == fingerprint(model, loader.dataset) != written
    rebuilt = cache.stat().st_mtime_ns
    cached_feature_loader(loader, model, torch.device("cpu"), run_dir, write=True, progress=False)
    assert loaded == [cache] and cache.stat().st_mtime_ns == rebuilt  # the rebuilt cache is read, not recomputed


@pytest.mark.parametrize(
    ("override", "reason"),
    [
        ("optim.backbone_lr=1e-5", "optim.backbone_lr is not 0"),
        ("data.augment.enabled=true", "data.augment.enabled"),
        ("model.backbone_from_scratch=true", "model.backbone_from_scratch"),
    ],
)
def test_cache_refused_where_features_change(dataset, tmp_path, override, reason):
    with pytest.raises(ValueError, match="loader.cache_backbone_features needs fixed features") as error:
        config(dataset, tmp_path, "loader.cache_backbone_features=true", override)
    assert reason in str(error.value)
