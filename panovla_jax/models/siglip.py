"""SigLIP vision transformer (big_vision ViT layout), compatible with PaliGemma / π0.5 weights.

An image is cut into non-overlapping patches by a strided convolution, given a learned position
embedding, run through pre-LayerNorm encoder blocks and a final LayerNorm, and (with
num_classes > 0) projected per token by a Dense head to the VLM width. With pool_type "none"
every patch stays a token: a 224x224 image at patch 14 gives 16 x 16 = 256 tokens.

Parameter names mirror big_vision / openpi (``embedding``, ``pos_embedding``,
``Transformer/encoderblock/...`` scanned with a leading depth axis, ``Transformer/encoder_norm``,
``head``), so public checkpoints load.

Einsum axis letters used in this module: none (all products are flax Dense/Conv/attention).
"""

from __future__ import annotations

import dataclasses
import functools
import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

# "einsum": flax's default attention (the reference); "xla" / "cudnn": the named implementation
# of jax.nn.dot_product_attention ("cudnn" is the fused flash kernel, bf16/fp16 only); "auto":
# cuDNN on a GPU in bf16/fp16 (it won SigLIP's kernel 2.5x forward and 1.5x forward+backward,
# and sampling by 0.49 ms: experiments/BENCHMARKS.md), else flax's.
ATTENTION_IMPLEMENTATIONS = ("auto", "einsum", "xla", "cudnn")


def choose_attention(implementation: str, backend: str, dtype) -> str:
    """The kernel "auto" stands for on this backend and matmul dtype (others pass through)."""
    if implementation != "auto":
        return implementation
    fused = backend in ("gpu", "cuda") and jnp.dtype(dtype) in (jnp.bfloat16, jnp.float16)
    return "cudnn" if fused else "einsum"


def _fused_attention(query: Array, key: Array, value: Array, *, implementation: str) -> Array:
    """[b, n, heads, h] queries/keys/values -> [b, n, heads, h]; scale h**-0.5, no mask."""
    return jax.nn.dot_product_attention(query, key, value, implementation=implementation)


@dataclasses.dataclass(frozen=True)
class SiglipConfig:
    width: int  # token width
    depth: int  # number of encoder blocks
    mlp_dim: int  # hidden width of each block's MLP
    num_heads: int  # attention heads (width must divide by it)
    patch_size: int  # square patch side in pixels


# Size names as in big_vision: (width, depth, mlp_dim, num_heads).
SIZES: dict[str, tuple[int, int, int, int]] = {
    "tiny": (32, 2, 64, 2),  # for tests
    "mini": (128, 4, 512, 4),  # the `small` tier's image encoder
    "S": (384, 12, 1536, 6),
    "B": (768, 12, 3072, 12),
    "L": (1024, 24, 4096, 16),
    "So400m": (1152, 27, 4304, 16),  # the PaliGemma / π0.5 image encoder
}


def decode_variant(variant: str) -> SiglipConfig:
    """A variant name "<size>/<patch>", e.g. "So400m/14", to its config."""
    match = re.fullmatch(r"([A-Za-z0-9]+)/(\d+)", variant)
    if not match or match.group(1) not in SIZES:
        raise ValueError(
            f"unknown SigLIP variant {variant!r}; expected '<size>/<patch>' with size one of "
            f"{', '.join(SIZES)} (e.g. 'So400m/14')"
        )
    width, depth, mlp_dim, num_heads = SIZES[match.group(1)]
    return SiglipConfig(width, depth, mlp_dim, num_heads, int(match.group(2)))


def sincos_posemb_2d(h: int, w: int, width: int, temperature: float = 10_000.0) -> np.ndarray:
    """Fixed 2-D sin-cos position embedding [1, h*w, width] (MoCo v3 style)."""
    if width % 4:
        raise ValueError(f"sincos2d position embedding needs width divisible by 4, got {width}")
    y, x = np.mgrid[:h, :w]
    omega = 1.0 / temperature ** (np.arange(width // 4) / (width // 4 - 1 or 1))
    y = y.reshape(-1)[:, None] * omega[None]
    x = x.reshape(-1)[:, None] * omega[None]
    emb = np.concatenate([np.sin(x), np.cos(x), np.sin(y), np.cos(y)], axis=1)
    return emb[None].astype(np.float32)


class MlpBlock(nn.Module):
    """Two Dense layers with a tanh-gelu between them."""

    mlp_dim: int  # hidden width
    dtype_mm: str  # matmul dtype

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """x: [b, n, c] -> [b, n, c]."""
        inits = dict(
            kernel_init=nn.initializers.xavier_uniform(),
            bias_init=nn.initializers.normal(stddev=1e-6),
        )
        y = nn.Dense(self.mlp_dim, dtype=self.dtype_mm, **inits)(x)
        y = nn.gelu(y, approximate=True)
        return nn.Dense(x.shape[-1], dtype=self.dtype_mm, **inits)(y)


class Encoder1DBlock(nn.Module):
    """Pre-LayerNorm transformer block."""

    mlp_dim: int  # MLP hidden width
    num_heads: int  # attention heads
    dropout: float  # dropout rate after attention and MLP
    deterministic: bool  # True disables dropout (inference)
    dtype_mm: str  # matmul dtype
    attn_impl: str = "auto"  # one of ATTENTION_IMPLEMENTATIONS

    @nn.compact
    def __call__(self, x: Array) -> tuple[Array, None]:
        """x: [b, n, c] -> ([b, n, c], None); the None is nn.scan's (empty) per-step output."""
        y = nn.LayerNorm(dtype=self.dtype_mm)(x)
        fused = {}
        impl = choose_attention(self.attn_impl, jax.default_backend(), self.dtype_mm)
        if impl != "einsum":
            fused["attention_fn"] = functools.partial(_fused_attention, implementation=impl)
        y = nn.MultiHeadDotProductAttention(
            num_heads=self.num_heads,
            kernel_init=nn.initializers.xavier_uniform(),
            deterministic=True,
            dtype=self.dtype_mm,
            **fused,
        )(y, y)
        y = nn.Dropout(rate=self.dropout)(y, self.deterministic)
        x = x + y
        y = nn.LayerNorm(dtype=self.dtype_mm)(x)
        y = MlpBlock(mlp_dim=self.mlp_dim, dtype_mm=self.dtype_mm)(y)
        y = nn.Dropout(rate=self.dropout)(y, self.deterministic)
        return x + y, None


class Encoder(nn.Module):
    """Stack of encoder blocks followed by the final LayerNorm."""

    depth: int  # number of blocks
    mlp_dim: int  # MLP hidden width
    num_heads: int  # attention heads
    dropout: float  # dropout rate
    deterministic: bool  # True disables dropout
    scan: bool  # scan blocks (params stacked with a leading depth axis) instead of unrolling
    remat: bool  # rematerialise each block in the backward pass
    remat_policy: str  # name in jax.checkpoint_policies
    dtype_mm: str  # matmul dtype
    attn_impl: str = "auto"  # one of ATTENTION_IMPLEMENTATIONS

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """x: [b, n, c] -> [b, n, c]."""
        block = Encoder1DBlock
        if self.remat:
            block = nn.remat(
                block,
                prevent_cse=not self.scan,
                policy=getattr(jax.checkpoint_policies, self.remat_policy),
            )
        kwargs = dict(
            mlp_dim=self.mlp_dim,
            num_heads=self.num_heads,
            dropout=self.dropout,
            deterministic=self.deterministic,
            dtype_mm=self.dtype_mm,
            attn_impl=self.attn_impl,
        )
        if self.scan:
            x, _ = nn.scan(
                block,
                variable_axes={"params": 0},
                split_rngs={"params": True, "dropout": True},
                length=self.depth,
            )(name="encoderblock", **kwargs)(x)
        else:
            for i in range(self.depth):
                x, _ = block(name=f"encoderblock_{i}", **kwargs)(x)
        return nn.LayerNorm(name="encoder_norm")(x)


class Module(nn.Module):
    """SigLIP ViT image encoder."""

    variant: str = "So400m/14"  # "<size>/<patch>", see SIZES
    num_classes: int = 0  # head output width (the VLM width); 0 = no head
    pool_type: str = "none"  # "none" keeps every patch token; "gap" averages them to one token
    posemb: str = "learn"  # "learn" (sized from the input at init) or "sincos2d"
    head_zeroinit: bool = True  # zero-initialise the head kernel
    dropout: float = 0.0  # dropout rate inside the encoder (used when train=True)
    scan: bool = True  # scan the encoder blocks
    remat: bool = True  # rematerialise each encoder block
    remat_policy: str = "nothing_saveable"  # name in jax.checkpoint_policies
    dtype_mm: str = "bfloat16"  # matmul dtype inside the encoder and head
    attn_impl: str = "auto"  # attention kernel, one of ATTENTION_IMPLEMENTATIONS

    @nn.compact
    def __call__(self, image: Array, train: bool = False) -> tuple[Array, dict[str, Array]]:
        """image: [b, h, w, 3] float in [-1, 1] -> (tokens [b, n, num_classes or width], dict).

        n = (h // patch) * (w // patch) for pool_type "none", 1 for "gap". The dict holds
        intermediates: "stem" [b, h', w', width] patch embeddings, "encoded" [b, h'*w', width]
        encoder output, "pre_logits" [b, n, width] the pooled tokens before the head.
        """
        config = decode_variant(self.variant)
        if self.attn_impl not in ATTENTION_IMPLEMENTATIONS:
            raise ValueError(
                f"unknown SigLIP attention implementation {self.attn_impl!r}; "
                f"choose one of {ATTENTION_IMPLEMENTATIONS}"
            )
        if image.ndim != 4 or image.shape[-1] != 3:
            raise ValueError(f"SigLIP expects images [b, h, w, 3], got shape {image.shape}")
        p = config.patch_size
        if image.shape[1] < p or image.shape[2] < p:
            raise ValueError(f"image {image.shape[1]}x{image.shape[2]} is smaller than patch {p}")
        out: dict[str, Array] = {}
        x = nn.Conv(
            config.width,
            (p, p),
            strides=(p, p),
            padding="VALID",
            name="embedding",
            dtype=jnp.float32,
        )(jnp.asarray(image, jnp.float32))
        out["stem"] = x
        b, h, w, c = x.shape
        x = x.reshape(b, h * w, c)
        if self.posemb == "learn":
            if self.has_variable("params", "pos_embedding"):
                stored = self.get_variable("params", "pos_embedding").shape[1]
                if stored != h * w:
                    raise ValueError(
                        f"learned position embedding has {stored} tokens but the image gives "
                        f"{h}x{w} = {h * w} patches"
                    )
            pos = self.param(
                "pos_embedding",
                nn.initializers.normal(stddev=1 / np.sqrt(c)),
                (1, h * w, c),
                jnp.float32,
            )
        elif self.posemb == "sincos2d":
            pos = sincos_posemb_2d(h, w, c)
        else:
            raise ValueError(f"unknown posemb {self.posemb!r}; choose 'learn' or 'sincos2d'")
        x = x + pos
        x = nn.Dropout(rate=self.dropout)(x, not train)
        x = Encoder(
            depth=config.depth,
            mlp_dim=config.mlp_dim,
            num_heads=config.num_heads,
            dropout=self.dropout,
            deterministic=not train,
            scan=self.scan,
            remat=self.remat,
            remat_policy=self.remat_policy,
            dtype_mm=self.dtype_mm,
            attn_impl=self.attn_impl,
            name="Transformer",
        )(x.astype(self.dtype_mm))
        out["encoded"] = x
        if self.pool_type == "gap":
            x = jnp.mean(x, axis=1, keepdims=True)
        elif self.pool_type != "none":
            raise ValueError(f"unknown pool_type {self.pool_type!r}; choose 'none' or 'gap'")
        out["pre_logits"] = x
        if self.num_classes:
            kernel_init = (
                nn.initializers.zeros_init()
                if self.head_zeroinit
                else nn.initializers.lecun_normal()
            )
            x = nn.Dense(
                self.num_classes, dtype=self.dtype_mm, kernel_init=kernel_init, name="head"
            )(x)
        return x, out
