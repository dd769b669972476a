"""Fast paths compute the reference function: fused-attention mask handling, the xla attention
kernel (Gemma and SigLIP), the unrolled sampler, precomputed adaRMS modulations and remat
policies, on tiny float32 models.

cuDNN's kernel does not run on a CPU; what this project adds around it (the mask it is given)
is checked here, and the kernel itself against the reference by `experiments.bench_attention`
and `experiments.bench_model --variants` on the GPU.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import configs
from panovla_jax import embodiment
from panovla_jax.models import gemma, siglip
from panovla_jax.models.panovla import PanoVLAModel


def _layout():
    """input_mask [2, 12], ar [12]: prefix 6 (batch 0: 2 padding tokens mid-prefix), pano 3,
    actions 3."""
    input_mask = np.ones((2, 12), bool)
    input_mask[0, 2:4] = False
    ar = np.zeros(12, bool)
    ar[[6, 9]] = True
    return input_mask, ar


def test_open_empty_rows_changes_only_fully_masked_rows():
    input_mask, ar = _layout()
    mask = np.asarray(gemma.make_attn_mask(input_mask, ar))
    opened = np.asarray(gemma.open_empty_rows(mask))
    empty = ~mask.any(-1)
    assert empty[0, 2:4].all() and empty.sum() == 2  # exactly the padding queries
    np.testing.assert_array_equal(opened[~empty], mask[~empty])
    assert opened[empty].all()
    assert opened.any(-1).all()


def _qkv(seed, b=2, t=12, n=4, k=2, h=8):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(b, t, n, h)).astype(np.float32)
    kv = rng.normal(size=(2, b, t, k, h)).astype(np.float32)
    return jnp.asarray(q), jnp.asarray(kv[0]), jnp.asarray(kv[1])


def test_cudnn_path_gets_a_mask_with_no_empty_row(monkeypatch):
    input_mask, ar = _layout()
    mask = gemma.make_attn_mask(input_mask, ar)
    seen = {}
    real_dpa = jax.nn.dot_product_attention

    def spy(q, k, v, *, mask, scale, implementation):
        seen["mask"], seen["implementation"] = np.asarray(mask), implementation
        return real_dpa(q, k, v, mask=mask, scale=scale, implementation="xla")

    monkeypatch.setattr(jax.nn, "dot_product_attention", spy)
    q, k, v = _qkv(0)
    out = gemma.attention(q, k, v, mask, "cudnn")
    assert seen["implementation"] == "cudnn"
    assert seen["mask"].shape == (2, 1, 12, 12)  # broadcast over heads, not materialised per head
    assert seen["mask"].any(-1).all()
    ref = gemma.attention(q, k, v, mask, "einsum")
    np.testing.assert_allclose(np.asarray(out)[input_mask], np.asarray(ref)[input_mask], atol=1e-5)


def test_auto_attention_picks_the_measured_winner_for_each_pass():
    bf16, f32 = jnp.bfloat16, jnp.float32
    # A whole pass (training, the prefix fill) on a GPU in bf16: cuDNN; queries over a longer
    # cache (a flow step's actions): the einsum; float32 or a CPU: the einsum.
    assert gemma.choose_attention("auto", "gpu", bf16, 968, 968) == "cudnn"
    assert gemma.choose_attention("auto", "gpu", bf16, 32, 1000) == "einsum"
    assert gemma.choose_attention("auto", "gpu", f32, 968, 968) == "einsum"
    assert gemma.choose_attention("auto", "cpu", bf16, 968, 968) == "einsum"
    assert gemma.choose_attention("xla", "cpu", f32, 3, 9) == "xla"  # a named kernel is kept
    assert siglip.choose_attention("auto", "gpu", "bfloat16") == "cudnn"
    assert siglip.choose_attention("auto", "gpu", "float32") == "einsum"
    assert siglip.choose_attention("auto", "cpu", "bfloat16") == "einsum"


def test_auto_attention_on_a_gpu_calls_cudnn_for_a_whole_pass_only(monkeypatch):
    input_mask, ar = _layout()
    mask = gemma.make_attn_mask(input_mask, ar)
    seen = []
    real_dpa = jax.nn.dot_product_attention

    def spy(q, k, v, *, mask, scale, implementation):
        seen.append(implementation)
        return real_dpa(q, k, v, mask=mask, scale=scale, implementation="xla")

    monkeypatch.setattr(jax.nn, "dot_product_attention", spy)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    q, k, v = (x.astype(jnp.bfloat16) for x in _qkv(4))
    gemma.attention(q, k, v, mask, "auto")
    assert seen == ["cudnn"]
    gemma.attention(q[:, -3:], k, v, mask[:, -3:], "auto")  # 3 queries over 12 cached keys
    assert seen == ["cudnn"]


def test_the_sampler_keeps_the_einsum_in_gemma_under_auto():
    cfg = configs.load_config("debug_panovla").model
    auto = PanoVLAModel(dataclasses.replace(cfg, attn_impl="auto"))
    # Training passes choose per pass; the sampler's prefix fill lost with cuDNN (round 5).
    assert auto.module.config.attn_impl == "auto"
    assert auto.inference_module.config.attn_impl == "einsum"
    assert auto.inference_module.config.vision_attn_impl == cfg.vision_attn_impl
    named = PanoVLAModel(dataclasses.replace(cfg, attn_impl="cudnn"))
    assert named.inference_module.config.attn_impl == "cudnn"  # asked for by name: kept


def test_auto_attention_on_the_cpu_is_the_reference():
    input_mask, ar = _layout()
    mask = gemma.make_attn_mask(input_mask, ar)
    q, k, v = _qkv(5)
    np.testing.assert_array_equal(
        np.asarray(gemma.attention(q, k, v, mask, "auto")),
        np.asarray(gemma.attention(q, k, v, mask, "einsum")),
    )


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_xla_attention_equals_the_reference_on_real_rows_with_gradients(dtype):
    input_mask, ar = _layout()
    mask = gemma.make_attn_mask(input_mask, ar)
    q, k, v = (x.astype(dtype) for x in _qkv(1))
    # Nothing real reads a padding row, so in the model its cotangent is zero.
    cot = jnp.asarray(np.random.default_rng(2).normal(size=q.shape), jnp.float32)
    cot = cot * jnp.asarray(input_mask, jnp.float32)[:, :, None, None]

    def loss(q, k, v, impl):
        return jnp.sum(gemma.attention(q, k, v, mask, impl).astype(jnp.float32) * cot)

    tol = 1e-5 if dtype == jnp.float32 else 2e-2
    outs, grads = {}, {}
    for impl in ("einsum", "xla"):
        outs[impl] = np.asarray(gemma.attention(q, k, v, mask, impl), np.float32)
        grads[impl] = [np.asarray(g, np.float32) for g in jax.grad(loss, (0, 1, 2))(q, k, v, impl)]
        assert np.isfinite(outs[impl]).all()  # padding rows too
        assert all(np.isfinite(g).all() for g in grads[impl])
    ref, fast = outs["einsum"][input_mask], outs["xla"][input_mask]
    assert np.linalg.norm(fast - ref) / np.linalg.norm(ref) < tol
    for g_fast, g_ref in zip(grads["xla"], grads["einsum"]):
        assert np.linalg.norm(g_fast - g_ref) / np.linalg.norm(g_ref) < tol


def test_siglip_fused_attention_equals_flax_attention():
    images = np.random.default_rng(3).uniform(-1, 1, size=(2, 28, 28, 3)).astype(np.float32)
    kwargs = dict(variant="tiny/14", num_classes=24, dtype_mm="float32", head_zeroinit=False)
    ref_module = siglip.Module(**kwargs)
    fast_module = siglip.Module(**kwargs, attn_impl="xla")
    variables = jax.jit(ref_module.init)(jax.random.key(0), images)

    def out_and_grads(module):
        def loss(variables):
            tokens = module.apply(variables, images)[0]
            return jnp.sum(jnp.sin(tokens)), tokens

        return jax.jit(jax.grad(loss, has_aux=True))(variables)

    g_ref, ref_out = out_and_grads(ref_module)
    g_fast, fast_out = out_and_grads(fast_module)
    np.testing.assert_allclose(np.asarray(fast_out), np.asarray(ref_out), rtol=1e-5, atol=1e-5)
    # Some gradients are zero up to rounding (softmax is blind to the key bias): compare every
    # leaf on the scale of the largest gradient.
    scale = max(float(np.abs(np.asarray(g)).max()) for g in jax.tree.leaves(g_ref))
    for a, b in zip(jax.tree.leaves(g_fast), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5 * scale)
    with pytest.raises(ValueError, match="flash"):
        siglip.Module(**kwargs, attn_impl="flash").init(jax.random.key(0), images)


def _noisy_params(params):
    """Zero-initialised leaves (SigLIP head, adaRMS gates, norm gains) get noise, so every path
    reaches the loss."""
    rng = np.random.default_rng(4)
    return jax.tree.map(
        lambda x: (
            x if np.any(np.asarray(x)) else jnp.asarray(0.1 * rng.normal(size=x.shape), x.dtype)
        ),
        params,
    )


REFERENCE = dataclasses.replace(
    configs.TINY_MODEL, remat=False, inference_unroll=False, precompute_adarms=False
)
FAST_VARIANTS = {
    # Everything the GPU benchmark's fast variant changes, at once (cuDNN stands in as xla).
    "fast paths": dict(
        attn_impl="xla",
        vision_attn_impl="xla",
        inference_unroll=True,
        remat=True,
        remat_policy="dots_with_no_batch_dims_saveable",
        precompute_adarms=True,
        flow_unroll=True,
    ),
    # The training default: every layer rematerialised.
    "remat saving nothing": dict(remat=True, remat_policy="nothing_saveable"),
}


@pytest.fixture(scope="module")
def reference():
    model = PanoVLAModel(REFERENCE)
    params = _noisy_params(model.init(jax.random.key(0), batch_size=2))
    obs = REFERENCE.fake_observation(2)
    # A masked camera in batch row 0: its tokens are padding in the middle of the prefix.
    masks = dict(obs.image_masks)
    masks[embodiment.LOCAL_CAMERAS[1]] = jnp.array([False, True])
    obs = obs.replace(image_masks=masks)
    actions = REFERENCE.fake_actions(2)

    def run(model):
        loss, grads = jax.jit(jax.value_and_grad(model.compute_loss))(
            params, jax.random.key(1), obs, actions
        )
        sampled = jax.jit(model.sample_actions)(params, jax.random.key(2), obs)
        return float(loss), grads, np.asarray(sampled)

    return run, run(model)


# The training default's remat (20 s here) runs with the slow tests: make test's 10-minute bound.
@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.slow) if n == "remat saving nothing" else n
        for n in FAST_VARIANTS
    ],
)
def test_fast_variant_equals_the_reference_model(reference, name):
    run, (ref_loss, ref_grads, ref_sampled) = reference
    loss, grads, sampled = run(PanoVLAModel(dataclasses.replace(REFERENCE, **FAST_VARIANTS[name])))
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-5)
    flat_ref = jax.tree_util.tree_flatten_with_path(ref_grads)[0]
    flat = dict(jax.tree_util.tree_flatten_with_path(grads)[0])
    # Some gradients are zero up to rounding (softmax is blind to the key bias), so the absolute
    # tolerance also has a floor on the scale of the largest gradient.
    top = max(float(np.abs(np.asarray(g)).max()) for _, g in flat_ref)
    for path, g_ref in flat_ref:
        g_ref = np.asarray(g_ref)
        atol = max(1e-4 * float(np.abs(g_ref).max()), 1e-6 * top)
        np.testing.assert_allclose(
            np.asarray(flat[path]), g_ref, atol=atol, rtol=1e-3, err_msg=jax.tree_util.keystr(path)
        )
    np.testing.assert_allclose(sampled, ref_sampled, atol=1e-4)


def test_scan_unroll_is_validated():
    cfg = gemma.get_config("tiny_vlm")
    with pytest.raises(ValueError, match="scan_unroll"):
        gemma.Module(configs=[cfg], adarms=[False], scan_unroll=0)


def test_modulations_need_an_adaptive_expert_and_replace_the_condition():
    cfgs = [gemma.get_config("tiny_vlm"), gemma.get_config("tiny_action")]
    module = gemma.Module(configs=cfgs, adarms=[False, True], embed_dtype="float32", remat=False)
    params = _noisy_params(
        module.init(jax.random.key(0), method=gemma.Module.init_all_experts)["params"]
    )
    cond = jax.random.normal(jax.random.key(1), (3, 2, cfgs[1].width))  # [n steps, b, c]
    mods = module.apply({"params": params}, 1, cond, method=gemma.Module.modulations)
    depth, m = cfgs[1].depth, 3 * cfgs[1].width
    assert mods["pre_attention_norm"].shape == mods["pre_ffw_norm"].shape == (depth, 3, 2, m)
    assert mods["final_norm"].shape == (3, 2, m)
    x = jax.random.normal(jax.random.key(2), (2, 4, cfgs[1].width))
    positions = jnp.broadcast_to(jnp.arange(4), (2, 4))
    mask = jnp.ones((2, 4, 4), bool)
    ref, _ = module.apply({"params": params}, [None, x], positions, mask, [None, cond[1]])
    step = {k: (v[1] if k == "final_norm" else v[:, 1]) for k, v in mods.items()}
    out, _ = module.apply(
        {"params": params}, [None, x], positions, mask, [None, None], modulations=[None, step]
    )
    np.testing.assert_allclose(np.asarray(out[1]), np.asarray(ref[1]), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="no adaptive norms"):
        module.apply({"params": params}, 0, cond, method=gemma.Module.modulations)
    with pytest.raises(ValueError, match="no adarms_cond or modulations"):
        module.apply({"params": params}, [None, x], positions, mask, [None, None])
