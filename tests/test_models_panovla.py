"""The five methods on tiny variants: init, loss, sampling, KV cache, overfitting."""

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import configs
from panovla_jax import embodiment
from panovla_jax.models import flops, panovla
from panovla_jax.models.panovla import METHODS, ModelConfig, PanoVLAModel
from panovla_jax.training.config import TrainConfig
from panovla_jax.training.synthetic import SyntheticSource

TINY = configs.TINY_MODEL


@pytest.fixture(scope="module", params=METHODS)
def method_model(request):
    model = PanoVLAModel(dataclasses.replace(TINY, method=request.param))
    params = model.init(jax.random.key(0), batch_size=2)
    return model, params


def test_every_method_computes_a_loss_and_samples(method_model):
    model, params = method_model
    cfg = model.config
    obs, actions = cfg.fake_observation(2), cfg.fake_actions(2)
    loss = jax.jit(model.compute_loss)(params, jax.random.key(1), obs, actions)
    assert np.isfinite(float(loss)) and float(loss) > 0
    sampled = jax.jit(model.sample_actions)(params, jax.random.key(2), obs)
    assert sampled.shape == (2, cfg.action_horizon, cfg.action_dim)
    assert np.all(np.isfinite(np.asarray(sampled)))
    has_pano_expert = any("_2" in k for k in params["PaliGemma"]["llm"]["layers"]["attn"])
    assert has_pano_expert == cfg.uses_pano_expert
    assert ("pano_encoder" in params) == (cfg.method == "panovla")


# With the slow tests (2026-12-24: make test took 652-666 s on the VM, over its 10-minute bound).
@pytest.mark.parametrize(
    "state_input",
    [{}, pytest.param({"state_token": True, "state_to_actions": True}, marks=pytest.mark.slow)],
    ids=["prompt", "tokens"],
)
def test_kv_cached_sampling_equals_full_recompute(state_input):
    cfg = dataclasses.replace(TINY, **state_input)
    model = PanoVLAModel(cfg)
    params = _perturbed(model.init(jax.random.key(0), batch_size=2))
    obs = cfg.fake_observation(2)
    obs = obs.replace(state=jax.random.normal(jax.random.key(5), obs.state.shape))
    # Some padding in the prompt and a masked camera, so masks matter.
    obs = obs.replace(image_masks={**obs.image_masks, "left_wrist": jnp.array([True, False])})
    cached = jax.jit(model.sample_actions, static_argnums=3)(params, jax.random.key(3), obs, 4)
    full = jax.jit(model.sample_actions_uncached, static_argnums=3)(
        params, jax.random.key(3), obs, 4
    )
    np.testing.assert_allclose(np.asarray(cached), np.asarray(full), atol=2e-5, rtol=1e-5)
    if state_input:  # and the sampled chunk depends on the state through both inputs
        moved = obs.replace(state=obs.state + 1.0)
        other = jax.jit(model.sample_actions, static_argnums=3)(params, jax.random.key(3), moved, 4)
        assert float(jnp.abs(other - cached).max()) > 1e-3


def _perturbed(params, scale=0.05):
    """Zero-initialised heads and adaRMS gates hide every input at init; perturb them all."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(42), len(leaves))
    noisy = [x + scale * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)]
    return jax.tree.unflatten(tree, noisy)


def test_panorama_reaches_the_actions_exactly_for_panorama_methods(method_model):
    model, params = method_model
    params = _perturbed(params)
    cfg = model.config
    obs = cfg.fake_observation(1)
    other = obs.replace(pano=-obs.pano)
    sample = jax.jit(model.sample_actions)
    a = np.asarray(sample(params, jax.random.key(4), obs))
    b = np.asarray(sample(params, jax.random.key(4), other))
    if cfg.method == "pi05":
        np.testing.assert_array_equal(a, b)
    else:
        assert np.abs(a - b).max() > 1e-4
    # A masked-out panorama is as good as absent.
    masked = obs.replace(pano_mask=jnp.zeros((1,), bool))
    masked_other = other.replace(pano_mask=jnp.zeros((1,), bool))
    np.testing.assert_allclose(
        np.asarray(sample(params, jax.random.key(4), masked)),
        np.asarray(sample(params, jax.random.key(4), masked_other)),
        atol=1e-6,
    )


@pytest.fixture(scope="module")
def flow_reference():
    """A tiny pi05, its inputs and loss rng, and the reference flow-matching squared errors
    [b, H, 17] of that rng: t ~ Beta(1.5, 1)*0.999 + 0.001, x_t = t*noise + (1-t)*a,
    u = noise - a."""
    cfg = dataclasses.replace(TINY, method="pi05")
    model = PanoVLAModel(cfg)
    params = model.init(jax.random.key(0), batch_size=2)
    obs, actions = TINY.fake_observation(2), TINY.fake_actions(2)
    rng = jax.random.key(5)
    noise_rng, time_rng = jax.random.split(rng)
    noise = jax.random.normal(noise_rng, actions.shape)
    t = jax.random.beta(time_rng, 1.5, 1.0, (2,)) * 0.999 + 0.001
    x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * actions
    v = model.module.apply({"params": params}, obs, x_t, t)
    err = np.asarray((v - (noise - actions)) ** 2)[..., : TINY.real_action_dim]
    return cfg, model, params, obs, actions, rng, err


def test_loss_is_the_reference_flow_matching_mse_over_real_dims_and_valid_steps(flow_reference):
    _, model, params, obs, actions, rng, err = flow_reference
    mask = jnp.zeros((2, TINY.action_horizon), bool).at[0, :3].set(True).at[1, 5].set(True)
    loss = float(jax.jit(model.compute_loss)(params, rng, obs, actions, mask))
    np.testing.assert_allclose(loss, err[np.asarray(mask)].mean(), rtol=1e-5)
    # Every step valid: a different (larger) set of terms.
    full = float(jax.jit(model.compute_loss)(params, rng, obs, actions))
    assert not np.isclose(full, loss)
    np.testing.assert_allclose(full, err.mean(), rtol=1e-5)


def test_the_base_loss_weight_scales_only_the_base_dims_terms(flow_reference):
    cfg, _, params, obs, actions, rng, err = flow_reference
    base = embodiment.ACTION.base
    rest = err.copy()
    rest[..., base] = 0
    weighted = PanoVLAModel(dataclasses.replace(cfg, base_loss_weight=4.0))
    loss = float(jax.jit(weighted.compute_loss)(params, rng, obs, actions))
    # The base's terms count four times, over the same count of terms as the plain mean.
    np.testing.assert_allclose(loss, (rest.sum() + 4 * err[..., base].sum()) / err.size, rtol=1e-5)
    with pytest.raises(ValueError, match="base_loss_weight must be > 0"):
        dataclasses.replace(cfg, base_loss_weight=0.0)


# With the slow tests (2026-12-24: make test took 652-666 s on the VM, over its 10-minute bound).
@pytest.mark.slow
def test_the_auxiliary_panorama_loss_adds_its_weighted_error_and_needs_its_target():
    aux = dataclasses.replace(TINY, pano_aux_dim=6, pano_aux_weight=0.5)
    model = PanoVLAModel(aux)
    params = model.init(jax.random.key(0), batch_size=2)
    assert params["pano_aux_head"]["kernel"].shape == (48, 6)  # tiny_pano's width
    obs, actions = TINY.fake_observation(2), TINY.fake_actions(2)
    target = jnp.arange(12.0).reshape(2, 6) / 4
    rng = jax.random.key(5)
    total = float(model.compute_loss(params, rng, obs, actions, pano_target=target))
    unweighted = PanoVLAModel(dataclasses.replace(aux, pano_aux_weight=0.0))
    flow = float(unweighted.compute_loss(params, rng, obs, actions, pano_target=target))
    _, pred = model.module.apply(
        {"params": params}, obs, actions, jnp.full((2,), 0.5), return_pano_aux=True
    )
    error = float(jnp.mean((pred - target) ** 2))
    np.testing.assert_allclose(total, flow + 0.5 * error, rtol=1e-5)
    # without the head's parameters the flow loss is the plain model's
    plain = {k: v for k, v in params.items() if k != "pano_aux_head"}
    np.testing.assert_allclose(
        flow, float(PanoVLAModel(TINY).compute_loss(plain, rng, obs, actions)), rtol=1e-6
    )
    with pytest.raises(ValueError, match=r"needs pano_target \[2, 6\], got None"):
        model.compute_loss(params, rng, obs, actions)
    with pytest.raises(ValueError, match="pi05 has none"):
        dataclasses.replace(TINY, method="pi05", pano_aux_dim=6)
    with pytest.raises(ValueError, match="pano_aux_source must be one of"):
        dataclasses.replace(TINY, pano_aux_source="vlm")


def test_the_auxiliary_loss_on_the_action_expert_trains_the_route_from_the_views():
    # pi05 has no panorama expert: the head reads the action expert's tokens, and its error
    # reaches the image encoder only through the action expert's attention to the prefix.
    cfg = dataclasses.replace(TINY, method="pi05", pano_aux_dim=6, pano_aux_source="actions")
    model = PanoVLAModel(cfg)
    params = model.init(jax.random.key(0), batch_size=2)
    assert params["pano_aux_head"]["kernel"].shape == (32, 6)  # tiny_action's width
    # At init the action expert's adaRMS gates are zero (its layers add nothing): perturb every
    # parameter, as a few training steps would.
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    noise = [0.05 * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)]
    params = jax.tree_util.tree_unflatten(tree, [x + n for x, n in zip(leaves, noise)])
    obs, actions = cfg.fake_observation(2), cfg.fake_actions(2)
    target = jnp.arange(12.0).reshape(2, 6) / 4

    def aux_only(p):
        _, pred = model.module.apply(
            {"params": p}, obs, actions, jnp.full((2,), 0.5), return_pano_aux=True
        )
        return jnp.mean((pred - target) ** 2)

    grads = jax.grad(aux_only)(params)
    img = jax.tree_util.tree_leaves(grads["PaliGemma"]["img"])
    assert max(float(jnp.abs(g).max()) for g in img) > 0
    # The head reads tokens of the noisy chunk at the loss's own draw of t: the weighted error is
    # what each unit of weight adds.
    rng = jax.random.key(5)
    losses = [
        float(
            PanoVLAModel(dataclasses.replace(cfg, pano_aux_weight=w)).compute_loss(
                params, rng, obs, actions, pano_target=target
            )
        )
        for w in (0.0, 2.0, 4.0)
    ]
    assert losses[1] > losses[0]
    np.testing.assert_allclose(losses[2] - losses[1], losses[1] - losses[0], rtol=1e-4)


# pi05's route (local views only) is a part of panovla's; it runs with the slow cases, for
# make test's bound.
@pytest.mark.parametrize("method", [pytest.param("pi05", marks=pytest.mark.slow), "panovla"])
def test_the_views_estimate_enters_the_state_without_its_gradient(method):
    # The "views" head reads the image tokens before any layer; with aux_state_scale its
    # estimate is what the state routes read in the padding dims, in training and sampling.
    cfg = dataclasses.replace(
        TINY, method=method, state_token=True, state_to_actions=True,
        pano_aux_dim=6, pano_aux_weight=1.0, pano_aux_source="views", aux_state_scale=0.1,
    )  # fmt: skip
    model = PanoVLAModel(cfg)
    params = _perturbed(model.init(jax.random.key(0), batch_size=2))
    obs, actions = cfg.fake_observation(2), cfg.fake_actions(2)
    obs = obs.replace(state=jax.random.normal(jax.random.key(5), obs.state.shape))

    def context(p, o):
        return nn.apply(lambda m: m.embed_context(o), model.module)({"params": p})

    _, _, state, estimate = context(params, obs)
    assert estimate.shape == (2, 6)
    dims = slice(embodiment.STATE_DIM, embodiment.STATE_DIM + 6)
    np.testing.assert_allclose(state[:, dims], estimate / 0.1, rtol=1e-5)
    untouched = np.ones(cfg.action_dim, bool)
    untouched[dims] = False
    np.testing.assert_array_equal(state[:, untouched], obs.state[:, untouched])
    # what the observation held in those dims (true positions, say) is never read
    spoofed = obs.replace(state=obs.state.at[:, dims].add(3.0))
    sample = jax.jit(model.sample_actions, static_argnums=3)
    cached = sample(params, jax.random.key(3), obs, 4)
    np.testing.assert_allclose(sample(params, jax.random.key(3), spoofed, 4), cached, atol=1e-6)
    full = jax.jit(model.sample_actions_uncached, static_argnums=3)(
        params, jax.random.key(3), obs, 4
    )
    np.testing.assert_allclose(np.asarray(cached), np.asarray(full), atol=2e-5, rtol=1e-5)
    # the images move the chunk through the estimate too: with the head zeroed they move it less
    other = obs.replace(images={c: -v for c, v in obs.images.items()})
    head = {**params, "pano_aux_head": jax.tree.map(jnp.zeros_like, params["pano_aux_head"])}
    moved = float(jnp.abs(sample(params, jax.random.key(3), other, 4) - cached).max())
    base = sample(head, jax.random.key(3), obs, 4)
    moved_without = float(jnp.abs(sample(head, jax.random.key(3), other, 4) - base).max())
    assert moved > moved_without
    # the flow loss does not train the head: its gradient comes from the auxiliary loss alone
    target = jnp.arange(12.0).reshape(2, 6) / 4
    flow_only = PanoVLAModel(dataclasses.replace(cfg, pano_aux_weight=0.0))
    grads = jax.grad(flow_only.compute_loss)(
        params, jax.random.key(1), obs, actions, pano_target=target
    )
    assert float(jnp.abs(grads["pano_aux_head"]["kernel"]).max()) == 0.0
    grads = jax.grad(model.compute_loss)(
        params, jax.random.key(1), obs, actions, pano_target=target
    )
    assert float(jnp.abs(grads["pano_aux_head"]["kernel"]).max()) > 0.0
    with pytest.raises(ValueError, match="needs pano_aux_source 'views'"):
        dataclasses.replace(cfg, pano_aux_source="actions")
    with pytest.raises(ValueError, match="needs state_token or state_to_actions"):
        dataclasses.replace(cfg, state_token=False, state_to_actions=False)


@pytest.mark.slow
def test_flow_matching_overfits_a_fixed_batch():
    import optax

    cfg = dataclasses.replace(TINY, method="pi05")
    model = PanoVLAModel(cfg)
    params = model.init(jax.random.key(0), batch_size=4)
    batch = SyntheticSource(cfg, batch_size=4, size=4, seed=0)._example_batch(np.arange(4))
    from panovla_jax.models.observation import Observation

    obs = Observation.from_dict(batch["observation"])
    target = jnp.asarray(batch["actions"])
    steps = 500
    opt = optax.adam(optax.cosine_decay_schedule(5e-3, steps))
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, rng):
        loss, grads = jax.value_and_grad(model.compute_loss)(params, rng, obs, target)
        updates, opt_state = opt.update(grads, opt_state)
        return optax.apply_updates(params, updates), opt_state, loss

    sample = jax.jit(model.sample_actions)
    real = slice(0, cfg.real_action_dim)
    err0 = float(jnp.mean((sample(params, jax.random.key(9), obs) - target)[..., real] ** 2))
    for i in range(steps):
        params, opt_state, loss = step(params, opt_state, jax.random.key(i))
    err1 = float(jnp.mean((sample(params, jax.random.key(9), obs) - target)[..., real] ** 2))
    assert err1 < 0.05 * err0, (err0, err1)


def test_config_validation_messages():
    with pytest.raises(ValueError, match="unknown method"):
        ModelConfig(method="pi0")
    with pytest.raises(ValueError, match="pano_size"):
        ModelConfig(pano_size=(16, 16))
    # A prompt without the state needs another way in for it.
    with pytest.raises(ValueError, match="never sees the state"):
        ModelConfig(prompt_state=False)
    ModelConfig(prompt_state=False, state_to_actions=True)


def test_resize_with_pad_keeps_aspect():
    img = jnp.ones((1, 16, 32, 3))
    out = panovla.resize_with_pad(img, 28, 28)
    assert out.shape == (1, 28, 28, 3)
    assert float(out[0, 0, 0, 0]) == -1.0 and float(out[0, 14, 14, 0]) == 1.0


@pytest.mark.parametrize("method", ["pi05_pano", "pi05_stacked_pano"])
def test_the_panorama_image_at_its_own_size_keeps_its_pixels(method):
    """pano_image_size: the image routes read the panorama at the pixels PanoVLA's encoder gets
    (a comparison at equal panorama pixels), not squeezed into a local view's size."""
    base = dataclasses.replace(TINY, method=method, siglip_variant="kp6x8d1")
    rows, cols = base.pano_size
    cfg = dataclasses.replace(base, pano_image_size=(rows, cols))
    model = PanoVLAModel(cfg)
    params = model.init(jax.random.key(0), batch_size=2)
    obs = cfg.fake_observation(2)
    groups = model.module.apply({"params": params}, obs, method=lambda m, o: m._prefix_images(o))
    local, pano = groups
    assert local[0].shape[1] == len(embodiment.LOCAL_CAMERAS)
    assert pano[0].shape == (2, 1, rows, cols, 3)
    if method == "pi05_pano":  # the ERP itself, every pixel, no padding
        np.testing.assert_allclose(np.asarray(pano[0][:, 0]), np.asarray(obs.pano), atol=1e-6)
    else:  # three views of a third of the width each, side by side
        image = np.asarray(pano[0][:, 0])
        width = 3 * (cols // 3)
        left = (cols - width) // 2
        assert np.all(image[:, :, :left] == -1.0) and np.all(image[:, :, left + width :] == -1.0)
        assert np.mean(image[:, :, left : left + width] == -1.0) < 0.5
    # The prefix has as many tokens as at the default size (K per image), and the panorama
    # reaches the actions through the image of its own size.
    tokens, mask = model.module.apply({"params": params}, obs, method=lambda m, o: m.embed_views(o))
    default = PanoVLAModel(base)
    d_params = {"params": default.init(jax.random.key(0), batch_size=2)}
    d_tokens, _ = default.module.apply(d_params, obs, method=lambda m, o: m.embed_views(o))
    assert tokens.shape == d_tokens.shape and mask.shape == tokens.shape[:2]
    params = _perturbed(params)
    sample = jax.jit(model.sample_actions)
    a = np.asarray(sample(params, jax.random.key(4), obs))
    b = np.asarray(sample(params, jax.random.key(4), obs.replace(pano=-obs.pano)))
    assert np.abs(a - b).max() > 1e-4
    # Saved and read back as a run's config is.
    run = dataclasses.replace(configs.get_config("debug_pi05"), model=cfg)
    assert TrainConfig.from_json(run.to_json()).model.pano_image_size == (rows, cols)


def test_pano_image_size_is_refused_where_it_cannot_apply():
    with pytest.raises(ValueError, match="image routes"):
        ModelConfig(method="panovla", pano_image_size=(64, 128))
    with pytest.raises(ValueError, match="position embedding"):
        ModelConfig(method="pi05_pano", siglip_variant="tiny/14", pano_image_size=(64, 128))
    ModelConfig(method="pi05_pano", siglip_variant="tiny/14", pano_image_size=(224, 224))


def test_the_flop_count_reads_the_panorama_image_at_its_own_size():
    base = dataclasses.replace(TINY, method="pi05_pano", siglip_variant="kp6x8d1")
    (h, w), (rows, cols) = base.image_size, base.pano_size
    wide = dataclasses.replace(base, pano_image_size=(rows, cols))
    local = flops.count(dataclasses.replace(base, method="pi05")).detail["siglip"]
    per_view = local / len(embodiment.LOCAL_CAMERAS)
    # A keypoint encoder's cost is per pixel: the panorama image costs its pixels' share.
    pano = flops.count(wide).detail["siglip"] - local
    assert flops.count(base).detail["siglip"] - local == pytest.approx(per_view)
    assert pano > per_view * (rows * cols) / (h * w) * 0.9
    assert flops.count(wide).tokens == flops.count(base).tokens
