"""Multi-expert Gemma transformer (Mixture-of-Transformers), compatible with π0/π0.5 checkpoints.

Several experts (expert 0 = the PaliGemma VLM, expert 1 = the action expert, expert 2 = the
panorama expert) each own their norms, projections and MLP, but every layer runs ONE attention
over the concatenation of all present experts' tokens. The tokens of a pass are concatenated in
expert order (expert 0's first), and ``positions`` and ``mask`` index that concatenated order.

Parameter names mirror the public openpi tree (expert 0 unsuffixed, expert i > 0 suffixed
``_i``), so public PaliGemma / π0.5 weights load directly.

Einsum axis letters used in this module:
    b  batch
    t  query tokens (the tokens of this pass)
    s  key/value tokens (cached tokens + the tokens of this pass)
    n  query heads
    k  key/value heads
    g  query heads per key/value head (n = k * g)
    h  head dim
    d  model width of one expert
    f  MLP hidden dim of one expert
    l  layers (the leading axis of scanned parameters and of the KV cache)
    j  which of the key/value pair (2) in the stacked kv projection
    c  width of an adaRMS condition vector
    m  adaRMS modulation (scale, shift, gate concatenated: 3 * d)
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array
# Per layer post-RoPE keys and values, stacked over layers: ([l, b, s, k, h], [l, b, s, k, h]).
KVCache = tuple[Array, Array]
# One adaRMS expert's modulations, computed ahead from its condition (`Module.modulations`):
# {"pre_attention_norm": [l, ..., m], "pre_ffw_norm": [l, ..., m], "final_norm": [..., m]}.
Modulations = dict[str, Array]
_ADARMS_NORMS = ("pre_attention_norm", "pre_ffw_norm")

PALIGEMMA_VOCAB_SIZE = 257_152
ROPE_MAX_WAVELENGTH = 10_000
# Masked logits are set to this before the softmax; finite so a fully masked (padding) query row
# still gives a finite uniform distribution instead of NaNs.
_MASKED_LOGIT = -2.3819763e38
_RMS_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    width: int  # model (residual stream) width d
    depth: int  # number of transformer layers
    mlp_dim: int  # hidden width f of the GeGLU MLP
    num_heads: int  # query heads n
    num_kv_heads: int  # key/value heads k (1 = multi-query attention)
    head_dim: int  # per-head width h


VARIANTS: dict[str, GemmaConfig] = {
    # PaliGemma's language model: the VLM expert.
    "gemma_2b": GemmaConfig(2048, 18, 16384, 8, 1, 256),
    # The π0 / π0.5 action expert.
    "gemma_300m": GemmaConfig(1024, 18, 4096, 8, 1, 256),
    # Panorama experts: only width and MLP dim vary; the attention geometry must match the VLM's.
    "pano_50m": GemmaConfig(256, 18, 2048, 8, 1, 256),
    "pano_100m": GemmaConfig(512, 18, 2048, 8, 1, 256),
    "pano_200m": GemmaConfig(1024, 18, 2048, 8, 1, 256),
    "pano_300m": GemmaConfig(1024, 18, 4096, 8, 1, 256),
    # The size at which the public implementation is usually tested.
    "dummy": GemmaConfig(64, 4, 128, 8, 1, 16),
    # The `small` tier (≈ 5-15 M parameters a model): trains in minutes on one GPU, fits the
    # closed-loop learning runs of experiments/RESULTS.md; shares depth/heads/head dim.
    "small_vlm": GemmaConfig(256, 4, 1024, 4, 1, 64),
    "small_action": GemmaConfig(128, 4, 512, 4, 1, 64),
    "small_pano": GemmaConfig(192, 4, 768, 4, 1, 64),
    # Tiny variants for tests (they share depth/heads/head dim, so they combine).
    "tiny_vlm": GemmaConfig(64, 2, 128, 2, 1, 16),
    "tiny_action": GemmaConfig(32, 2, 64, 2, 1, 16),
    "tiny_pano": GemmaConfig(48, 2, 96, 2, 1, 16),
    # A wider action expert in the tiny geometry: the CPU recipe's (experiments/RESULTS.md).
    "mini_action": GemmaConfig(128, 2, 512, 2, 1, 16),
    # The CPU recipe's geometry at twice the depth (all experts of a model share the depth):
    # the capacity question of the privileged control (experiments/RESULTS.md, 2026-12-24).
    "tiny_vlm_d4": GemmaConfig(64, 4, 128, 2, 1, 16),
    "mini_action_d4": GemmaConfig(128, 4, 512, 2, 1, 16),
    # The tiny geometry with a key/value channel 4x as wide: two key/value heads of width 32
    # per layer instead of one of 16. It is the only path from the prefix and the panorama
    # expert to the action expert (experiments/RESULTS.md).
    "tiny_vlm_kv2x32": GemmaConfig(64, 2, 128, 4, 2, 32),
    "mini_action_kv2x32": GemmaConfig(128, 2, 512, 4, 2, 32),
    "tiny_pano_kv2x32": GemmaConfig(48, 2, 96, 4, 2, 32),
    # The expert-size ablation at the CPU tier: pano_50m..pano_300m's pattern (widths 1:2:4:4,
    # MLP 1:1:1:2) around tiny_pano as the 100M point; 9, 18, 37, 65 K parameters a layer.
    "tiny_pano_50m": GemmaConfig(24, 2, 96, 2, 1, 16),
    "tiny_pano_100m": GemmaConfig(48, 2, 96, 2, 1, 16),
    "tiny_pano_200m": GemmaConfig(96, 2, 96, 2, 1, 16),
    "tiny_pano_300m": GemmaConfig(96, 2, 192, 2, 1, 16),
}


def get_config(variant: str) -> GemmaConfig:
    """The config of a named variant; unknown names raise a ValueError listing the known ones."""
    if variant not in VARIANTS:
        raise ValueError(
            f"unknown Gemma variant {variant!r}; known variants: {', '.join(sorted(VARIANTS))}"
        )
    return VARIANTS[variant]


def validate_experts(configs: Sequence[GemmaConfig], adarms: Sequence[bool]) -> None:
    """Raise a ValueError unless the experts can share one attention."""
    if not configs:
        raise ValueError("a Gemma Module needs at least one expert config")
    if len(adarms) != len(configs):
        raise ValueError(
            f"adarms has {len(adarms)} entries but there are {len(configs)} expert configs"
        )
    first = configs[0]
    for i, config in enumerate(configs):
        for field in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            if getattr(config, field) != getattr(first, field):
                raise ValueError(
                    f"all experts must share {field}: expert 0 has {getattr(first, field)}, "
                    f"expert {i} has {getattr(config, field)}"
                )
        if config.num_heads % config.num_kv_heads:
            raise ValueError(
                f"expert {i}: num_heads {config.num_heads} is not a multiple of "
                f"num_kv_heads {config.num_kv_heads}"
            )
        if config.head_dim % 2:
            raise ValueError(f"expert {i}: RoPE needs an even head_dim, got {config.head_dim}")


def _suffixed(name: str, expert: int) -> str:
    # Expert 0 keeps the plain PaliGemma name so PaliGemma weights load unchanged.
    return name if expert == 0 else f"{name}_{expert}"


_EXPERT_MODULES = (
    "q_einsum",
    "kv_einsum",
    "attn_vec_einsum",
    "mlp",
    "pre_attention_norm",
    "pre_ffw_norm",
    "final_norm",
)
_EXPERT_NAME_RE = re.compile(rf"^({'|'.join(_EXPERT_MODULES)})(?:_(\d+))?$")


def expert_of_path(path: Sequence[str]) -> int | None:
    """Which expert a parameter path (inside a Gemma Module's tree) belongs to.

    The embedder belongs to expert 0; paths that are not a Gemma Module's parameters give None.
    """
    for part in path:
        if part == "embedder":
            return 0
        match = _EXPERT_NAME_RE.match(part)
        if match:
            return int(match.group(2) or 0)
    return None


def param_count_by_expert(params: dict) -> dict[int, int]:
    """Number of parameters per expert of a Gemma Module params tree (arrays or shape structs)."""
    counts: dict[int, int] = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        names = [str(getattr(p, "key", p)) for p in path]
        expert = expert_of_path(names)
        if expert is None:
            raise ValueError(f"parameter {'/'.join(names)} belongs to no expert")
        counts[expert] = counts.get(expert, 0) + math.prod(leaf.shape)
    return counts


def make_attn_mask(input_mask: Array, ar_mask: Array) -> Array:
    """Block-causal attention mask.

    input_mask: [b, t] bool, True = real token. ar_mask: [b, t] or [t] bool, True = this token
    starts a new block. Returns [b, t, t] bool: token i may attend to token j iff j's block does
    not come after i's (cumsum(ar)[j] <= cumsum(ar)[i]) and both are real tokens.
    """
    input_mask = jnp.asarray(input_mask, bool)
    ar_mask = jnp.broadcast_to(jnp.asarray(ar_mask, bool), input_mask.shape)
    block = jnp.cumsum(ar_mask.astype(jnp.int32), axis=-1)  # [b, t]
    causal = block[:, None, :] <= block[:, :, None]  # [b, t(query), t(key)]
    real = input_mask[:, None, :] & input_mask[:, :, None]
    return causal & real


def positions_from_mask(input_mask: Array) -> Array:
    """RoPE positions [b, t] int32 from input_mask [b, t]: padding does not advance them."""
    return jnp.cumsum(jnp.asarray(input_mask, jnp.int32), axis=-1) - 1


def apply_rope(x: Array, positions: Array, max_wavelength: int = ROPE_MAX_WAVELENGTH) -> Array:
    """Rotary position embedding of x [b, t, heads, h] at positions [b, t] (half-split pairs)."""
    half = x.shape[-1] // 2
    timescale = max_wavelength ** (2.0 * jnp.arange(half, dtype=jnp.float32) / x.shape[-1])
    angles = positions.astype(jnp.float32)[:, :, None, None] / timescale  # [b, t, 1, h/2]
    sin, cos = jnp.sin(angles), jnp.cos(angles)
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    rotated = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
    return rotated.astype(x.dtype)


ATTENTION_IMPLEMENTATIONS = ("auto", "einsum", "xla", "cudnn")
FUSED_DTYPES = (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))  # what cuDNN's flash kernel takes


def choose_attention(implementation: str, backend: str, dtype, t: int, s: int) -> str:
    """The kernel "auto" stands for, by where and what it runs (other names pass through).

    Measured on H100/H200 (experiments/BENCHMARKS.md, rounds 2-4): cuDNN's flash kernel wins
    attention over a whole pass (t == s: a training pass, the sampler's prefix fill; the PanoVLA
    step −8.6%, pi05 fwd+bwd −8.6..−8.9%) and loses few queries over a longer cache (t < s: the
    32 action queries of each flow step, 5.3x the einsum's time, +18.7 ms per chunk). It takes
    bf16/fp16 only and runs only on a GPU, so float32 models and the CPU get the einsum. The
    sampler's prefix fill at batch 1 was slower with cuDNN (round 5), so the PanoVLA sampler
    asks for the einsum there (``PanoVLAModel.inference_module``).
    """
    if implementation != "auto":
        return implementation
    if backend in ("gpu", "cuda") and jnp.dtype(dtype) in FUSED_DTYPES and t == s:
        return "cudnn"
    return "einsum"


def open_empty_rows(mask: Array) -> Array:
    """mask [b, t, s] with every fully masked query row opened to all keys.

    A padding query attends to nothing; the reference path still gives it a finite (uniform)
    row, but a fused kernel's softmax over an all-masked row is undefined and may be NaN, and a
    NaN there would reach the weight gradients through 0 * NaN. Nothing real attends to a
    padding token, so what such a row holds never reaches a real output; rows with at least
    one allowed key are unchanged.
    """
    return mask | ~jnp.any(mask, axis=-1, keepdims=True)


def attention(q: Array, k: Array, v: Array, mask: Array, implementation: str = "einsum") -> Array:
    """Grouped-query attention of all tokens of a pass.

    q: [b, t, n, h] (post-RoPE), k, v: [b, s, k, h] (post-RoPE keys), mask: [b, t, s] bool.
    Returns [b, t, n, h] in v's dtype. "auto" picks one of the others, see `choose_attention`.
    "einsum" is the reference path (float32 logits scaled by
    h**-0.5, masked logits set to a large negative value); "xla" / "cudnn" call
    jax.nn.dot_product_attention with that implementation ("cudnn": the fused flash kernel,
    bf16/fp16 inputs only, the mask passed as an additive bias). On real query rows all three
    agree within bf16 rounding; fully masked (padding) rows differ but stay finite, see
    `open_empty_rows`.
    """
    b, t, n, h = q.shape
    num_kv = k.shape[2]
    scale = h**-0.5
    implementation = choose_attention(implementation, jax.default_backend(), q.dtype, t, k.shape[1])
    if implementation == "einsum":
        q = q.reshape(b, t, num_kv, n // num_kv, h)
        logits = jnp.einsum("btkgh,bskh->bkgts", q, k, preferred_element_type=jnp.float32)
        logits = logits * scale
        logits = jnp.where(mask[:, None, None, :, :], logits, _MASKED_LOGIT)
        probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
        out = jnp.einsum("bkgts,bskh->btkgh", probs, v)
        return out.reshape(b, t, n, h)
    if implementation in ("xla", "cudnn"):
        return jax.nn.dot_product_attention(
            q,
            k,
            v,
            mask=open_empty_rows(mask)[:, None, :, :],
            scale=scale,
            implementation=implementation,
        )
    raise ValueError(
        f"unknown attention implementation {implementation!r}; "
        f"choose one of {ATTENTION_IMPLEMENTATIONS}"
    )


class Einsum(nn.Module):
    """A projection weight `w` of fixed shape applied with an einsum equation."""

    shape: tuple[int, ...]  # shape of the weight w
    init_fn: nn.initializers.Initializer  # initialiser of w

    @nn.compact
    def __call__(self, equation: str, x: Array) -> Array:
        w = self.param("w", self.init_fn, self.shape)
        return jnp.einsum(equation, x, w.astype(x.dtype))


class RMSNorm(nn.Module):
    """RMSNorm with a (1 + scale) gain, or adaptive: (scale, shift, gate) from a condition."""

    @nn.compact
    def __call__(
        self, x: Array, cond: Array | None, modulation: Array | None = None
    ) -> tuple[Array, Array | None]:
        """x: [b, t, d], cond: [b, c] or None -> (normed [b, t, d], gate [b, 1, d] or None).

        modulation: [b, m], this norm's Dense applied to cond ahead of time (the sampler's ten
        flow steps share one batched product); given, it is used and cond is not.
        """
        width = x.shape[-1]
        x32 = x.astype(jnp.float32)
        var = jnp.mean(jnp.square(x32), axis=-1, keepdims=True)
        normed = x32 * jax.lax.rsqrt(var + _RMS_EPS)
        if cond is None and modulation is None:
            scale = self.param("scale", nn.initializers.zeros_init(), (width,))
            return (normed * (1 + scale)).astype(x.dtype), None
        if modulation is None:
            # Zero-initialised, so an adaptive norm starts as a plain norm with a closed gate.
            modulation = nn.Dense(
                3 * width, kernel_init=nn.initializers.zeros_init(), dtype=x.dtype
            )(cond.astype(x.dtype))
        modulation = modulation.astype(x.dtype)
        scale, shift, gate = jnp.split(modulation[:, None, :], 3, axis=-1)  # each [b, 1, d]
        return (normed * (1 + scale) + shift).astype(x.dtype), gate


class FeedForward(nn.Module):
    """GeGLU MLP with tanh-approximated gelu."""

    width: int  # d
    hidden_dim: int  # f

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """x: [b, t, d] -> [b, t, d]."""
        gating = self.param(
            "gating_einsum",
            nn.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0,)),
            (2, self.width, self.hidden_dim),
        ).astype(x.dtype)
        linear = self.param(
            "linear",
            nn.initializers.lecun_normal(in_axis=-2, out_axis=-1),
            (self.hidden_dim, self.width),
        ).astype(x.dtype)
        gate = jax.nn.gelu(jnp.einsum("btd,df->btf", x, gating[0]), approximate=True)
        up = jnp.einsum("btd,df->btf", x, gating[1])
        return jnp.einsum("btf,fd->btd", gate * up, linear)


class Attention(nn.Module):
    """Per-expert q/kv/o projections around one shared attention over all present tokens."""

    configs: Sequence[GemmaConfig]  # one per expert
    implementation: str  # see `attention`

    @nn.compact
    def __call__(
        self,
        xs: Sequence[Array | None],
        positions: Array,
        mask: Array,
        kv_cache: tuple[Array, Array] | None,
    ) -> tuple[list[Array | None], tuple[Array, Array]]:
        """xs: per expert [b, t_i, d_i] or None; positions [b, t]; mask [b, t, s];
        kv_cache: ([b, s_cache, k, h], [b, s_cache, k, h]) or None.
        Returns per-expert outputs [b, t_i, d_i] and this layer's (k, v) [b, s, k, h]."""
        qs, ks, vs = [], [], []
        for i, (x, config) in enumerate(zip(xs, self.configs)):
            if x is None:
                continue
            q_proj = Einsum(
                shape=(config.num_heads, config.width, config.head_dim),
                init_fn=nn.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0,)),
                name=_suffixed("q_einsum", i),
            )
            kv_proj = Einsum(
                shape=(2, config.num_kv_heads, config.width, config.head_dim),
                init_fn=nn.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0, 1)),
                name=_suffixed("kv_einsum", i),
            )
            qs.append(q_proj("btd,ndh->btnh", x))
            kv = kv_proj("bsd,jkdh->jbskh", x)  # j indexes (key, value)
            ks.append(kv[0])
            vs.append(kv[1])
        q = apply_rope(jnp.concatenate(qs, axis=1), positions)  # [b, t, n, h]
        k = apply_rope(jnp.concatenate(ks, axis=1), positions)  # [b, t, k, h]
        v = jnp.concatenate(vs, axis=1)
        if kv_cache is not None:
            k = jnp.concatenate([kv_cache[0].astype(k.dtype), k], axis=1)  # [b, s, k, h]
            v = jnp.concatenate([kv_cache[1].astype(v.dtype), v], axis=1)
        encoded = attention(q, k, v, mask, self.implementation)  # [b, t, n, h]

        outs: list[Array | None] = []
        start = 0
        for i, (x, config) in enumerate(zip(xs, self.configs)):
            if x is None:
                outs.append(None)
                continue
            out_proj = Einsum(
                shape=(config.num_heads, config.head_dim, config.width),
                init_fn=nn.initializers.lecun_normal(in_axis=(-3, -2), out_axis=-1),
                name=_suffixed("attn_vec_einsum", i),
            )
            end = start + x.shape[1]
            outs.append(out_proj("btnh,nhd->btd", encoded[:, start:end]))
            start = end
        return outs, (k, v)


def _residual(x: Array | None, y: Array | None, gate: Array | None) -> Array | None:
    if x is None:
        return None
    return x + y if gate is None else x + y * gate


class Block(nn.Module):
    """One transformer layer of all experts."""

    configs: Sequence[GemmaConfig]  # one per expert
    attn_impl: str  # see `attention`

    @nn.compact
    def __call__(
        self,
        xs: list[Array | None],
        kv_cache: tuple[Array, Array] | None,
        positions: Array,
        mask: Array,
        adarms_cond: Sequence[Array | None],
        modulations: Sequence[Modulations | None],
    ) -> tuple[list[Array | None], tuple[Array, Array]]:
        """xs: per expert [b, t_i, d_i] or None -> (new xs, this layer's (k, v) [b, s, k, h]).

        modulations: per expert this layer's precomputed adaRMS modulations ([b, m] per norm)
        or None."""

        def mod(i: int, norm: str) -> Array | None:
            return None if modulations[i] is None else modulations[i][norm]

        normed, gates = [], []
        for i, x in enumerate(xs):
            y, gate = (None, None)
            if x is not None:
                y, gate = RMSNorm(name=_suffixed("pre_attention_norm", i))(
                    x, adarms_cond[i], mod(i, "pre_attention_norm")
                )
            normed.append(y)
            gates.append(gate)
        attn_out, kv = Attention(self.configs, self.attn_impl, name="attn")(
            normed, positions, mask, kv_cache
        )
        xs = [_residual(x, y, g) for x, y, g in zip(xs, attn_out, gates)]

        mlp_out, gates = [], []
        for i, (x, config) in enumerate(zip(xs, self.configs)):
            y, gate = (None, None)
            if x is not None:
                y, gate = RMSNorm(name=_suffixed("pre_ffw_norm", i))(
                    x, adarms_cond[i], mod(i, "pre_ffw_norm")
                )
                y = FeedForward(config.width, config.mlp_dim, name=_suffixed("mlp", i))(y)
            mlp_out.append(y)
            gates.append(gate)
        xs = [_residual(x, y, g) for x, y, g in zip(xs, mlp_out, gates)]
        return xs, kv


class Embedder(nn.Module):
    """Token embedding of the VLM expert."""

    vocab_size: int  # number of token ids
    width: int  # embedding width = expert 0's width

    def setup(self):
        # Unit-RMS rows after the sqrt(width) scaling.
        self.input_embedding = self.param(
            "input_embedding",
            nn.initializers.normal(stddev=self.width**-0.5),
            (self.vocab_size, self.width),
        )

    def __call__(self, tokens: Array) -> Array:
        """tokens [b, t] int -> [b, t, d] float32, scaled by sqrt(d)."""
        return jnp.take(self.input_embedding, tokens, axis=0) * jnp.sqrt(float(self.width))


class Module(nn.Module):
    """Multi-expert Gemma. Expert 0 is the VLM (it alone has the embedder).

    Initialise with every expert present so all parameters exist, e.g.
    ``module.init(rng, method=Module.init_all_experts)``; apply may then pass None for experts
    absent from a pass.
    """

    configs: Sequence[GemmaConfig]  # one per expert; all share depth, heads, kv heads, head dim
    adarms: Sequence[bool]  # per expert: norms adaptive on a condition vector (action expert)
    vocab_size: int = PALIGEMMA_VOCAB_SIZE  # rows of the embedding table
    embed_dtype: str = "bfloat16"  # compute dtype of activations (params are stored float32)
    remat: bool = True  # rematerialise each scanned layer in the backward pass
    remat_policy: str = "nothing_saveable"  # name in jax.checkpoint_policies, used when remat
    attn_impl: str = "auto"  # attention implementation, see `attention`
    # Layers per iteration of the layer scan (1 = a loop; depth = straight-line code, which
    # trades compile time for fewer loop steps and static weight slices at small batch).
    scan_unroll: int = 1

    def __post_init__(self):
        validate_experts(self.configs, self.adarms)
        if self.attn_impl not in ATTENTION_IMPLEMENTATIONS:
            raise ValueError(
                f"unknown attention implementation {self.attn_impl!r}; "
                f"choose one of {ATTENTION_IMPLEMENTATIONS}"
            )
        if not 1 <= self.scan_unroll <= self.configs[0].depth:
            raise ValueError(
                f"scan_unroll must be in 1..depth ({self.configs[0].depth}), got {self.scan_unroll}"
            )
        if not hasattr(jax.checkpoint_policies, self.remat_policy):
            raise ValueError(
                f"unknown remat policy {self.remat_policy!r} in jax.checkpoint_policies"
            )
        super().__post_init__()

    def setup(self):
        self.embedder = Embedder(self.vocab_size, self.configs[0].width)
        block = Block
        if self.remat:
            block = nn.remat(
                Block,
                prevent_cse=False,  # scan already keeps XLA from merging the recomputation away
                policy=getattr(jax.checkpoint_policies, self.remat_policy),
            )
        self.layers = nn.scan(
            block,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=(0, nn.broadcast, nn.broadcast, nn.broadcast, 0),
            length=self.configs[0].depth,
            unroll=self.scan_unroll,
        )(configs=tuple(self.configs), attn_impl=self.attn_impl)
        self.final_norms = [
            RMSNorm(name=_suffixed("final_norm", i)) for i in range(len(self.configs))
        ]

    def embed(self, tokens: Array) -> Array:
        """tokens [b, t] int -> [b, t, width0] in embed_dtype, scaled by sqrt(width0)."""
        return self.embedder(tokens).astype(self.embed_dtype)

    def __call__(
        self,
        embedded: Sequence[Array | None],
        positions: Array,
        mask: Array,
        adarms_cond: Sequence[Array | None] | None = None,
        kv_cache: KVCache | None = None,
        modulations: Sequence[Modulations | None] | None = None,
    ) -> tuple[list[Array | None], KVCache]:
        """One pass over the present experts' tokens.

        embedded: per expert [b, t_i, width_i] or None (absent from this pass); the present
            ones are concatenated in expert order, t = sum of their t_i.
        positions: [b, t] int RoPE positions of the concatenated tokens.
        mask: [b, t, s] bool, s = cached tokens + t; key axis = cached tokens, then this pass's.
        adarms_cond: per expert [b, c] condition (required exactly for present adaRMS experts).
        kv_cache: an earlier pass's cache, ([l, b, s_cache, k, h], [l, b, s_cache, k, h]).
        modulations: per expert `modulations` of its adaRMS condition ([l, b, m] per layer
            norm, [b, m] for the final norm) or None; where given, they replace the condition.

        Returns per-expert outputs after that expert's final norm ([b, t_i, width_i], None where
        absent) and the cache of this pass: the earlier cache followed by this pass's post-RoPE
        K/V, ([l, b, s, k, h], [l, b, s, k, h]).
        """
        if modulations is None:
            modulations = [None] * len(self.configs)
        embedded, adarms_cond = self._check_inputs(
            embedded, positions, mask, adarms_cond, kv_cache, modulations
        )
        per_layer = [None if m is None else {k: m[k] for k in _ADARMS_NORMS} for m in modulations]
        xs, kv_cache = self.layers(embedded, kv_cache, positions, mask, adarms_cond, per_layer)
        outs = [
            None if x is None else norm(x, cond, None if m is None else m["final_norm"])[0]
            for norm, x, cond, m in zip(self.final_norms, xs, adarms_cond, modulations)
        ]
        return outs, kv_cache

    def modulations(self, expert: int, cond: Array) -> Modulations:
        """Every adaRMS modulation of one expert for conditions cond [..., c] at once:
        {"pre_attention_norm": [l, ..., m], "pre_ffw_norm": [l, ..., m], "final_norm": [..., m]}.

        The same products as the norms' own Dense layers, batched over the leading axes: the
        sampler computes all flow steps' modulations in one product per norm instead of a
        matrix-vector product per layer and step.
        """
        if not self.adarms[expert]:
            raise ValueError(f"expert {expert} has no adaptive norms")
        params = self.variables["params"]
        dtype = jnp.dtype(self.embed_dtype)
        cond = cond.astype(dtype)

        def dense(p: dict, stacked: bool) -> Array:
            kernel, bias = p["Dense_0"]["kernel"].astype(dtype), p["Dense_0"]["bias"].astype(dtype)
            if not stacked:
                return jnp.einsum("...c,cm->...m", cond, kernel) + bias
            out = jnp.einsum("...c,lcm->l...m", cond, kernel)
            return out + bias.reshape(bias.shape[0], *([1] * (out.ndim - 2)), bias.shape[1])

        layers = params["layers"]
        out = {k: dense(layers[_suffixed(k, expert)], True) for k in _ADARMS_NORMS}
        out["final_norm"] = dense(params[_suffixed("final_norm", expert)], False)
        return out

    def init_all_experts(self, batch_size: int = 1) -> None:
        """Touch every parameter once (for `init`): embedder, all experts, their final norms.

        adaRMS conditions are given the width of their expert (as π0.5: the time MLP outputs
        the action width), which fixes the input width of the modulation Dense layers.
        """
        self.embed(jnp.zeros((batch_size, 1), jnp.int32))
        n = len(self.configs)
        self(
            [jnp.zeros((batch_size, 1, c.width)) for c in self.configs],
            jnp.zeros((batch_size, n), jnp.int32),
            jnp.ones((batch_size, n, n), bool),
            [
                jnp.zeros((batch_size, c.width)) if a else None
                for c, a in zip(self.configs, self.adarms)
            ],
        )

    def _check_inputs(self, embedded, positions, mask, adarms_cond, kv_cache, modulations):
        if len(embedded) != len(self.configs):
            raise ValueError(
                f"embedded has {len(embedded)} entries but there are {len(self.configs)} experts"
            )
        if adarms_cond is None:
            adarms_cond = [None] * len(self.configs)
        if len(adarms_cond) != len(self.configs):
            raise ValueError(
                f"adarms_cond has {len(adarms_cond)} entries but there are "
                f"{len(self.configs)} experts"
            )
        if len(modulations) != len(self.configs):
            raise ValueError(
                f"modulations has {len(modulations)} entries but there are "
                f"{len(self.configs)} experts"
            )
        present = [i for i, x in enumerate(embedded) if x is not None]
        if not present:
            raise ValueError("at least one expert must be present in a pass")
        batch = embedded[present[0]].shape[0]
        for i in present:
            x, width = embedded[i], self.configs[i].width
            if x.ndim != 3 or x.shape[0] != batch or x.shape[2] != width:
                raise ValueError(
                    f"expert {i}: embedded has shape {x.shape}, expected [{batch}, t, {width}]"
                )
            if self.adarms[i] and adarms_cond[i] is None and modulations[i] is None:
                raise ValueError(f"expert {i} uses adaRMS but got no adarms_cond or modulations")
            given = adarms_cond[i] is not None or modulations[i] is not None
            if not self.adarms[i] and given:
                raise ValueError(f"expert {i} does not use adaRMS but got a condition")
        t = sum(embedded[i].shape[1] for i in present)
        cached = 0 if kv_cache is None else kv_cache[0].shape[2]
        if positions.shape != (batch, t):
            raise ValueError(f"positions has shape {positions.shape}, expected {(batch, t)}")
        if mask.shape != (batch, t, cached + t):
            raise ValueError(
                f"mask has shape {mask.shape}, expected {(batch, t, cached + t)} "
                f"({cached} cached + {t} new tokens)"
            )
        embedded = [None if x is None else x.astype(self.embed_dtype) for x in embedded]
        adarms_cond = [
            None if c is None or embedded[i] is None else c.astype(self.embed_dtype)
            for i, c in enumerate(adarms_cond)
        ]
        return embedded, adarms_cond
