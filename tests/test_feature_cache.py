"""The feature cache (``data.feature_cache``) as a user meets it: training on the frozen
encoders' cached outputs gives the losses that training on the pixels gives, step for step; the
cache is built once and reused, and a changed encoder gets a cache of its own; a run with
nothing frozen to cache, or with augmentation, is one line naming what to change; a build that
fails leaves nothing a later run would read. Tiny keypoint-encoder PanoVLA on the CPU."""

from __future__ import annotations

import shutil

import jax
import numpy as np
import pytest

from data_pipeline import DatasetWriter, feature_cache, loader
from data_pipeline.synthetic import synthetic_episode
from experiments import configs, policies, train
from panovla_jax.models import keypoint_encoder
from panovla_jax.models.panovla import PanoVLAModel
from panovla_jax.training import trainer

# A keypoint encoder as small as the tiny debug model; both encoders frozen at their seeded
# random init (what a real run loads from image_encoder= and pano_encoder= instead).
BASE = [
    "data.source=dataset",
    "data.augment=false",
    "data.num_workers=0",
    "model.siglip_variant=kp4x4d1-relu",
    "frozen=siglip_body,pano_encoder",
    "batch_size_per_device=4",
    "num_train_steps=3",
    "save_every=3",
    "log_every=1",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from data_pipeline.stats import main as stats_main

    root = tmp_path_factory.mktemp("fc") / "data"
    rng = np.random.default_rng(5)
    with DatasetWriter(root) as w:
        for n in (14, 12):
            w.add_episode(synthetic_episode(rng, num_frames=n, image_size=(28, 28)))
    assert stats_main([str(root), "--action-horizon", "8"]) == 0
    shutil.copyfile(policies.tiny_tokenizer(root.parent / "tok"), root / "tokenizer.model")
    return root


def _cfg(dataset, run_dir, *extra):
    return configs.load_config(
        "debug", [*BASE, f"data.dataset={dataset}", f"checkpoint_dir={run_dir}", *extra]
    )


def test_cached_features_train_as_the_pixels_do(dataset, tmp_path):
    pixels = train.run(_cfg(dataset, tmp_path / "px"), progress=False)
    cache = tmp_path / "cache"
    cached = train.run(_cfg(dataset, tmp_path / "fc", f"data.feature_cache={cache}"),
                       progress=False)  # fmt: skip
    np.testing.assert_allclose(cached["losses"], pixels["losses"], rtol=1e-5)
    (built,) = [p for p in cache.iterdir() if not p.name.startswith(".")]
    meta = feature_cache.FeatureCache(built)
    assert meta.fields == ("view_detections", "pano_cells") and meta.num_frames == 26
    assert meta.frame(0)["view_detections"].shape == (3, 4, keypoint_encoder.DETECTION_DIM)

    # the same config again finds that cache; another encoder (seed) gets one of its own
    stamp = (built / feature_cache.CACHE_FILE).stat().st_mtime_ns
    for seed, dirs in ((0, 1), (1, 2)):
        cfg = _cfg(dataset, tmp_path / "fc", f"data.feature_cache={cache}", f"seed={seed}")
        again = loader.feature_cache_for_training(
            cfg, *trainer.build(cfg).feature_plan(), progress=False
        )
        assert (again.directory == built) == (seed == 0)
        assert len([p for p in cache.iterdir() if not p.name.startswith(".")]) == dirs
    assert (built / feature_cache.CACHE_FILE).stat().st_mtime_ns == stamp


def test_cached_fields_give_the_tokens_of_the_pixels():
    cfg = configs.load_config("debug", ["model.siglip_variant=kp4x4d1-relu"])
    model = PanoVLAModel(cfg.model)
    params = model.init(jax.random.key(0))
    obs = cfg.model.fake_observation(2, jax.random.key(1))
    actions = cfg.model.fake_actions(2, jax.random.key(2))
    fields = jax.jit(lambda o: model.frozen_features(params, o, ["view_detections", "pano_cells"]))(
        obs
    )
    assert fields["pano_cells"].shape[1:3] == tuple(cfg.model.pano_token_grid)
    cached = obs.replace(images={}, pano=None, **fields)
    loss = jax.jit(lambda o: model.compute_loss(params, jax.random.key(3), o, actions))
    np.testing.assert_allclose(loss(cached), loss(obs), rtol=1e-6)


def test_nothing_frozen_to_cache_is_one_line(dataset, tmp_path, capsys):
    run_dir = tmp_path / "run"
    cache = f"data.feature_cache={tmp_path / 'c'}"
    argv = ["--config", "debug", "--no-progress", *BASE, f"data.dataset={dataset}",
            f"checkpoint_dir={run_dir}", "frozen=lm", cache]  # fmt: skip
    assert train.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nothing to cache" in err[0] and "frozen=siglip_body" in err[0]
    assert not (tmp_path / "c").exists()
    # augmentation changes every image the cache would hold: refused before anything runs
    assert train.main([*argv[:-2], "data.augment=true", cache]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "data.augment=false" in err[0]


def test_a_failed_build_leaves_nothing_behind(dataset, tmp_path):
    def frames():
        return 3, iter([{"observation": {}}] * 3)

    def encode(samples):
        raise RuntimeError("killed mid-build")

    spec = {"fields": ["view_detections"]}
    with pytest.raises(RuntimeError, match="killed"):
        feature_cache.open_or_build(tmp_path / "c", dataset, spec, frames, encode, progress=False)
    assert list((tmp_path / "c").iterdir()) == []
