"""Model benchmark: train-step time, TFLOP/s, MFU, peak memory; action-chunk latency.

`python -m experiments.bench_model --config panovla --batch 64` (full size: a GPU). Random
weights (zero-initialised leaves given small noise, so no path is trivially zero), fake inputs
of the config's shapes (3 local views + ERP). Medians after warm-up. Model FLOPs are counted as
`panovla_jax.models.flops` describes (frozen layers pay activation gradients only; remat is not
counted). MFU is against the card's dense bf16 peak (`--peak-tflops`, 989 for an H100 SXM) and
against the measured matmul ceiling (`--ceiling-tflops`).

`--variants "base:;fast:model.attn_impl=cudnn,model.vision_attn_impl=cudnn"` times several
implementations of the same model in one process (`name:field=value,...` separated by `;`,
overrides on top of the config's). Each variant starts from the same parameters, inputs and
noise, and is compared with the first: the loss and gradient norm of the first train step,
per-leaf gradient norms (fwdbwd) and the sampled actions (sample), as relative differences.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import configs, profile_summary
from panovla_jax.models import flops as flops_lib
from panovla_jax.models import pano_encoder
from panovla_jax.models.observation import Observation
from panovla_jax.models.panovla import PanoVLAModel
from panovla_jax.training import freeze, sharding
from panovla_jax.training import trainer as trainer_lib


@jax.jit
def _unzero(tree: dict) -> dict:
    """Leaves that are all zero (zero-initialised norms, gates, the SigLIP head) get N(0, 0.02²)
    noise, so that every path through the model carries signal in timings and comparisons."""
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(jax.random.key(123), len(leaves))
    out = [
        jnp.where(
            jnp.any(x != 0), x, (0.02 * jax.random.normal(k, x.shape, jnp.float32)).astype(x.dtype)
        )
        for x, k in zip(leaves, keys)
    ]
    return jax.tree.unflatten(treedef, out)


def _time(fn, n: int, warmup: int = 2) -> list[float]:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    out = []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t)
    return out


def _profile(fn, trace_dir: str | None, label: str) -> None:
    """One traced call of fn into trace_dir/label and the summary of where its time went."""
    if not trace_dir:
        return
    path = os.path.join(trace_dir, label)
    with jax.profiler.trace(path):
        jax.block_until_ready(fn())
    print(f"[{label}] device profile of one call:\n{profile_summary.summarize(path)}", flush=True)


def _memory() -> tuple[float | None, float | None]:
    """(peak GiB in use since start, GiB in use now) on device 0, None where not reported."""
    stats = jax.devices()[0].memory_stats() or {}
    peak, now = stats.get("peak_bytes_in_use"), stats.get("bytes_in_use")
    return (None if peak is None else peak / 2**30), (None if now is None else now / 2**30)


def _xla_memory_gib(lowered) -> float | None:
    """Device memory XLA planned for one executable (a recompile, cached on disk if enabled)."""
    try:
        m = lowered().compile().memory_analysis()
        total = (
            m.argument_size_in_bytes
            + m.output_size_in_bytes
            - m.alias_size_in_bytes
            + m.temp_size_in_bytes
        )
        return total / 2**30
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def pano_encoder_flops(cfg) -> float:
    if cfg.model.method != "panovla":
        return 0.0
    enc = pano_encoder.PanoEncoder(pano_encoder.get_config(cfg.model.pano_encoder_variant))
    x = jnp.zeros((1, *cfg.model.pano_size, 3))
    params = jax.eval_shape(enc.init, jax.random.key(0), x)
    return flops_lib.xla_flops(lambda p, x: enc.apply(p, x), params, x)


def parse_variants(text: str) -> list[tuple[str, list[str]]]:
    """ "a:x=1,y=2;b:" -> [("a", ["x=1", "y=2"]), ("b", [])]."""
    out = []
    for item in filter(None, (s.strip() for s in text.split(";"))):
        name, _, rest = item.partition(":")
        if not name:
            raise configs.ConfigError(f"variant {item!r} has no name (expected name:overrides)")
        out.append((name.strip(), [o.strip() for o in rest.split(",") if o.strip()]))
    return out


def bench_train(cfg, steps: int, mode: str, trace_dir: str | None, ref: dict | None) -> dict:
    """Times one train mode of one variant; `ref` is the first variant's result (or None)."""
    tr = trainer_lib.build(cfg)
    state = tr.init_state()
    state = state.replace(trainable=_unzero(state.trainable), frozen=_unzero(state.frozen))
    data = sharding.to_global_batch(trainer_lib.fake_batch(cfg, tr.global_batch_size), tr.mesh)
    n_trainable = int(sum(x.size for x in jax.tree.leaves(state.trainable)))
    n_frozen = int(sum(x.size for x in jax.tree.leaves(state.frozen)))
    check = {}
    t0 = time.perf_counter()
    if mode == "step":
        holder = {"state": state}
        del state

        def run():
            holder["state"], metrics = tr.step_fn(holder["state"], data)
            return metrics

        first = jax.device_get(run())
        check = {"loss": float(first["loss"]), "grad_norm": float(first["grad_norm"])}

        def lowered():
            return tr.step_fn.lower(holder["state"], data)
    else:  # forward + backward only, no optimizer update
        model = tr.model

        @jax.jit
        def grads(trainable, frozen, batch):
            def loss(tr_):
                obs = Observation.from_dict(batch["observation"])
                params = freeze.merge(tr_, frozen)
                return model.compute_loss(
                    params, jax.random.key(0), obs, batch["actions"], batch["action_mask"]
                )

            value, g = jax.value_and_grad(loss)(trainable)
            return value, jax.tree.map(lambda x: jnp.linalg.norm(x.astype(jnp.float32)), g)

        def run():
            return grads(state.trainable, state.frozen, data)

        def lowered():
            return grads.lower(state.trainable, state.frozen, data)

        value, leaf_norms = jax.device_get(run())
        leaf_norms = np.array(jax.tree.leaves(leaf_norms))
        check = {
            "loss": float(value),
            "grad_norm": float(np.linalg.norm(leaf_norms)),
            "leaf_grad_norms": leaf_norms.tolist(),
        }
    compile_s = time.perf_counter() - t0
    times = _time(run, steps, warmup=1)
    med = statistics.median(times)
    peak, _ = _memory()
    xla_peak = _xla_memory_gib(lowered)
    _profile(run, trace_dir, mode)
    n_dev = tr.mesh.devices.size
    fl = flops_lib.count(cfg.model, frozen=cfg.frozen, pano_encoder_forward=pano_encoder_flops(cfg))
    per_step = fl.train * tr.global_batch_size
    r = {
        "mode": mode,
        "global_batch": tr.global_batch_size,
        "devices": n_dev,
        "compile_s": compile_s,
        "step_s_median": med,
        "step_s_all": times,
        "samples_per_s": tr.global_batch_size / med,
        "model_tflop_per_step": per_step / 1e12,
        "achieved_tflops_per_device": per_step / med / 1e12 / n_dev,
        "trainable_params": n_trainable,
        "frozen_params": n_frozen,
        "peak_memory_gib": peak,  # allocator high-water mark of the whole process
        "xla_memory_gib": xla_peak,  # this executable: arguments + outputs - aliased + temp
        "flops_detail_forward_per_sample": fl.detail,
        "first_step": {k: v for k, v in check.items() if k != "leaf_grad_norms"},
        "_leaf_grad_norms": check.get("leaf_grad_norms"),
    }
    if ref is not None and "first_step" in ref:
        r["vs_first_variant"] = {
            "loss_rel_diff": abs(check["loss"] - ref["first_step"]["loss"])
            / abs(ref["first_step"]["loss"]),
            "grad_norm_rel_diff": abs(check["grad_norm"] - ref["first_step"]["grad_norm"])
            / ref["first_step"]["grad_norm"],
        }
        if check.get("leaf_grad_norms") and ref.get("_leaf_grad_norms"):
            r["vs_first_variant"]["leaf_grad_norms_rel_err"] = _rel(
                check["leaf_grad_norms"], ref["_leaf_grad_norms"]
            )
    return r


def bench_sample(
    cfg, params, batch: int, steps: int, num_steps: int, trace_dir, ref_actions
) -> tuple[dict, np.ndarray]:
    """Latency of one variant's sample_actions; actions are compared with ref_actions."""
    model = PanoVLAModel(cfg.model)
    obs = cfg.model.fake_observation(batch)
    sample = jax.jit(model.sample_actions, static_argnums=3)
    t0 = time.perf_counter()
    actions = np.asarray(jax.block_until_ready(sample(params, jax.random.key(1), obs, num_steps)))
    compile_s = time.perf_counter() - t0
    times = _time(lambda: sample(params, jax.random.key(1), obs, num_steps), steps)
    _profile(lambda: sample(params, jax.random.key(1), obs, num_steps), trace_dir, "sample")
    real = actions[..., : cfg.model.real_action_dim]
    r = {
        "batch": batch,
        "num_steps": num_steps,
        "compile_s": compile_s,
        "latency_ms_median": 1e3 * statistics.median(times),
        "latency_ms_p90": 1e3 * float(np.percentile(times, 90)),
        "latency_ms_all": [1e3 * t for t in times],
        "model_gflop_per_chunk": flops_lib.sample_flops(cfg.model, num_steps) * batch / 1e9,
        "actions_finite": bool(np.all(np.isfinite(actions))),
    }
    if ref_actions is not None:
        r["vs_first_variant"] = {"actions_rel_err": _rel(real, ref_actions)}
    return r, real


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="panovla")
    p.add_argument("overrides", nargs="*", help="field=value config overrides")
    p.add_argument("--batch", type=int, default=64, help="per-device training batch")
    p.add_argument("--steps", type=int, default=5, help="timed repetitions")
    p.add_argument("--modes", default="step,sample", help="comma list: step, fwdbwd, sample")
    p.add_argument("--variants", default="base:", help="name:field=value,...;name2:...")
    p.add_argument("--sample-batch", type=int, default=1)
    p.add_argument("--num-steps", type=int, default=10, help="flow steps per chunk")
    p.add_argument("--peak-tflops", type=float, default=989.0)
    p.add_argument("--ceiling-tflops", type=float, default=808.0, help="measured bf16 matmul")
    p.add_argument("--out", help="JSON file for the results (rewritten after every variant)")
    p.add_argument(
        "--profile", help="trace one call of each mode (first variant) here; print where time went"
    )
    args = p.parse_args(argv)
    try:
        base = configs.apply_overrides(configs.get_config(args.config), args.overrides)
        base = dataclasses.replace(base, batch_size_per_device=args.batch)
        variants = [
            (name, configs.apply_overrides(base, ov), ov)
            for name, ov in parse_variants(args.variants)
        ]
    except configs.ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    if not variants:
        print("config error: --variants names no variant", file=sys.stderr)
        return 2
    result = {
        "config": args.config,
        "overrides": args.overrides,
        "device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
        "date": time.strftime("%Y-%m-%d"),
        "variants": {name: ov for name, _, ov in variants},
    }

    def save():
        if args.out:
            with open(args.out, "w") as f:
                clean = json.loads(json.dumps(result, default=str))
                for mode in ("step", "fwdbwd"):
                    for r in clean.get(mode, {}).values():
                        r.pop("_leaf_grad_norms", None)
                json.dump(clean, f, indent=2)

    for mode in args.modes.split(","):
        if mode not in ("step", "fwdbwd", "sample"):
            print(f"unknown mode {mode!r}", file=sys.stderr)
            return 2
        result[mode] = {}
        params = ref = None
        if mode == "sample":
            model = PanoVLAModel(base.model)
            params = jax.jit(model.init)(jax.random.key(0))
            params = _unzero(jax.tree.map(lambda x: x.astype(jnp.bfloat16), params))
        for name, cfg, _ in variants:
            # Only the first variant is traced: a profile costs time, and one is enough to
            # see where the time goes.
            trace = args.profile if args.profile and name == variants[0][0] else None
            try:
                if mode == "sample":
                    r, actions = bench_sample(
                        cfg,
                        params,
                        args.sample_batch,
                        max(args.steps, 10),
                        args.num_steps,
                        trace,
                        None if ref is None else ref[1],
                    )
                    if ref is None:
                        ref = (r, actions)
                    line = (
                        f"batch {r['batch']}, {r['num_steps']} steps: "
                        f"{r['latency_ms_median']:.2f} ms median "
                        f"(p90 {r['latency_ms_p90']:.2f}), compile {r['compile_s']:.0f} s"
                    )
                else:
                    r = bench_train(cfg, args.steps, mode, trace, ref)
                    ref = ref or r
                    r["mfu"] = r["achieved_tflops_per_device"] / args.peak_tflops
                    r["mfu_vs_ceiling"] = r["achieved_tflops_per_device"] / args.ceiling_tflops
                    line = (
                        f"batch {r['global_batch']}: {r['step_s_median'] * 1e3:.1f} ms/step, "
                        f"{r['samples_per_s']:.1f} samples/s, "
                        f"{r['achieved_tflops_per_device']:.1f} TFLOP/s/device, MFU "
                        f"{100 * r['mfu']:.1f}% ({100 * r['mfu_vs_ceiling']:.1f}% of ceiling), "
                        f"peak {r['peak_memory_gib']} GiB (XLA plan {r['xla_memory_gib']}), "
                        f"compile {r['compile_s']:.0f} s, "
                        f"first step {r['first_step']}"
                    )
                if "vs_first_variant" in r:
                    line += f", vs first variant {r['vs_first_variant']}"
                print(f"[{mode}:{name}] {line}", flush=True)
            except Exception as e:  # noqa: BLE001 - one failing variant must not stop the rest
                r = {"error": f"{type(e).__name__}: {str(e)[:500]}"}
                print(f"[{mode}:{name}] FAILED {r['error']}", flush=True)
            result[mode][name] = r
            save()
        del params
    return 0


if __name__ == "__main__":
    sys.exit(main())
