"""Multi-expert Gemma: block-causal masking, KV-cache equivalence, parameter counts, configs."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from panovla_jax.models import gemma

B = 2
# Semantic token order of one PanoVLA pass: prefix (VLM, expert 0), panorama block (expert 2),
# action block (expert 1). The Module concatenates tokens in EXPERT order (0, 1, 2), so the
# full-pass mask and positions are the semantic ones permuted into that order.
T_PREFIX, T_PANO, T_ACTION = 6, 4, 3
PREFIX = slice(0, T_PREFIX)
PANO = slice(T_PREFIX, T_PREFIX + T_PANO)
ACTION = slice(T_PREFIX + T_PANO, T_PREFIX + T_PANO + T_ACTION)
_SEMANTIC = np.arange(T_PREFIX + T_PANO + T_ACTION)
EXPERT_ORDER = np.concatenate([_SEMANTIC[PREFIX], _SEMANTIC[ACTION], _SEMANTIC[PANO]])
REAL_PREFIX = np.array([4, 6])  # batch 0 has 2 padding tokens at the end of its prefix


def semantic_layout():
    """input_mask [b, T], ar_mask [T] in semantic order."""
    t = T_PREFIX + T_PANO + T_ACTION
    input_mask = np.ones((B, t), bool)
    input_mask[0, REAL_PREFIX[0] : T_PREFIX] = False
    ar = np.zeros(t, bool)
    ar[PANO.start] = True
    ar[ACTION.start] = True
    return input_mask, ar


def random_params(module):
    """Random values for every parameter (no zero-initialised norms or closed adaRMS gates,
    which would hide the dependencies these tests look for); numpy-filled, since compiling the
    real initialiser costs more than all the tests here."""
    init = functools.partial(module.init, method=gemma.Module.init_all_experts)
    shapes = jax.eval_shape(init, jax.random.key(0))["params"]
    rng = np.random.default_rng(0)

    def fill(path, leaf):
        if path[-1].key in ("scale", "bias"):
            std = 0.1
        else:  # weights: about unit-variance outputs (fan-in is the second-to-last axis)
            std = leaf.shape[-2] ** -0.5
        return (std * rng.normal(size=leaf.shape)).astype(leaf.dtype)

    return jax.tree_util.tree_map_with_path(fill, shapes)


@pytest.fixture(scope="module")
def model():
    configs = [gemma.get_config(v) for v in ("tiny_vlm", "tiny_action", "tiny_pano")]
    module = gemma.Module(
        configs=configs, adarms=[False, True, False], vocab_size=100, embed_dtype="float32"
    )
    params = random_params(module)

    input_mask, ar = semantic_layout()
    mask_sem = np.asarray(gemma.make_attn_mask(input_mask, ar))
    pos_sem = np.asarray(gemma.positions_from_mask(input_mask))
    rng = np.random.default_rng(0)
    inputs = {
        "x0": rng.normal(size=(B, T_PREFIX, configs[0].width)).astype(np.float32),
        "x1": rng.normal(size=(B, T_ACTION, configs[1].width)).astype(np.float32),
        "x2": rng.normal(size=(B, T_PANO, configs[2].width)).astype(np.float32),
        "cond": rng.normal(size=(B, configs[1].width)).astype(np.float32),
    }

    @functools.partial(jax.jit, static_argnames="attn_impl")
    def full(params, x0, x1, x2, cond, positions, mask, attn_impl="einsum"):
        m = module.clone(attn_impl=attn_impl)
        return m.apply({"params": params}, [x0, x1, x2], positions, mask, [None, cond, None])

    @jax.jit
    def cached(params, x0, x1, x2, cond):
        apply = functools.partial(module.apply, {"params": params})
        (p, _, _), cache = apply([x0, None, None], pos_sem[:, PREFIX], mask_sem[:, PREFIX, PREFIX])
        (_, _, z), cache = apply(
            [None, None, x2],
            pos_sem[:, PANO],
            mask_sem[:, PANO, : PANO.stop],
            kv_cache=cache,
        )
        (_, a, _), _ = apply(
            [None, x1, None],
            pos_sem[:, ACTION],
            mask_sem[:, ACTION, :],
            adarms_cond=[None, cond, None],
            kv_cache=cache,
        )
        return (p, a, z), cache

    def run_full(**changes):
        args = {**inputs, **changes}
        positions = args.pop("positions", pos_sem)
        (p, a, z), cache = full(
            args.get("params", params),
            args["x0"],
            args["x1"],
            args["x2"],
            args["cond"],
            positions[:, EXPERT_ORDER],
            mask_sem[:, EXPERT_ORDER][:, :, EXPERT_ORDER],
            attn_impl=args.get("attn_impl", "einsum"),
        )
        return np.asarray(p), np.asarray(a), np.asarray(z), cache

    return {
        "module": module,
        "params": params,
        "inputs": inputs,
        "run_full": run_full,
        "cached": cached,
        "mask_sem": mask_sem,
        "pos_sem": pos_sem,
    }


def _real_prefix(p):
    return [p[b, : REAL_PREFIX[b]] for b in range(B)]


def assert_same(a, b):
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)


def assert_changed(a, b):
    assert np.max(np.abs(np.asarray(a) - np.asarray(b))) > 1e-3


def test_later_blocks_never_change_earlier_ones(model):
    p, a, z, _ = model["run_full"]()
    rng = np.random.default_rng(1)
    # A different action block (tokens and time condition) changes only the action outputs.
    p2, a2, z2, _ = model["run_full"](
        x1=rng.normal(size=model["inputs"]["x1"].shape).astype(np.float32),
        cond=rng.normal(size=model["inputs"]["cond"].shape).astype(np.float32),
    )
    for real, real2 in zip(_real_prefix(p), _real_prefix(p2)):
        assert_same(real, real2)
    assert_same(z, z2)
    assert_changed(a, a2)
    # A different panorama block leaves the prefix alone but reaches the action block.
    p3, a3, z3, _ = model["run_full"](
        x2=rng.normal(size=model["inputs"]["x2"].shape).astype(np.float32)
    )
    for real, real3 in zip(_real_prefix(p), _real_prefix(p3)):
        assert_same(real, real3)
    assert_changed(z, z3)
    assert_changed(a, a3)


def test_earlier_blocks_change_later_ones(model):
    p, a, z, _ = model["run_full"]()
    x0 = model["inputs"]["x0"].copy()
    x0[:, 0] += 1.0  # the first prefix token is real in every batch element
    p2, a2, z2, _ = model["run_full"](x0=x0)
    assert_changed(p, p2)
    for b in range(B):
        assert_changed(z[b], z2[b])
        assert_changed(a[b], a2[b])


def test_padding_has_no_influence(model):
    p, a, z, _ = model["run_full"]()
    x0 = model["inputs"]["x0"].copy()
    x0[0, REAL_PREFIX[0] :] = 100.0  # batch 0's padding tokens
    p2, a2, z2, _ = model["run_full"](x0=x0)
    for real, real2 in zip(_real_prefix(p), _real_prefix(p2)):
        assert_same(real, real2)
    assert_same(z, z2)
    assert_same(a, a2)


def test_only_relative_positions_matter(model):
    p, a, z, _ = model["run_full"]()
    p2, a2, z2, _ = model["run_full"](positions=model["pos_sem"] + 7)
    for real, real2 in zip(_real_prefix(p), _real_prefix(p2)):
        np.testing.assert_allclose(real, real2, atol=1e-4)
    np.testing.assert_allclose(z, z2, atol=1e-4)
    np.testing.assert_allclose(a, a2, atol=1e-4)
    # Moving the action block further from the rest does change it.
    shifted = model["pos_sem"].copy()
    shifted[:, ACTION] += 3
    _, a3, _, _ = model["run_full"](positions=shifted)
    assert_changed(a, a3)


def test_rope_rotates_half_split_pairs():
    # head_dim 4: pairs (x0, x2) turn by p rad, (x1, x3) by p / 10000**(2/4) = p / 100.
    x = np.array([1.0, 2.0, 3.0, 4.0], np.float32).reshape(1, 1, 1, 4)
    p = 0.7
    out = np.asarray(gemma.apply_rope(jnp.asarray(x), jnp.array([[p]]))).reshape(4)
    c0, s0, c1, s1 = np.cos(p), np.sin(p), np.cos(p / 100), np.sin(p / 100)
    expected = [1 * c0 - 3 * s0, 2 * c1 - 4 * s1, 3 * c0 + 1 * s0, 4 * c1 + 2 * s1]
    np.testing.assert_allclose(out, expected, rtol=1e-6)


def test_closed_adarms_gates_cut_the_action_expert_off(model):
    # Zeroing the gate third of every adaptive pre-norm's modulation closes both residual
    # branches of the action expert: its output is then its final norm of its own input.
    params = jax.tree.map(np.array, model["params"])
    width = model["module"].configs[1].width
    for norm in ("pre_attention_norm_1", "pre_ffw_norm_1"):
        dense = params["layers"][norm]["Dense_0"]
        dense["kernel"][..., 2 * width :] = 0.0
        dense["bias"][..., 2 * width :] = 0.0
    x0 = model["inputs"]["x0"] + 1.0
    _, a, _, _ = model["run_full"](params=params)
    _, a2, _, _ = model["run_full"](params=params, x0=x0)
    assert_same(a, a2)
    _, a3, _, _ = model["run_full"](x0=x0)
    assert_changed(a, a3)


def test_kv_cache_passes_equal_one_full_pass(model):
    p, a, z, (k_full, v_full) = model["run_full"]()
    inputs = model["inputs"]
    (pc, ac, zc), (k, v) = model["cached"](
        model["params"], inputs["x0"], inputs["x1"], inputs["x2"], inputs["cond"]
    )
    for real, real_c in zip(_real_prefix(p), _real_prefix(np.asarray(pc))):
        np.testing.assert_allclose(real, real_c, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(z, zc, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(a, ac, rtol=1e-5, atol=1e-5)

    # The cache after the panorama pass holds prefix then panorama K/V, as in the full pass.
    config = model["module"].configs[0]
    assert k.shape == (config.depth, B, T_PREFIX + T_PANO, config.num_kv_heads, config.head_dim)
    full_order_of_cache = np.concatenate(
        [np.arange(T_PREFIX), T_PREFIX + T_ACTION + np.arange(T_PANO)]
    )
    for b in range(B):
        real = np.r_[np.arange(REAL_PREFIX[b]), T_PREFIX + np.arange(T_PANO)]
        for cache, full_cache in ((k, k_full), (v, v_full)):
            np.testing.assert_allclose(
                np.asarray(cache)[:, b, real],
                np.asarray(full_cache)[:, b, full_order_of_cache[real]],
                rtol=1e-5,
                atol=1e-5,
            )


def test_xla_attention_matches_einsum(model):
    p, a, z, _ = model["run_full"]()
    p2, a2, z2, _ = model["run_full"](attn_impl="xla")
    for real, real2 in zip(_real_prefix(p), _real_prefix(p2)):
        np.testing.assert_allclose(real, real2, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(z, z2, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(a, a2, rtol=1e-5, atol=1e-5)


def test_call_validates_inputs(model):
    module, params, inputs = model["module"], model["params"], model["inputs"]
    apply = functools.partial(module.apply, {"params": params})
    pos = model["pos_sem"][:, PREFIX]
    mask = model["mask_sem"][:, PREFIX, PREFIX]
    with pytest.raises(ValueError, match="mask has shape"):
        apply([inputs["x0"], None, None], pos, mask[:, :, :-1])
    with pytest.raises(ValueError, match="expert 1 uses adaRMS"):
        apply([None, inputs["x1"], None], pos[:, :T_ACTION], mask[:, :T_ACTION, :T_ACTION])
    with pytest.raises(ValueError, match=r"expert 0: embedded has shape"):
        apply([inputs["x2"], None, None], pos[:, :T_PANO], mask[:, :T_PANO, :T_PANO])


def _shapes(configs, adarms):
    module = gemma.Module(configs=configs, adarms=adarms)
    init = functools.partial(module.init, method=gemma.Module.init_all_experts)
    return jax.eval_shape(init, jax.random.key(0))["params"]


def test_parameter_counts_match_public_models():
    c = gemma.get_config
    assert gemma.param_count_by_expert(_shapes([c("gemma_2b")], [False])) == {0: 2_508_531_712}
    counts = gemma.param_count_by_expert(
        _shapes([c("gemma_2b"), c("gemma_300m"), c("gemma_300m")], [False, False, True])
    )
    assert counts == {0: 2_508_531_712, 1: 311_464_960, 2: 427_932_672}


def test_parameter_tree_uses_public_names():
    c = gemma.get_config
    shapes = _shapes([c("gemma_2b"), c("gemma_300m"), c("pano_100m")], [False, True, False])
    layers, attn = shapes["layers"], shapes["layers"]["attn"]
    assert shapes["embedder"]["input_embedding"].shape == (257_152, 2048)
    assert attn["q_einsum_1"]["w"].shape == (18, 8, 1024, 256)
    assert attn["kv_einsum_1"]["w"].shape == (18, 2, 1, 1024, 256)
    assert attn["attn_vec_einsum_2"]["w"].shape == (18, 8, 256, 512)
    assert layers["mlp"]["gating_einsum"].shape == (18, 2, 2048, 16384)
    assert layers["mlp_2"]["linear"].shape == (18, 2048, 512)
    assert layers["pre_attention_norm"]["scale"].shape == (18, 2048)
    assert layers["pre_ffw_norm_1"]["Dense_0"]["kernel"].shape == (18, 1024, 3072)
    assert shapes["final_norm_1"]["Dense_0"]["bias"].shape == (3072,)
    assert shapes["final_norm_2"]["scale"].shape == (512,)
    assert all(v.dtype == jnp.float32 for v in jax.tree.leaves(shapes))


@pytest.mark.parametrize("variant, nominal", [
    ("pano_50m", 50e6), ("pano_100m", 100e6), ("pano_200m", 200e6), ("pano_300m", 300e6),
])  # fmt: skip
def test_panorama_experts_match_their_names(variant, nominal):
    c = gemma.get_config
    counts = gemma.param_count_by_expert(
        _shapes([c("gemma_2b"), c("gemma_300m"), c(variant)], [False, True, False])
    )
    assert abs(counts[2] - nominal) / nominal < 0.05, counts[2]


def test_make_attn_mask_is_block_causal():
    input_mask = np.array([[True, True, False, True, True, True]])
    ar = np.array([False, False, False, True, True, False])  # blocks: {0,1,2}, {3}, {4,5}
    mask = np.asarray(gemma.make_attn_mask(input_mask, ar))
    expected = np.array(
        [
            [1, 1, 0, 0, 0, 0],
            [1, 1, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 0],  # padding attends nowhere
            [1, 1, 0, 1, 0, 0],
            [1, 1, 0, 1, 1, 1],
            [1, 1, 0, 1, 1, 1],
        ],
        bool,
    )
    np.testing.assert_array_equal(mask, expected[None])
    # A per-example ar_mask gives the same result.
    np.testing.assert_array_equal(gemma.make_attn_mask(input_mask, ar[None]), mask)
    np.testing.assert_array_equal(gemma.positions_from_mask(input_mask), [[0, 1, 1, 2, 3, 4]])


def test_config_errors_are_clear():
    c = gemma.get_config
    with pytest.raises(ValueError, match="unknown Gemma variant 'gemma_7b'.*gemma_2b"):
        c("gemma_7b")
    with pytest.raises(ValueError, match="share depth"):
        gemma.Module(configs=[c("gemma_2b"), c("tiny_action")], adarms=[False, True])
    with pytest.raises(ValueError, match="share head_dim"):
        odd = gemma.GemmaConfig(
            width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=32
        )
        gemma.Module(configs=[c("tiny_vlm"), odd], adarms=[False, False])
    with pytest.raises(ValueError, match="adarms has 1 entries"):
        gemma.Module(configs=[c("tiny_vlm"), c("tiny_action")], adarms=[False])
    with pytest.raises(ValueError, match="attention implementation"):
        gemma.Module(configs=[c("tiny_vlm")], adarms=[False], attn_impl="flash")
    assert c("dummy") == gemma.GemmaConfig(64, 4, 128, 8, 1, 16)


def test_cpu_ablation_experts_follow_the_full_sizes_pattern_and_combine():
    from experiments import configs as train_configs

    sizes = train_configs.PANO_EXPERT_SIZES
    full = [gemma.get_config(f"pano_{s}") for s in sizes]
    tiny = [gemma.get_config(v) for v in train_configs.CPU_PANO_EXPERTS]
    for field in ("width", "mlp_dim"):
        assert [getattr(c, field) / getattr(full[1], field) for c in full] == [
            getattr(c, field) / getattr(tiny[1], field) for c in tiny
        ]
    base = [gemma.get_config("tiny_vlm"), gemma.get_config("mini_action")]
    for c in tiny:
        gemma.validate_experts([*base, c], [False, True, False])
