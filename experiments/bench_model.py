"""Model benchmark: train-step time, TFLOP/s, MFU, peak memory; action-chunk latency.

`python -m experiments.bench_model --config panovla --batch 64` (full size: a GPU). Random
weights, fake inputs of the config's shapes (3 local views + ERP). Medians after warm-up.
Model FLOPs are counted as `panovla_jax.models.flops` describes (frozen layers pay activation
gradients only; remat is not counted). MFU is against the card's dense bf16 peak
(`--peak-tflops`, 989 for an H100 SXM).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import configs
from panovla_jax.models import flops as flops_lib
from panovla_jax.models import pano_encoder
from panovla_jax.models.panovla import PanoVLAModel
from panovla_jax.training import freeze, sharding
from panovla_jax.training import trainer as trainer_lib


def _fake_batch(cfg, batch: int) -> dict:
    m = cfg.model
    obs = m.fake_observation(batch)
    return {
        "observation": jax.tree.map(np.asarray, dataclasses.asdict(obs)),
        "actions": np.asarray(m.fake_actions(batch)),
        "action_mask": np.ones((batch, m.action_horizon), bool),
    }


def _time(fn, n: int, warmup: int = 2) -> list[float]:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    out = []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t)
    return out


def _peak_memory() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


def pano_encoder_flops(cfg) -> float:
    if cfg.model.method != "panovla":
        return 0.0
    enc = pano_encoder.PanoEncoder(pano_encoder.get_config(cfg.model.pano_encoder_variant))
    x = jnp.zeros((1, *cfg.model.pano_size, 3))
    params = jax.eval_shape(enc.init, jax.random.key(0), x)
    return flops_lib.xla_flops(lambda p, x: enc.apply(p, x), params, x)


def bench_train(cfg, batch: int, steps: int, mode: str) -> dict:
    cfg = dataclasses.replace(cfg, batch_size_per_device=batch)
    tr = trainer_lib.build(cfg)
    state = tr.init_state()
    data = sharding.to_global_batch(_fake_batch(cfg, tr.global_batch_size), tr.mesh)
    t0 = time.perf_counter()
    if mode == "step":
        holder = {"state": state}

        def run():
            holder["state"], metrics = tr.step_fn(holder["state"], data)
            return metrics["loss"]
    else:  # forward + backward only, no optimizer update
        from panovla_jax.models.observation import Observation

        model = tr.model

        @jax.jit
        def grads(trainable, frozen, batch):
            def loss(tr_):
                obs = Observation.from_dict(batch["observation"])
                params = freeze.merge(tr_, frozen)
                return model.compute_loss(
                    params, jax.random.key(0), obs, batch["actions"], batch["action_mask"]
                )

            return jax.value_and_grad(loss)(trainable)

        def run():
            return grads(state.trainable, state.frozen, data)

    jax.block_until_ready(run())
    compile_s = time.perf_counter() - t0
    times = _time(run, steps, warmup=1)
    med = statistics.median(times)
    n_dev = tr.mesh.devices.size
    fl = flops_lib.count(cfg.model, frozen=cfg.frozen, pano_encoder_forward=pano_encoder_flops(cfg))
    per_step = fl.train * tr.global_batch_size
    return {
        "mode": mode,
        "global_batch": tr.global_batch_size,
        "devices": n_dev,
        "compile_s": compile_s,
        "step_s_median": med,
        "step_s_all": times,
        "samples_per_s": tr.global_batch_size / med,
        "model_tflop_per_step": per_step / 1e12,
        "achieved_tflops_per_device": per_step / med / 1e12 / n_dev,
        "trainable_params": int(sum(x.size for x in jax.tree.leaves(state.trainable))),
        "frozen_params": int(sum(x.size for x in jax.tree.leaves(state.frozen))),
        "peak_memory_gib": _peak_memory(),
        "flops_detail_forward_per_sample": fl.detail,
    }


def bench_sample(cfg, batch: int, steps: int, num_steps: int) -> dict:
    model = PanoVLAModel(cfg.model)
    params = jax.jit(model.init)(jax.random.key(0))
    params = jax.tree.map(lambda x: x.astype(jnp.bfloat16), params)
    obs = cfg.model.fake_observation(batch)
    sample = jax.jit(model.sample_actions, static_argnums=3)
    t0 = time.perf_counter()
    jax.block_until_ready(sample(params, jax.random.key(1), obs, num_steps))
    compile_s = time.perf_counter() - t0
    times = _time(lambda: sample(params, jax.random.key(1), obs, num_steps), steps)
    return {
        "batch": batch,
        "num_steps": num_steps,
        "compile_s": compile_s,
        "latency_ms_median": 1e3 * statistics.median(times),
        "latency_ms_p90": 1e3 * float(np.percentile(times, 90)),
        "model_gflop_per_chunk": flops_lib.sample_flops(cfg.model, num_steps) * batch / 1e9,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="panovla")
    p.add_argument("overrides", nargs="*", help="field=value config overrides")
    p.add_argument("--batch", type=int, default=64, help="per-device training batch")
    p.add_argument("--steps", type=int, default=5, help="timed repetitions")
    p.add_argument("--modes", default="step,sample", help="comma list: step, fwdbwd, sample")
    p.add_argument("--sample-batch", type=int, default=1)
    p.add_argument("--num-steps", type=int, default=10, help="flow steps per chunk")
    p.add_argument("--peak-tflops", type=float, default=989.0)
    p.add_argument("--out", help="JSON file for the results")
    args = p.parse_args(argv)
    try:
        cfg = configs.apply_overrides(configs.get_config(args.config), args.overrides)
    except configs.ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    result = {
        "config": args.config,
        "overrides": args.overrides,
        "device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
        "date": time.strftime("%Y-%m-%d"),
    }
    for mode in args.modes.split(","):
        if mode in ("step", "fwdbwd"):
            r = bench_train(cfg, args.batch, args.steps, mode)
            r["mfu"] = r["achieved_tflops_per_device"] / args.peak_tflops
            result[mode] = r
            print(f"[{mode}] batch {r['global_batch']}: {r['step_s_median'] * 1e3:.1f} ms/step, "
                  f"{r['samples_per_s']:.1f} samples/s, {r['achieved_tflops_per_device']:.1f} "
                  f"TFLOP/s/device, MFU {100 * r['mfu']:.1f}%, peak {r['peak_memory_gib']} GiB, "
                  f"compile {r['compile_s']:.0f} s", flush=True)
        elif mode == "sample":
            r = bench_sample(cfg, args.sample_batch, max(args.steps, 10), args.num_steps)
            result["sample"] = r
            print(f"[sample] batch {r['batch']}, {r['num_steps']} steps: "
                  f"{r['latency_ms_median']:.2f} ms median (p90 {r['latency_ms_p90']:.2f}), "
                  f"compile {r['compile_s']:.0f} s", flush=True)
        else:
            print(f"unknown mode {mode!r}", file=sys.stderr)
            return 2
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
