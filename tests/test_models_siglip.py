"""SigLIP image encoder: token counts, the public So400m/14 size, tiny forward passes."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from panovla_jax.models import siglip


def _shapes(module, image_shape):
    init = lambda key: module.init(key, jnp.zeros(image_shape, jnp.float32))
    return jax.eval_shape(init, jax.random.key(0))["params"]


def test_so400m_matches_the_public_encoder():
    params = _shapes(siglip.Module(variant="So400m/14", num_classes=2048), (1, 224, 224, 3))
    assert sum(math.prod(x.shape) for x in jax.tree.leaves(params)) == 414_803_696
    flat = traverse_util.flatten_dict(params, sep="/")
    assert flat["embedding/kernel"].shape == (14, 14, 3, 1152)
    assert flat["pos_embedding"].shape == (1, 256, 1152)
    block = "Transformer/encoderblock"
    assert flat[f"{block}/MultiHeadDotProductAttention_0/query/kernel"].shape == (27, 1152, 16, 72)
    assert flat[f"{block}/MlpBlock_0/Dense_0/kernel"].shape == (27, 1152, 4304)
    assert flat[f"{block}/LayerNorm_1/scale"].shape == (27, 1152)
    assert flat["Transformer/encoder_norm/scale"].shape == (1152,)
    assert flat["head/kernel"].shape == (1152, 2048)


def test_224_images_give_256_tokens():
    module = siglip.Module(variant="So400m/14", num_classes=2048)
    tokens, _ = jax.eval_shape(
        lambda: module.init_with_output(jax.random.key(0), jnp.zeros((2, 224, 224, 3)))[0]
    )
    assert tokens.shape == (2, 256, 2048)


@pytest.fixture(scope="module")
def tiny():
    module = siglip.Module(
        variant="tiny/14", num_classes=24, dtype_mm="float32", head_zeroinit=False
    )
    variables = jax.jit(module.init)(jax.random.key(0), jnp.zeros((1, 28, 28, 3)))
    return module, variables, jax.jit(module.apply)


def test_tiny_forward_gives_one_token_per_patch(tiny):
    module, variables, apply = tiny
    images = np.random.default_rng(0).uniform(-1, 1, size=(3, 28, 28, 3)).astype(np.float32)
    tokens, out = apply(variables, images)
    assert tokens.shape == (3, 4, 24)
    assert out["stem"].shape == (3, 2, 2, 32)
    assert out["encoded"].shape == (3, 4, 32)
    assert np.all(np.isfinite(tokens))
    # Images are encoded independently: each token set depends on its own image only.
    tokens_0, _ = apply(variables, images[:1])
    np.testing.assert_allclose(tokens[:1], tokens_0, atol=1e-5)
    # The pixels of one patch reach every token (global attention), not only their own.
    changed = images.copy()
    changed[0, :14, :14] = -images[0, :14, :14]
    tokens_changed, _ = apply(variables, changed)
    assert np.all(np.abs(tokens_changed[0] - tokens[0]).max(axis=-1) > 1e-4)


def test_learned_position_embedding_is_sized_at_init(tiny):
    module, variables, _ = tiny
    assert variables["params"]["pos_embedding"].shape == (1, 4, 32)
    with pytest.raises(ValueError, match="4 tokens but the image gives 4x4 = 16 patches"):
        module.apply(variables, jnp.zeros((1, 56, 56, 3)))


def test_bad_variant_and_image_are_clear_errors():
    with pytest.raises(ValueError, match="unknown SigLIP variant 'So400m-14'"):
        siglip.decode_variant("So400m-14")
    assert siglip.decode_variant("So400m/14") == siglip.SiglipConfig(1152, 27, 4304, 16, 14)
    with pytest.raises(ValueError, match=r"images \[b, h, w, 3\]"):
        siglip.Module(variant="tiny/14").init(jax.random.key(0), jnp.zeros((1, 28, 28)))
