"""Orbax checkpoints of a training run.

Layout of one run directory:
  <dir>/<step>/params      full parameter tree (trainable float32 + frozen), what a policy loads
  <dir>/<step>/opt_state   optimizer moments of the trainable parameters
  <dir>/<step>/meta        JSON: step, resolved config, norm stats, data-loader state, run id

Saves are asynchronous; a keep policy drops old steps. A run directory belongs to one run: the
config's fingerprint is kept in `<dir>/run.json`, and starting a different run over it is
refused unless the caller asks to overwrite.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import jax
import orbax.checkpoint as ocp

RUN_FILE = "run.json"


class RunMismatchError(RuntimeError):
    """The checkpoint directory holds a different run."""


# Fields that may change between invocations of the same run: how long it runs, how often it
# logs and saves, where it lives. Everything else defines the run.
_NON_IDENTITY_FIELDS = (
    "num_train_steps",
    "save_every",
    "keep",
    "log_every",
    "overwrite",
    "checkpoint_dir",
)


def fingerprint(config_json: str) -> str:
    config = json.loads(config_json)
    for key in _NON_IDENTITY_FIELDS:
        config.pop(key, None)
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


def claim_run_dir(directory: str | os.PathLike, config_json: str, *, overwrite: bool) -> bool:
    """Make `directory` this run's. Returns True when it already holds this run (resume).

    Refuses (RunMismatchError) a directory of a different run unless overwrite=True, which
    deletes it first.
    """
    directory = Path(directory)
    run_file = directory / RUN_FILE
    fp = fingerprint(config_json)
    if run_file.exists():
        existing = json.loads(run_file.read_text())
        if existing.get("fingerprint") == fp:
            return True
        if not overwrite:
            raise RunMismatchError(
                f"{directory} holds a different run (config fingerprint "
                f"{existing.get('fingerprint')} vs {fp}); pass overwrite=True to replace it or "
                f"choose another checkpoint_dir"
            )
        shutil.rmtree(directory)
    elif directory.exists() and any(directory.iterdir()):
        if not overwrite:
            raise RunMismatchError(
                f"{directory} is not empty and holds no run.json; pass overwrite=True to "
                f"replace it or choose another checkpoint_dir"
            )
        shutil.rmtree(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if jax.process_index() == 0:
        tmp = run_file.with_suffix(".tmp")
        tmp.write_text(json.dumps({"fingerprint": fp, "config": json.loads(config_json)}))
        tmp.rename(run_file)
    return False


def manager(directory: str | os.PathLike, *, keep: int = 3, async_save: bool = True):
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, create=True, enable_async_checkpointing=async_save
    )
    return ocp.CheckpointManager(
        Path(directory).absolute(), options=options, item_names=("params", "opt_state", "meta")
    )


def save(mngr: ocp.CheckpointManager, step: int, params, opt_state, meta: dict) -> None:
    mngr.save(
        step,
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(params),
            opt_state=ocp.args.StandardSave(opt_state),
            meta=ocp.args.JsonSave(meta),
        ),
    )


def restore(mngr: ocp.CheckpointManager, step: int, abstract_params, abstract_opt_state):
    """→ (params, opt_state, meta); abstract trees carry the target shardings."""
    out = mngr.restore(
        step,
        args=ocp.args.Composite(
            params=ocp.args.StandardRestore(abstract_params),
            opt_state=ocp.args.StandardRestore(abstract_opt_state),
            meta=ocp.args.JsonRestore(),
        ),
    )
    return out["params"], out["opt_state"], out["meta"]


def latest_step(directory: str | os.PathLike) -> int | None:
    """Newest complete step under a run directory (None when there is none)."""
    directory = Path(directory)
    if not directory.exists():
        return None
    steps = [int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit()]
    complete = [s for s in steps if (directory / str(s) / "meta").exists()]
    return max(complete) if complete else None


def load_for_inference(directory: str | os.PathLike, step: int | None = None):
    """Params and meta of a run's step (newest by default), restored on the default device."""
    directory = Path(directory).absolute()
    step = latest_step(directory) if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint steps under {directory}")
    params = ocp.StandardCheckpointer().restore(directory / str(step) / "params")
    meta = ocp.Checkpointer(ocp.JsonCheckpointHandler()).restore(directory / str(step) / "meta")
    return params, meta
