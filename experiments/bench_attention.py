"""Attention kernels at the model's shapes: time and agreement with the einsum reference.

    python -m experiments.bench_attention [--batch 64] [--reps 10] [--out FILE.json]

Cases (bf16 inputs drawn fresh for each case, medians of `--reps` after warm-up):
- `train`: one PanoVLA training pass (prefix of 3 images + 200 prompt tokens with half the
  prompt padded and, in batch row 0, one camera masked; the panorama block; the action block),
  block-causal mask built by `gemma.make_attn_mask`; forward and forward + backward.
- `decode`: one denoising step at batch 1 (32 action queries against the cached context).
- `siglip`: SigLIP So400m's attention (16 heads of 72, 256 tokens, no mask) over 3 × batch
  images: flax's default attention against `jax.nn.dot_product_attention`.

For Gemma shapes each implementation of `gemma.attention` is compared with "einsum" on the
real query rows (‖out − ref‖ / ‖ref‖, gradients too) and checked to be finite on every row,
fully masked padding rows included. Implementations that fail to build are reported, not fatal.

Axis letters: b batch, t query tokens, s key tokens, n query heads, k kv heads, h head dim.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from panovla_jax.models import gemma, siglip

IMAGE_TOKENS, PROMPT, PANO, HORIZON = 256, 200, 128, 32


def _median_ms(fn, *args, reps: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def _rel(a, b, rows=None) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if rows is not None:
        a, b = a[rows], b[rows]
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def train_layout(batch: int):
    """input_mask [b, T], ar_mask [T] of one training pass in logical order."""
    prefix = 3 * IMAGE_TOKENS + PROMPT
    t = prefix + PANO + HORIZON
    input_mask = np.ones((batch, t), bool)
    input_mask[:, 3 * IMAGE_TOKENS + PROMPT // 2 : prefix] = False  # padded prompt tail
    input_mask[0, IMAGE_TOKENS : 2 * IMAGE_TOKENS] = False  # a masked camera mid-prefix
    ar = np.zeros(t, bool)
    ar[prefix] = True
    ar[prefix + PANO] = True
    return input_mask, ar


def _qkv(rng, b, t, s, n=8, k=1, h=256):
    kq, kk, kv = jax.random.split(rng, 3)
    q = jax.random.normal(kq, (b, t, n, h), jnp.bfloat16)
    return (
        q,
        jax.random.normal(kk, (b, s, k, h), jnp.bfloat16),
        jax.random.normal(kv, (b, s, k, h), jnp.bfloat16),
    )


def gemma_case(name, q, k, v, mask, real_rows, impls, reps, backward) -> dict:
    """Times and checks gemma.attention for each implementation against "einsum"."""
    cot = jax.random.normal(jax.random.key(7), q.shape, jnp.float32)
    if real_rows is not None:
        # In the model nothing real reads a padding row, so its cotangent is exactly zero.
        cot = cot * jnp.asarray(real_rows, jnp.float32)[:, :, None, None]
    results = {}
    ref_out = ref_grads = None
    for impl in impls:
        fwd = jax.jit(lambda q, k, v, m, impl=impl: gemma.attention(q, k, v, m, impl))

        # The cotangent is an argument: a closed-over array would be baked into the program
        # as a constant (hundreds of MB at the train shape) and make compiling crawl.
        def loss(q, k, v, m, c, impl=impl):
            out = gemma.attention(q, k, v, m, impl).astype(jnp.float32)
            return jnp.sum(out * c)

        grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))

        def bwd(q, k, v, m, grad=grad):
            return grad(q, k, v, m, cot)

        r = {}
        try:
            out = fwd(q, k, v, mask)
            r["finite_all_rows"] = bool(jnp.all(jnp.isfinite(out.astype(jnp.float32))))
            r["fwd_ms"] = _median_ms(fwd, q, k, v, mask, reps=reps)
            grads = None
            if backward:
                grads = bwd(q, k, v, mask)
                r["grads_finite"] = all(
                    bool(jnp.all(jnp.isfinite(g.astype(jnp.float32)))) for g in grads
                )
                r["fwd_bwd_ms"] = _median_ms(bwd, q, k, v, mask, reps=reps)
            if impl == "einsum":
                ref_out, ref_grads = out, grads
            elif ref_out is not None:
                r["rel_err_out_real_rows"] = _rel(out, ref_out, real_rows)
                if grads is not None:
                    # dq on real query rows; dk, dv: padded keys get no gradient in either.
                    r["rel_err_dq"] = _rel(grads[0], ref_grads[0], real_rows)
                    r["rel_err_dk"] = _rel(grads[1], ref_grads[1])
                    r["rel_err_dv"] = _rel(grads[2], ref_grads[2])
        except Exception as e:  # noqa: BLE001 - report which kernel failed and go on
            r["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        results[impl] = r
        print(f"[{name}] {impl}: {r}", flush=True)
    return results


def siglip_case(batch: int, reps: int, impls: list[str]) -> dict:
    cfg = siglip.decode_variant("So400m/14")
    h = cfg.width // cfg.num_heads
    q, k, v = _qkv(
        jax.random.key(3), 3 * batch, IMAGE_TOKENS, IMAGE_TOKENS, cfg.num_heads, cfg.num_heads, h
    )
    fns = {
        "flax_default": lambda q, k, v: nn.dot_product_attention(q, k, v, dtype=jnp.bfloat16),
        "xla": lambda q, k, v: jax.nn.dot_product_attention(q, k, v, implementation="xla"),
        "cudnn": lambda q, k, v: jax.nn.dot_product_attention(q, k, v, implementation="cudnn"),
    }
    results, ref = {}, None
    for name, fn in fns.items():
        if name != "flax_default" and name not in impls:
            continue
        r = {}
        try:
            f = jax.jit(fn)
            g = jax.jit(
                jax.grad(
                    lambda q, k, v, fn=fn: jnp.sum(fn(q, k, v).astype(jnp.float32) ** 2),
                    argnums=(0, 1, 2),
                )
            )
            out = f(q, k, v)
            r["fwd_ms"] = _median_ms(f, q, k, v, reps=reps)
            r["fwd_bwd_ms"] = _median_ms(g, q, k, v, reps=reps)
            if ref is None:
                ref = out
            else:
                r["rel_err_out"] = _rel(out, ref)
        except Exception as e:  # noqa: BLE001
            r["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        results[name] = r
        print(f"[siglip b={3 * batch}] {name}: {r}", flush=True)
    return results


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=64, help="training batch of the train case")
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--impls", default="einsum,xla,cudnn")
    p.add_argument("--out")
    args = p.parse_args(argv)
    impls = args.impls.split(",")
    result = {
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "date": time.strftime("%Y-%m-%d"),
    }

    input_mask, ar = train_layout(args.batch)
    mask = gemma.make_attn_mask(input_mask, ar)
    t = input_mask.shape[1]
    q, k, v = _qkv(jax.random.key(1), args.batch, t, t)
    result["train"] = gemma_case(
        f"train b={args.batch} T={t}", q, k, v, mask, input_mask, impls, args.reps, backward=True
    )

    ctx = np.ones((1, t - HORIZON), bool)
    ctx[:, 3 * IMAGE_TOKENS + PROMPT // 2 : 3 * IMAGE_TOKENS + PROMPT] = False
    full = np.concatenate([ctx, np.ones((1, HORIZON), bool)], axis=1)
    full_ar = np.zeros(t, bool)
    full_ar[t - HORIZON] = True
    dmask = gemma.make_attn_mask(full, full_ar)[:, -HORIZON:, :]
    q, k, v = _qkv(jax.random.key(2), 1, HORIZON, t)
    result["decode"] = gemma_case(
        "decode b=1", q, k, v, dmask, None, impls, args.reps, backward=False
    )
    result["siglip"] = siglip_case(args.batch, args.reps, impls)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
