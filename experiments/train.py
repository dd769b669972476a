"""Train a policy: `python -m experiments.train --config NAME [field=value ...]`.

NAME is a registered config (`--list` shows them; `debug` runs on a CPU in about a minute) or
a JSON file written by an earlier run (`<run_dir>/run.json` holds one under "config").
The resolved config is printed and saved with every checkpoint. A run directory that already
holds this run resumes from its newest checkpoint that reads (a newer one that is truncated or
corrupt is skipped with a warning naming the step and why, and moved to
`<run>/checkpoints_unreadable/`); one of a different run is refused unless `overwrite=true`.
The run directory is claimed (`run.json`) only once the data has opened, and a data or
checkpoint problem is one `error: ...` line with exit status 1. `metrics.jsonl` never holds a
step twice: a resume drops the lines logged past the step it restarts from. Several hosts:
start one process per host with `--multihost` (and the usual JAX coordinator environment);
each host reads its own share of the data.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from data_pipeline.manifest import DatasetError
from experiments import configs, policies
from panovla_jax.training import checkpoint, sharding
from panovla_jax.training import trainer as trainer_lib
from panovla_jax.training.config import TrainConfig
from panovla_jax.training.metrics_log import MetricsLog
from panovla_jax.training.synthetic import SyntheticSource

log = logging.getLogger("train")

METRICS_FILE = "metrics.jsonl"  # one JSON line per logged step (training.metrics_log)
UNREADABLE = "checkpoints_unreadable"  # step folders a resume skipped, moved out of the way


class NonFiniteLossError(RuntimeError):
    """Training produced NaN/Inf; the message names the step and the last good checkpoint."""


def make_data(cfg: TrainConfig, local_batch_size: int, trainer=None, progress: bool = True):
    """The batch iterator for this host, with get_state/set_state; and the norm stats. With
    data.feature_cache the trainer's frozen encoders fill the cache first if it lacks them."""
    if cfg.data.source == "synthetic":
        return SyntheticSource(cfg.model, local_batch_size, cfg.data.synthetic_size, cfg.seed), None
    if cfg.data.source != "dataset":
        raise configs.ConfigError(
            f"data.source must be 'dataset' or 'synthetic', got {cfg.data.source!r}"
        )
    from data_pipeline import loader as loader_lib

    features = None
    if cfg.data.feature_cache:
        if trainer is None:
            raise configs.ConfigError("data.feature_cache needs the run's trainer (its encoders)")
        try:
            spec, encode = trainer.feature_plan()
        except ValueError as e:
            raise configs.ConfigError(str(e)) from None
        features = loader_lib.feature_cache_for_training(cfg, spec, encode, progress=progress)
        print(f"feature cache {features.directory}: {', '.join(features.fields)}", flush=True)
    return loader_lib.loader_for_training(cfg, local_batch_size, features=features)


def run(
    cfg: TrainConfig, *, progress: bool = True, max_steps: int | None = None, data=None
) -> dict:
    """Train until cfg.num_train_steps (or for `max_steps` more in this call).

    `data` replaces the configured batch source (an iterator with get_state/set_state).
    """
    trainer = trainer_lib.build(cfg)
    config_json = cfg.to_json()
    run_dir = Path(cfg.run_dir)
    stats = None
    if data is None:
        # The data opens before the run directory is claimed: a run refused for its data leaves
        # nothing behind, so rerunning with the corrected data.dataset= is still this run.
        data, stats = make_data(cfg, trainer.local_batch_size, trainer, progress)
    resuming = checkpoint.claim_run_dir(run_dir, config_json, overwrite=cfg.overwrite)
    norm_stats = None  # JSON form, for the checkpoint meta; None for synthetic data
    if stats is not None:
        norm_stats = {k: v.to_json() for k, v in stats.items()}
        if jax.process_index() == 0:
            policies.write_assets(
                run_dir, stats, policies.dataset_tokenizer(cfg), policies.dataset_image_codec(cfg)
            )
    elif cfg.data.source == "synthetic" and jax.process_index() == 0:
        policies.write_synthetic_tokenizer(run_dir)  # so the run serves as it is
    ckpt_dir = run_dir / policies.CHECKPOINTS
    mngr = checkpoint.manager(ckpt_dir, keep=cfg.keep)
    restored = trainer.restore_state(mngr) if resuming else None
    start = None
    if restored is not None:
        start, state, loader_state, _ = restored
        data.set_state(loader_state)
        skipped = [s for s in checkpoint.steps_newest_first(ckpt_dir) if s > start]
        if skipped:
            mngr = _set_aside(mngr, run_dir, skipped, keep=cfg.keep)
        note = (
            ""
            if not skipped
            else f" (skipped unreadable step(s) {', '.join(map(str, skipped))}, moved to "
            f"{run_dir / UNREADABLE}; the warnings above say why)"
        )
        print(f"resumed {run_dir} at step {start}{note}", flush=True)
    else:
        state = trainer.init_state()
    step = int(state.step)
    print(f"config {cfg.name}:\n{config_json}", flush=True)
    print(trainer_lib.parameter_overview(state), flush=True)

    metrics = MetricsLog(run_dir / METRICS_FILE, resume_step=start or 0)
    tb = _tensorboard(run_dir)
    end = cfg.num_train_steps if max_steps is None else min(cfg.num_train_steps, step + max_steps)
    last_saved = start
    history = []
    bar = tqdm(total=end, initial=step, disable=not progress, desc=cfg.name, dynamic_ncols=True)
    t0 = time.time()
    try:
        while step < end:
            batch = sharding.to_global_batch(next(data), trainer.mesh)
            state, out = trainer.step_fn(state, batch)
            step += 1
            out = jax.device_get(out)
            if not bool(out["finite"]):
                mngr.wait_until_finished()
                raise NonFiniteLossError(
                    f"non-finite loss ({float(out['loss'])}) or gradient at step {step}; "
                    f"stopped. Last good checkpoint: "
                    f"{'step ' + str(last_saved) if last_saved is not None else 'none'} in "
                    f"{run_dir / policies.CHECKPOINTS}"
                )
            loss = float(out["loss"])
            history.append(loss)
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4f}")
            if step % cfg.log_every == 0 or step == end:
                record = {
                    "step": step,
                    "loss": loss,
                    "grad_norm": float(out["grad_norm"]),
                    "param_norm": float(out["param_norm"]),
                    "steps_per_s": cfg.log_every / max(time.time() - t0, 1e-9),
                }
                t0 = time.time()
                metrics.write(record)
                if tb is not None:
                    for k, v in record.items():
                        if k != "step":
                            tb.add_scalar(f"train/{k}", v, step)
                if not progress:
                    print(json.dumps(record), flush=True)
            if step % cfg.save_every == 0 or step == cfg.num_train_steps:
                trainer.save(
                    mngr, state, trainer.checkpoint_meta(step, data.get_state(), norm_stats)
                )
                last_saved = step
    finally:
        bar.close()
        mngr.wait_until_finished()
        metrics.close()
        if tb is not None:
            tb.close()
    return {"step": step, "losses": history, "run_dir": str(run_dir)}


def _set_aside(mngr, run_dir: Path, steps: list[int], *, keep: int):
    """Move unreadable step folders out of the checkpoint directory (into ``<run>/UNREADABLE``,
    kept for a post-mortem) so the resumed run can save those steps again; returns a manager
    reopened on the directory as it now is."""
    mngr.close()
    if jax.process_index() == 0:  # one host moves the shared folders
        aside = run_dir / UNREADABLE
        aside.mkdir(exist_ok=True)
        for step in steps:
            dest = aside / str(step)
            n = 1
            while dest.exists():  # the same step may go bad twice
                dest = aside / f"{step}.{n}"
                n += 1
            (run_dir / policies.CHECKPOINTS / str(step)).rename(dest)
    return checkpoint.manager(run_dir / policies.CHECKPOINTS, keep=keep)


def _tensorboard(run_dir: Path):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(run_dir / "tensorboard")) if jax.process_index() == 0 else None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", help="registered config name or a config JSON file")
    parser.add_argument("overrides", nargs="*", help="field=value overrides")
    parser.add_argument("--list", action="store_true", help="list registered configs")
    parser.add_argument("--multihost", action="store_true", help="jax.distributed.initialize()")
    parser.add_argument("--no-progress", action="store_true", help="log lines instead of a bar")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.list:
        print("\n".join(sorted(configs.REGISTRY)))
        return 0
    if not args.config:
        parser.error("--config is required (see --list)")
    try:
        cfg = configs.load_config(args.config, args.overrides)
    except configs.ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    try:  # no silent random start, nor a traceback after the data loads
        cfg.check_sources()
    except ValueError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    if args.multihost:
        jax.distributed.initialize()
    try:
        result = run(cfg, progress=not args.no_progress)
    except (
        NonFiniteLossError,
        checkpoint.RunMismatchError,
        checkpoint.CheckpointError,
        configs.ConfigError,
        DatasetError,
    ) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    losses = result["losses"]
    if losses:
        k = max(1, len(losses) // 10)
        print(
            f"loss: first {np.mean(losses[:k]):.4f} → last {np.mean(losses[-k:]):.4f} "
            f"over {len(losses)} steps; checkpoints in {result['run_dir']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
