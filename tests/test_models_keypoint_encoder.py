"""The keypoint encoder: its soft-argmax reads a peak's pixel, and it locates a one-pixel dot at
positions it was not trained on (what the from-scratch ViT could not do for the pen)."""

import dataclasses

import jax
import numpy as np
import optax
import pytest
from flax import linen as nn

from experiments import configs
from panovla_jax import embodiment
from panovla_jax.models import encoder_checkpoint, keypoint_encoder
from panovla_jax.models.panovla import PanoVLA, PanoVLAModel


def test_soft_argmax_reads_the_peak_pixel():
    maps = np.zeros((2, 6, 8, 1), np.float32)
    maps[0, 1, 6, 0] = maps[1, 4, 0, 0] = 50.0  # row 1 col 6; row 4 col 0
    coords, presence = keypoint_encoder.spatial_soft_argmax(maps, np.ones(1, np.float32))
    grid = np.asarray(keypoint_encoder.pixel_grid(6, 8))
    np.testing.assert_allclose(np.asarray(coords[:, 0]), [grid[1, 6], grid[4, 0]], atol=1e-4)
    assert float(presence[0, 0]) > 40.0  # a sharp peak reads as found; a flat map as 0
    flat, flat_presence = keypoint_encoder.spatial_soft_argmax(
        np.zeros((1, 6, 8, 1), np.float32), np.ones(1, np.float32)
    )
    np.testing.assert_allclose(np.asarray(flat), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(flat_presence), 0.0, atol=1e-6)


def test_variants_and_shapes():
    assert keypoint_encoder.decode_variant("kp16x32d3") == (16, 32, 3, "softmax")
    assert keypoint_encoder.decode_variant("kp64x32d1-relu") == (64, 32, 1, "relu")
    assert keypoint_encoder.is_variant("kp8x16d2") and not keypoint_encoder.is_variant("tiny/14")
    for bad in ("kp0x32d3", "kp16x32", "kp16x32d3-max", "tiny/14"):
        with pytest.raises(ValueError, match="keypoint-encoder variant"):
            keypoint_encoder.decode_variant(bad)
    module = keypoint_encoder.Module(variant="kp5x4d1", width=12)
    x = np.zeros((3, 10, 14, 3), np.float32)
    params = module.init(jax.random.PRNGKey(0), x)
    tokens, aux = module.apply(params, x)
    assert tokens.shape == (3, 5, 12) and aux["coords"].shape == (3, 5, 2)
    # A blank image gives every keypoint the same features: only the identity tells them apart.
    assert float(np.abs(np.asarray(tokens[0, 0] - tokens[0, 1])).max()) > 0
    with pytest.raises(ValueError, match=r"images \[b, h, w, 3\]"):
        module.apply(params, np.zeros((3, 10, 14), np.float32))


def test_locates_a_one_pixel_dot_where_it_was_not_trained():
    rng = np.random.default_rng(0)

    def dots(n):  # a blue pixel at a random place on a noisy grey 28² view
        pos = rng.integers(2, 26, (n, 2))
        img = np.full((n, 28, 28, 3), -0.2, np.float32)
        img += rng.normal(0, 0.05, img.shape).astype(np.float32)
        img[np.arange(n), pos[:, 1], pos[:, 0]] = (-1.0, -1.0, 1.0)
        return img, pos.astype(np.float32)

    x, y = dots(200)
    hx, hy = dots(100)
    mean, std = y.mean(0), y.std(0)

    class Probe(nn.Module):
        @nn.compact
        def __call__(self, images):
            tokens, _ = keypoint_encoder.Module(variant="kp4x8d2", width=16)(images)
            return nn.Dense(2)(tokens.reshape(len(tokens), -1))

    model = Probe()
    params = model.init(jax.random.PRNGKey(0), x[:1])
    opt = optax.adam(3e-3)
    state = opt.init(params)

    @jax.jit
    def step(params, state, xb, yb):
        loss, grads = jax.value_and_grad(lambda p: ((model.apply(p, xb) - yb) ** 2).mean())(params)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss

    for _ in range(300):
        idx = rng.integers(0, len(x), 32)
        params, state, _ = step(params, state, x[idx], (y[idx] - mean) / std)
    pred = np.asarray(model.apply(params, hx)) * std + mean
    err = np.median(np.linalg.norm(pred - hy, axis=1))
    baseline = np.median(np.linalg.norm(mean - hy, axis=1))
    assert baseline > 8.0 and err < 1.5, (err, baseline)  # pixels, on held-out positions


@pytest.mark.slow  # a policy's compile: about a minute on 2 cores
def test_a_policy_reads_its_views_through_keypoints():
    cfg = dataclasses.replace(configs.TINY_MODEL, siglip_variant="kp6x8d1")
    model = PanoVLAModel(cfg)
    params = model.init(jax.random.key(0), batch_size=2)
    # Zero-initialised adaRMS gates hide every input at init: perturb all leaves a little.
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(42), len(leaves))
    params = jax.tree.unflatten(
        tree, [x + 0.05 * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)]
    )
    obs, actions = cfg.fake_observation(2), cfg.fake_actions(2)
    grads = jax.grad(model.compute_loss)(params, jax.random.key(1), obs, actions)
    conv = grads["PaliGemma"]["img"]["conv_0"]["kernel"]
    assert float(np.abs(np.asarray(conv)).max()) > 0  # the loss trains the convolutions
    tokens, _ = model.module.apply({"params": params}, obs, method=PanoVLA.embed_views)
    assert tokens.shape[1] == 6 * len(embodiment.LOCAL_CAMERAS)  # K tokens per local view
    assert tokens.shape[2] == cfg.expert_configs()[0].width


def test_a_probes_encoder_loads_into_a_policy_of_another_width(tmp_path):
    image = np.zeros((1, 28, 28, 3), np.float32)
    probe = keypoint_encoder.Module(variant="kp6x8d1", width=16)
    trained = probe.init(jax.random.key(7), image)["params"]
    policy_img = keypoint_encoder.Module(variant="kp6x8d1", width=48).init(jax.random.key(0), image)
    params = {"PaliGemma": {"img": policy_img["params"]}, "other": np.ones(2)}
    encoder_checkpoint.save(tmp_path / "enc", trained, {"kind": "keypoints", "variant": "kp6x8d1"})
    loaded = encoder_checkpoint.overlay_image(params, tmp_path / "enc", "kp6x8d1")
    img = loaded["PaliGemma"]["img"]
    for name in ("conv_0", "keypoint_maps", "token_in"):
        np.testing.assert_array_equal(img[name]["kernel"], trained[name]["kernel"])
    np.testing.assert_array_equal(img["log_temperature"], trained["log_temperature"])
    # The head goes to this model's width and stays as it was initialised.
    np.testing.assert_array_equal(img["head"]["kernel"], policy_img["params"]["head"]["kernel"])
    with pytest.raises(ValueError, match="local views use SigLIP 'tiny/14'"):
        encoder_checkpoint.overlay_image(params, tmp_path / "enc", "tiny/14")


def test_relu_centroid_is_a_thresholded_detectors_centroid():
    maps = np.full((1, 4, 4, 2), -1.0, np.float32)
    maps[0, 1, 2, 0], maps[0, 3, 0, 0] = 3.0, 1.0  # two positive pixels, weights 3 and 1
    coords, presence = keypoint_encoder.relu_centroid(maps)
    grid = np.asarray(keypoint_encoder.pixel_grid(4, 4))
    want = (3 * grid[1, 2] + grid[3, 0]) / 4
    np.testing.assert_allclose(np.asarray(coords[0, 0]), want, atol=2e-3)
    # A map with nothing positive has no centroid: it reads 0 and a presence far below.
    np.testing.assert_allclose(np.asarray(coords[0, 1]), 0.0, atol=1e-6)
    assert float(presence[0, 1]) < float(presence[0, 0]) - 5
