import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from panovla_jax import spherical
from panovla_jax.models import pano_encoder as pe

TINY = pe.get_config("tiny")
H, W = 32, 64


def _key(seed):
    # The rbg generator compiles several times faster than threefry on the CPU.
    return jax.random.key(seed, impl="rbg")


def _erp(batch=2, height=H, seed=0):
    """A smooth random panorama in [-1, 1], [b, H, 2H, 3]."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(-1, 1, size=(batch, height // 4, height // 2, 3))
    return jnp.asarray(np.repeat(np.repeat(coarse, 4, axis=1), 4, axis=2), jnp.float32)


@pytest.fixture(scope="module")
def encoders():
    """(params, jitted apply) for the tiny encoder with and without absolute azimuth."""
    out = {}
    for absolute in (False, True):
        model = pe.PanoEncoder(dataclasses.replace(TINY, absolute_azimuth=absolute))
        params = jax.jit(model.init)(_key(0), _erp())
        out[absolute] = (params, jax.jit(model.apply))
    return out


def test_config_validation_and_variants():
    base = pe.get_config("base")
    assert base.widths == (64, 128, 256, 384) and base.total_stride == 32
    shapes = jax.eval_shape(
        pe.PanoEncoder(base).init, jax.random.PRNGKey(0), jnp.zeros((1, 64, 128, 3))
    )
    assert pe.count_params(shapes["params"]) == 8_048_401  # the figure quoted in VARIANTS
    with pytest.raises(KeyError, match="tiny"):
        pe.get_config("huge")
    with pytest.raises(ValueError, match="output_stride"):
        dataclasses.replace(TINY, output_stride=8)
    with pytest.raises(ValueError, match="one entry per stage"):
        dataclasses.replace(TINY, depths=(1,))


def test_rejects_bad_erp_shapes(encoders):
    params, apply = encoders[False]
    with pytest.raises(ValueError, match="twice its height"):
        apply(params, jnp.zeros((1, 32, 32, 3)))
    with pytest.raises(ValueError, match="multiple of the total stride"):
        apply(params, jnp.zeros((1, 30, 60, 3)))


def test_output_shapes(encoders):
    params, apply = encoders[False]
    features, aux = apply(params, _erp())
    h, w = H // TINY.output_stride, W // TINY.output_stride
    assert features.shape == (2, h, w, TINY.feature_dim)
    assert aux["seg_logits"].shape == (2, h, w, TINY.seg_classes)
    assert aux["depth"].shape == (2, h, w, 1)
    assert bool(jnp.all(aux["depth"] > 0))
    np.testing.assert_array_equal(
        features, jnp.concatenate([aux["seg_features"], aux["depth_features"]], axis=-1)
    )


@pytest.mark.parametrize("steps", [1, 3, -2])
def test_longitude_roll_equivariance(encoders, steps):
    params, apply = encoders[False]
    erp = _erp()
    shift = steps * TINY.total_stride
    out_shift = shift // TINY.output_stride
    features, aux = apply(params, erp)
    features_r, aux_r = apply(params, jnp.roll(erp, shift, axis=2))
    np.testing.assert_allclose(features_r, jnp.roll(features, out_shift, axis=2), atol=1e-5)
    for key in ("seg_logits", "depth"):
        np.testing.assert_allclose(aux_r[key], jnp.roll(aux[key], out_shift, axis=2), atol=1e-5)
    # A sanity check that the roll is not trivially satisfied by a constant output.
    assert float(jnp.abs(features_r - features).max()) > 1e-2


def test_absolute_azimuth_breaks_equivariance(encoders):
    params, apply = encoders[True]
    erp = _erp()
    shift = TINY.total_stride
    features, _ = apply(params, erp)
    features_r, _ = apply(params, jnp.roll(erp, shift, axis=2))
    rolled = jnp.roll(features, shift // TINY.output_stride, axis=2)
    assert float(jnp.abs(features_r - rolled).max()) > 1e-3


def test_adaptive_pool_matches_torch_bins():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(2, 13, 22, 3)).astype(np.float32)
    grid = (4, 8)
    pooled = np.asarray(pe.adaptive_avg_pool(jnp.asarray(x), grid))
    for i in range(grid[0]):
        r0, r1 = (i * 13) // grid[0], -(-((i + 1) * 13) // grid[0])
        for j in range(grid[1]):
            c0, c1 = (j * 22) // grid[1], -(-((j + 1) * 22) // grid[1])
            np.testing.assert_allclose(
                pooled[:, i, j], x[:, r0:r1, c0:c1].mean(axis=(1, 2)), rtol=1e-5, atol=1e-6
            )
    # divisible sizes reduce to plain block means
    even = rng.normal(size=(1, 8, 16, 2)).astype(np.float32)
    blocks = even.reshape(1, 4, 2, 8, 2, 2).mean(axis=(2, 4))
    np.testing.assert_allclose(pe.adaptive_avg_pool(jnp.asarray(even), (4, 8)), blocks, atol=1e-6)


def test_max_pooling_keeps_a_target_a_few_pixels_wide():
    # Adaptive max pooling over the average pool's bins (non-divisible sizes included), and why
    # the adapter offers it: one hot feature pixel is the cell's whole maximum, and 1/64 of its
    # mean at a 4x8 grid of a 32x64 feature map.
    rng = np.random.default_rng(3)
    x = rng.normal(size=(2, 10, 20, 3)).astype(np.float32)
    pooled = np.asarray(pe.adaptive_max_pool(jnp.asarray(x), (4, 8)))
    for i, (r0, r1) in enumerate(pe._pool_bins(10, 4)):
        for j, (c0, c1) in enumerate(pe._pool_bins(20, 8)):
            np.testing.assert_array_equal(pooled[:, i, j], x[:, r0:r1, c0:c1].max(axis=(1, 2)))
    spot = np.zeros((1, 32, 64, 1), np.float32)
    spot[0, 9, 40] = 1.0
    assert float(pe.adaptive_max_pool(jnp.asarray(spot), (4, 8))[0, 1, 5, 0]) == 1.0
    assert float(pe.adaptive_avg_pool(jnp.asarray(spot), (4, 8))[0, 1, 5, 0]) == 1.0 / 64
    adapter = pe.PanoTokenAdapter(width=6, grid=(4, 8), hidden=8, pooling="mean_max")
    variables = adapter.init(_key(0), jnp.asarray(spot))
    assert variables["params"]["mlp_in"]["kernel"].shape == (2, 8)  # mean and max of 1 feature
    with pytest.raises(ValueError, match="pooling must be 'mean' or 'mean_max'"):
        pe.PanoTokenAdapter(width=6, grid=(4, 8), pooling="median").init(_key(0), spot)


def test_token_count_independent_of_resolution(encoders):
    params, apply = encoders[False]
    adapter = pe.PanoTokenAdapter(width=24, grid=(8, 16), hidden=32)
    features_small, _ = apply(params, _erp(1, 32))
    adapter_params = jax.jit(adapter.init)(_key(1), features_small)
    for height in (32, 40, 64):  # 40: feature rows (20) not divisible by the grid rows (8)
        features, _ = apply(params, _erp(1, height))
        tokens = adapter.apply(adapter_params, features)
        assert tokens.shape == (1, 8 * 16, 24)
        assert bool(jnp.all(jnp.isfinite(tokens)))


@pytest.mark.parametrize(
    "directions, position_embedding", [(False, False), (True, False), (False, True)]
)
def test_adapter_tokens_say_where_they_look_only_with_directions_or_positions(
    directions, position_embedding
):
    # A scene and the same scene turned half way round (the target on the other side): with
    # neither option the adapter gives the same set of tokens in another order, which the
    # experts' attention cannot tell apart; with either the token sets differ.
    rng = np.random.default_rng(0)
    features = jnp.asarray(rng.normal(size=(1, 8, 16, 5)).astype(np.float32))
    turned = jnp.roll(features, 8, axis=2)  # 180 degrees of longitude
    adapter = pe.PanoTokenAdapter(
        width=6,
        grid=(2, 4),
        hidden=8,
        directions=directions,
        position_embedding=position_embedding,
    )
    variables = adapter.init(_key(0), features)
    a = np.asarray(adapter.apply(variables, features))[0]  # [8, 6]
    b = np.asarray(adapter.apply(variables, turned))[0]
    located = directions or position_embedding
    same_set = np.allclose(np.sort(a, axis=0), np.sort(b, axis=0), atol=1e-5)
    assert same_set != located
    # the turned scene's tokens are the original's with the grid's columns rolled by half
    rolled = np.roll(a.reshape(2, 4, 6), 2, axis=1).reshape(8, 6)
    assert np.allclose(rolled, b, atol=1e-5) != located


def _labels(batch=2):
    """Seg labels, depth and validity at ERP resolution [b, H, W] tied to the panorama."""
    rays = spherical.erp_rays(H, W)
    seg = (np.floor((rays[..., 0] + 1) * 1.5) + 2 * (rays[..., 2] > 0)).astype(np.int32) % 4
    depth = 1.0 + 2.0 * (rays[..., 1] + 1)
    valid = np.ones((H, W), bool)
    valid[:2] = False  # e.g. the robot's own mast near the zenith
    stack = lambda a: jnp.asarray(np.broadcast_to(a, (batch, H, W)))
    return stack(seg), stack(depth.astype(np.float32)), stack(valid)


def test_pretrain_loss_ignores_invalid_and_weights_latitude(encoders):
    params, apply = encoders[False]
    _, aux = apply(params, _erp())
    seg, depth, valid = _labels()
    loss, metrics = pe.pano_pretrain_loss(aux, seg, depth, valid)
    assert np.isfinite(float(loss))
    np.testing.assert_allclose(loss, metrics["seg_loss"] + metrics["depth_log_l1"], rtol=1e-6)
    # corrupting labels where valid is False changes nothing
    loss_b, _ = pe.pano_pretrain_loss(aux, seg.at[:, :2].set(1), depth.at[:, :2].set(-5.0), valid)
    np.testing.assert_allclose(loss_b, loss, rtol=1e-6)
    # a perfect depth prediction has zero depth loss
    # a prediction equal to each output pixel's geometric-mean depth has zero depth loss
    f = TINY.output_stride
    blocks = np.log(np.asarray(depth)).reshape(2, H // f, f, W // f, f)
    perfect = jnp.asarray(np.exp(blocks.mean(axis=(2, 4))))[..., None]
    _, m = pe.pano_pretrain_loss(dict(aux, depth=perfect), seg, depth, valid)
    assert float(m["depth_log_l1"]) < 1e-5 and float(m["depth_abs_rel"]) < 1e-5
    assert float(metrics["depth_log_l1"]) > 1e-2
    with pytest.raises(ValueError, match="integer multiple"):
        pe.pano_pretrain_loss(aux, seg[:, :, :60], depth[:, :, :60], valid[:, :, :60])


def test_class_weights_weight_each_pixel_by_its_label(encoders):
    params, apply = encoders[False]
    _, aux = apply(params, _erp())
    seg, depth, valid = _labels()
    _, plain = pe.pano_pretrain_loss(aux, seg, depth, valid)
    _, uniform = pe.pano_pretrain_loss(
        aux, seg, depth, valid, class_weights=3 * jnp.ones(TINY.seg_classes)
    )
    np.testing.assert_allclose(uniform["seg_loss"], plain["seg_loss"], rtol=1e-5)
    # All weight on class 1: the loss of class 1's pixels alone.
    one_hot = jnp.zeros(TINY.seg_classes).at[1].set(1.0)
    _, only = pe.pano_pretrain_loss(aux, seg, depth, valid, class_weights=one_hot)
    _, alone = pe.pano_pretrain_loss(aux, seg, depth, valid & (seg == 1))
    np.testing.assert_allclose(only["seg_loss"], alone["seg_loss"], rtol=1e-5)
    assert abs(float(only["seg_loss"]) - float(plain["seg_loss"])) > 1e-4
    np.testing.assert_allclose(only["seg_accuracy"], plain["seg_accuracy"])  # still per pixel


def test_pretrain_loss_decreases_with_sgd(encoders):
    params, apply = encoders[False]
    erp = _erp()
    seg, depth, valid = _labels()
    optimizer = optax.sgd(0.05, momentum=0.9)

    def loss_fn(p):
        _, aux = apply(p, erp)
        return pe.pano_pretrain_loss(aux, seg, depth, valid)[0]

    @jax.jit
    def step(p, opt_state):
        loss, grads = jax.value_and_grad(loss_fn)(p)
        updates, opt_state = optimizer.update(grads, opt_state, p)
        return optax.apply_updates(p, updates), opt_state, loss

    opt_state = optimizer.init(params)
    losses = []
    for _ in range(8):
        params, opt_state, loss = step(params, opt_state)
        losses.append(float(loss))
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses
