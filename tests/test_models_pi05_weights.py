"""Loading π0.5-layout Orbax checkpoints and merging them into a larger PanoVLA params tree."""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from panovla_jax.models import gemma, pi05_weights, siglip

ACTION_DIM = 32  # the public model's padded action width


def _random_like(shapes, seed):
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: rng.normal(size=s.shape).astype(np.float32), shapes)


def _tree(experts: list[str], adarms: list[bool], extra: dict | None = None, seed: int = 0):
    """A params tree in the public π0.5 layout built from our modules' parameter shapes."""
    llm = gemma.Module(configs=[gemma.get_config(e) for e in experts], adarms=adarms, vocab_size=50)
    img = siglip.Module(variant="tiny/14", num_classes=llm.configs[0].width)
    action_width = llm.configs[1].width
    key = jax.random.key(0)

    def dense(features, inputs):
        return jax.eval_shape(nn.Dense(features).init, key, jnp.zeros((1, inputs)))["params"]

    shapes = {
        "PaliGemma": {
            "llm": jax.eval_shape(
                functools.partial(llm.init, method=gemma.Module.init_all_experts), key
            )["params"],
            "img": jax.eval_shape(img.init, key, jnp.zeros((1, 28, 28, 3)))["params"],
        },
        "action_in_proj": dense(action_width, ACTION_DIM),
        "action_out_proj": dense(ACTION_DIM, action_width),
        "time_mlp_in": dense(action_width, action_width),
        "time_mlp_out": dense(action_width, action_width),
        **(extra or {}),
    }
    return _random_like(shapes, seed)


@pytest.fixture(scope="module")
def trees():
    public = _tree(["tiny_vlm", "tiny_action"], [False, True], seed=0)
    extra = {
        "pano_encoder": {"conv": {"kernel": jax.ShapeDtypeStruct((3, 3, 3, 8), jnp.float32)}},
        "pano_adapter": {"kernel": jax.ShapeDtypeStruct((8, 48), jnp.float32)},
    }
    target = _tree(["tiny_vlm", "tiny_action", "tiny_pano"], [False, True, False], extra, seed=1)
    return public, target


def _flat(tree):
    return traverse_util.flatten_dict(tree, sep="/")


def test_roundtrip_and_merge_into_a_larger_model(trees, tmp_path):
    public, target = trees
    # Public checkpoints may store bfloat16; the merge casts to the model's float32.
    stored = jax.tree.map(lambda x: x.astype(jnp.bfloat16), public)
    pi05_weights.save_params_in_public_layout(tmp_path / "params", stored)
    loaded = pi05_weights.load_pi05_params(tmp_path / "params")

    flat_loaded, flat_stored = _flat(loaded), _flat(stored)
    assert flat_loaded.keys() == flat_stored.keys()
    for name, value in flat_stored.items():
        assert isinstance(flat_loaded[name], np.ndarray), name
        assert flat_loaded[name].dtype == jnp.bfloat16, name
        np.testing.assert_array_equal(flat_loaded[name], value)

    merged, missing = pi05_weights.merge_pi05_params(target, loaded)
    flat_merged, flat_target = _flat(merged), _flat(target)
    assert flat_merged.keys() == flat_target.keys()
    for name, value in flat_merged.items():
        assert value.dtype == np.float32, name
        if name in flat_stored:
            np.testing.assert_array_equal(value, flat_stored[name].astype(np.float32))
        else:
            np.testing.assert_array_equal(value, flat_target[name])
    assert missing == sorted(set(flat_target) - set(flat_stored))
    assert "PaliGemma/llm/layers/attn/q_einsum_2/w" in missing
    assert "PaliGemma/llm/final_norm_2/scale" in missing
    assert "pano_adapter/kernel" in missing
    assert not any(name.endswith("_1/w") or "img" in name for name in missing)


def test_a_wrong_shape_names_the_path(trees):
    public, target = trees
    bad = jax.tree.map(np.array, public)
    bad["PaliGemma"]["llm"]["layers"]["attn"]["q_einsum_1"]["w"] = np.zeros((2, 2, 64, 16))
    with pytest.raises(
        ValueError,
        match=r"^PaliGemma/llm/layers/attn/q_einsum_1/w: checkpoint \(2, 2, 64, 16\) "
        r"vs model \(2, 2, 32, 16\)$",
    ):
        pi05_weights.merge_pi05_params(target, bad)


def test_checkpoint_leaves_the_model_lacks(trees):
    public, target = trees
    extended = {**public, "state_proj": {"kernel": np.zeros((32, 32), np.float32)}}
    with pytest.raises(ValueError, match="^state_proj/kernel: in the checkpoint but not in"):
        pi05_weights.merge_pi05_params(target, extended)
    merged, _ = pi05_weights.merge_pi05_params(
        target, extended, allow_missing_prefixes=["state_proj"]
    )
    assert "state_proj" not in merged


def test_nnx_value_leaves_load_like_plain_ones(trees, tmp_path):
    public, _ = trees
    wrapped = jax.tree.map(lambda x: {"value": x}, public)
    pi05_weights.save_params_in_public_layout(tmp_path / "params", wrapped)
    loaded = pi05_weights.load_pi05_params(tmp_path / "params")
    flat_loaded, flat_public = _flat(loaded), _flat(public)
    assert flat_loaded.keys() == flat_public.keys()
    for name, value in flat_public.items():
        np.testing.assert_array_equal(flat_loaded[name], value)


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no params checkpoint"):
        pi05_weights.load_pi05_params(tmp_path / "nope")
