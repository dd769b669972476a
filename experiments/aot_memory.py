"""Ahead-of-time memory analysis of the sharded train step: per-device bytes, nothing allocated.

`python -m experiments.aot_memory --config panovla --devices 1 4 8 [--fsdp N | --fsdp-all]
[--batch 64] [--out FILE.json] [field=value ...]`

For every device count a fresh subprocess is started with
`XLA_FLAGS=--xla_force_host_platform_device_count=N` (so the CPU backend shows N devices); it
builds the trainer on a (data, fsdp) mesh, lowers `trainer.step_fn` with `jax.ShapeDtypeStruct`
inputs that carry their shardings (the train state from `trainer.abstract_state()` and
`trainer.state_shardings`, the batch from the shapes of `training.trainer.fake_batch` with
`sharding.batch_sharding`), compiles it and reads XLA's memory analysis of one device's
partition. Next to it come the analytic per-device bytes of the state, summed from the shard
shapes of the shardings.

Layouts per device count: pure FSDP (fsdp = N) and data parallel only (fsdp = 1) by default;
`--fsdp-all` gives pure FSDP only, `--fsdp K` the single mesh (N / K, K).

The CPU compiler is a proxy for the GPU one: it fuses, schedules and rematerialises
differently, so temp bytes are an estimate of the GPU's activation memory, while argument and
output bytes (the state and the batch) carry over exactly.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
import math
import os
import subprocess
import sys
import time

import numpy as np

# Field names of jax's CompiledMemoryStats that this script reports (bytes, per device).
MEMORY_FIELDS = (
    "argument_size_in_bytes",
    "output_size_in_bytes",
    "alias_size_in_bytes",
    "temp_size_in_bytes",
    "generated_code_size_in_bytes",
)
GIB = 2**30


def _shard_bytes(leaf, leaf_sharding) -> tuple[int, int]:
    """(bytes of the whole array, bytes of the shard one device holds)."""
    shape = tuple(leaf.shape)
    itemsize = np.dtype(leaf.dtype).itemsize
    return math.prod(shape) * itemsize, math.prod(leaf_sharding.shard_shape(shape)) * itemsize


def _tree_bytes(tree, shardings) -> dict:
    import jax

    leaves = jax.tree.leaves(tree)
    shs = jax.tree.leaves(shardings, is_leaf=lambda x: isinstance(x, jax.sharding.Sharding))
    if len(leaves) != len(shs):
        raise ValueError(f"state has {len(leaves)} leaves but {len(shs)} shardings")
    total = per_device = 0
    for leaf, sh in zip(leaves, shs):
        t, d = _shard_bytes(leaf, sh)
        total, per_device = total + t, per_device + d
    return {"global_bytes": total, "per_device_bytes": per_device}


def abstract_batch(cfg, global_batch: int, batch_sharding) -> dict:
    """ShapeDtypeStructs of a fake batch of `global_batch` examples, sharded on the batch axis.

    `fake_batch` builds numpy arrays, which cannot be traced under jax.eval_shape, so its
    shapes are read from a real one-example batch (cheap) and the leading axis is set to
    `global_batch`."""
    import jax

    from panovla_jax.training.trainer import fake_batch

    one = fake_batch(cfg, 1)

    def grow(x):
        if not x.shape or x.shape[0] != 1:
            raise ValueError(f"fake batch leaf of shape {x.shape} has no leading batch axis")
        return jax.ShapeDtypeStruct((global_batch, *x.shape[1:]), x.dtype, sharding=batch_sharding)

    return jax.tree.map(grow, one)


def analyze(cfg, n_devices: int, fsdp: int) -> dict:
    """Compile the train step of `cfg` for the first `n_devices` devices with an fsdp axis of
    `fsdp`, and return its per-device memory figures (bytes). Allocates no device arrays."""
    import jax

    from panovla_jax.training import sharding
    from panovla_jax.training import trainer as trainer_lib

    if jax.device_count() < n_devices:
        raise RuntimeError(
            f"{n_devices} devices asked for, {jax.device_count()} present "
            "(set XLA_FLAGS=--xla_force_host_platform_device_count)"
        )
    cfg = dataclasses.replace(cfg, fsdp_devices=fsdp)
    t0 = time.perf_counter()
    tr = trainer_lib.build(cfg, jax.devices()[:n_devices])
    state = tr.abstract_state()
    state_in = jax.tree.map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), state, tr.state_shardings
    )
    batch_sh = sharding.batch_sharding(tr.mesh)
    batch = abstract_batch(cfg, tr.global_batch_size, batch_sh)
    lowered = tr.step_fn.lower(state_in, batch)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    mem = compiled.memory_analysis()
    xla = {f: int(getattr(mem, f)) for f in MEMORY_FIELDS}
    # What one device holds at the peak of the step: live inputs and outputs (donated state
    # buffers counted once) plus XLA's scratch.
    xla["total_bytes"] = (
        xla["argument_size_in_bytes"]
        + xla["output_size_in_bytes"]
        - xla["alias_size_in_bytes"]
        + xla["temp_size_in_bytes"]
    )
    analytic = {
        "trainable": _tree_bytes(state.trainable, tr.state_shardings.trainable),
        "frozen": _tree_bytes(state.frozen, tr.state_shardings.frozen),
        "opt_state": _tree_bytes(state.opt_state, tr.state_shardings.opt_state),
        "state": _tree_bytes(state, tr.state_shardings),
        "batch": _tree_bytes(batch, jax.tree.map(lambda _: batch_sh, batch)),
    }
    return {
        "devices": n_devices,
        "mesh": dict(tr.mesh.shape),
        "layout": "dp" if fsdp == 1 and n_devices > 1 else f"fsdp{fsdp}",
        "batch_per_device": cfg.batch_size_per_device,
        "global_batch": tr.global_batch_size,
        "fsdp_min_bytes": cfg.fsdp_min_bytes,
        "lower_s": t1 - t0,
        "compile_s": t2 - t1,
        "xla_per_device": xla,
        "analytic": analytic,
    }


def _worker(args) -> int:
    """Runs in the subprocess that has the forced devices; prints one JSON line."""
    from experiments import configs

    cfg = configs.apply_overrides(configs.get_config(args.config), args.overrides)
    cfg = dataclasses.replace(cfg, batch_size_per_device=args.batch)
    r = analyze(cfg, args.worker_devices, args.worker_fsdp)
    print("AOT_RESULT " + json.dumps(r), flush=True)
    return 0


def run_one(
    config: str, overrides: list[str], batch: int, n: int, fsdp: int, timeout: float = 1200
) -> dict:
    """analyze() of a named config in a fresh subprocess with n forced host devices; a dict
    with "error" where it failed or ran past `timeout` seconds."""
    env = dict(os.environ)
    flag = f"--xla_force_host_platform_device_count={n}"
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flag}".strip()
    env["JAX_PLATFORMS"] = "cpu"
    cmd = [
        sys.executable,
        "-m",
        "experiments.aot_memory",
        "--config",
        config,
        "--batch",
        str(batch),
        "--worker-devices",
        str(n),
        "--worker-fsdp",
        str(fsdp),
        *overrides,
    ]
    t = time.perf_counter()
    try:
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"devices": n, "fsdp": fsdp, "error": f"timed out after {timeout} s"}
    for line in p.stdout.splitlines():
        if line.startswith("AOT_RESULT "):
            r = json.loads(line[len("AOT_RESULT ") :])
            r["wall_s"] = time.perf_counter() - t
            return r
    lines = (p.stderr or p.stdout).strip().splitlines()
    # The exception line says what went wrong; the lines after it are jax's boilerplate.
    errors = [ln for ln in lines if "Error" in ln and not ln.startswith(" ")]
    what = errors[-1] if errors else " | ".join(lines[-3:])
    return {"devices": n, "fsdp": fsdp, "error": f"exit {p.returncode}: {what}"}


def layouts(n: int, fsdp: int | None, fsdp_all: bool) -> list[int]:
    """fsdp sizes to analyse on n devices."""
    if fsdp is not None:
        if n % fsdp:
            raise ValueError(f"--fsdp {fsdp} does not divide the device count {n}")
        return [fsdp]
    if fsdp_all or n == 1:
        return [n]
    return [n, 1]


def table(results: list[dict]) -> str:
    head = (
        f"{'dev':>4} {'layout':>7} {'batch':>6} {'args':>8} {'out':>8} {'alias':>8} {'temp':>8}"
        f" {'code':>7} {'total':>8} | {'params':>8} {'opt':>8} {'state':>8} {'compile':>8}"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        if "error" in r:
            lines.append(f"{r['devices']:>4} fsdp={r['fsdp']}: {r['error']}")
            continue
        x, a = r["xla_per_device"], r["analytic"]
        params = a["trainable"]["per_device_bytes"] + a["frozen"]["per_device_bytes"]

        def g(v):
            return f"{v / GIB:8.2f}"

        lines.append(
            f"{r['devices']:>4} {r['layout']:>7} {r['batch_per_device']:>6}"
            f" {g(x['argument_size_in_bytes'])} {g(x['output_size_in_bytes'])}"
            f" {g(x['alias_size_in_bytes'])} {g(x['temp_size_in_bytes'])}"
            f" {x['generated_code_size_in_bytes'] / 2**20:6.1f}M {g(x['total_bytes'])} |"
            f" {g(params)} {g(a['opt_state']['per_device_bytes'])}"
            f" {g(a['state']['per_device_bytes'])} {r['compile_s']:7.0f}s"
        )
    lines.append("GiB per device (code in MiB); total = args + out - alias + temp")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="panovla")
    p.add_argument("overrides", nargs="*", help="field=value config overrides")
    p.add_argument("--devices", type=int, nargs="+", default=[1, 4, 8])
    group = p.add_mutually_exclusive_group()
    group.add_argument("--fsdp", type=int, help="fsdp axis size (must divide each count)")
    group.add_argument("--fsdp-all", action="store_true", help="pure FSDP only (fsdp = N)")
    p.add_argument("--batch", type=int, default=64, help="per-device training batch")
    p.add_argument("--timeout", type=float, default=1200, help="seconds per subprocess")
    p.add_argument("--out", help="JSON file for the results (rewritten after every run)")
    p.add_argument("--worker-devices", type=int, help=argparse.SUPPRESS)
    p.add_argument("--worker-fsdp", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    from experiments import configs

    try:
        configs.apply_overrides(configs.get_config(args.config), args.overrides)
        jobs = [(n, f) for n in args.devices for f in layouts(n, args.fsdp, args.fsdp_all)]
    except (configs.ConfigError, ValueError) as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    if args.worker_devices is not None:
        return _worker(args)

    import tqdm

    result = {
        "config": args.config,
        "overrides": args.overrides,
        "batch_per_device": args.batch,
        "date": time.strftime("%Y-%m-%d"),
        "jax": importlib.metadata.version("jax"),
        "backend": "cpu (forced host devices)",
        "runs": [],
    }
    for n, f in tqdm.tqdm(jobs, desc="compiling", unit="layout"):
        result["runs"].append(run_one(args.config, args.overrides, args.batch, n, f, args.timeout))
        if args.out:
            with open(args.out, "w") as fh:
                json.dump(result, fh, indent=2)
    print(table(result["runs"]))
    return 1 if any("error" in r for r in result["runs"]) else 0


if __name__ == "__main__":
    sys.exit(main())
