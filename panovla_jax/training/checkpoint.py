"""Orbax checkpoints of a training run.

Layout of one run directory:
  <dir>/<step>/params      full parameter tree (trainable float32 + frozen), what a policy loads
  <dir>/<step>/opt_state   optimizer moments of the trainable parameters
  <dir>/<step>/meta        JSON: step, resolved config, norm stats, data-loader state, run id

Saves are asynchronous; a keep policy drops old steps. A run directory belongs to one run: the
config's fingerprint is kept in `<dir>/run.json`, and starting a different run over it is
refused unless the caller asks to overwrite.

Restoring without a step (:func:`restore_latest`, :func:`load_for_inference`) takes the newest
step that reads: a step whose files are missing, truncated or corrupted (a kill mid-save, a
full disk) is skipped with a warning naming the step and why, and the previous one is tried.
:class:`CheckpointError` says so when none reads.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from pathlib import Path

import jax
import orbax.checkpoint as ocp

RUN_FILE = "run.json"

log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """No checkpoint step of a directory reads; the message lists each step and why."""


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


def steps_newest_first(directory: str | os.PathLike) -> list[int]:
    """Step folders under a run's checkpoint directory, newest first (complete or not)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted((int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit()),
                  reverse=True)  # fmt: skip


def latest_step(directory: str | os.PathLike) -> int | None:
    """Newest complete step under a run directory (None when there is none)."""
    directory = Path(directory)
    complete = [s for s in steps_newest_first(directory) if (directory / str(s) / "meta").exists()]
    return complete[0] if complete else None


def _why(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return f"{type(error).__name__}: {text[:300]}"


def _newest_that_reads(directory: Path, load, items: tuple[str, ...]):
    """(step, load(step)) of the newest step that loads; warns per skipped step."""
    skipped = []
    for step in steps_newest_first(directory):
        try:
            for item in items:
                if not (directory / str(step) / item).exists():
                    raise FileNotFoundError(f"{directory / str(step) / item} is missing")
            return step, load(step)
        except Exception as e:  # any unreadable file: try the previous step
            skipped.append(f"step {step} ({_why(e)})")
            log.warning("checkpoint step %d in %s skipped: %s", step, directory, _why(e))
    if not skipped:
        raise FileNotFoundError(f"no checkpoint steps under {directory}")
    raise CheckpointError(f"no checkpoint under {directory} reads: {'; '.join(skipped)}")


def restore_latest(mngr: ocp.CheckpointManager, abstract_params, abstract_opt_state):
    """(step, params, opt_state, meta) of the newest step that restores, or (None, ...) when the
    directory has no steps. A step that fails to restore is skipped with a warning; raises
    CheckpointError when every step fails."""
    directory = Path(mngr.directory)
    if not steps_newest_first(directory):
        return None, None, None, None

    def load(step):
        params, opt_state, meta = restore(mngr, step, abstract_params, abstract_opt_state)
        if not isinstance(meta, dict) or meta.get("step") != step:
            raise ValueError(f"meta of step {step} does not name that step")
        return params, opt_state, meta

    step, (params, opt_state, meta) = _newest_that_reads(
        directory, load, ("params", "opt_state", "meta")
    )
    return step, params, opt_state, meta


def load_for_inference(directory: str | os.PathLike, step: int | None = None):
    """Params and meta of a run's step, restored on the default device.

    ``step`` None: the newest step that reads (unreadable newer ones skipped with a warning).
    """
    directory = Path(directory).absolute()

    def load(s):
        params = ocp.StandardCheckpointer().restore(directory / str(s) / "params")
        meta = ocp.Checkpointer(ocp.JsonCheckpointHandler()).restore(directory / str(s) / "meta")
        return params, meta

    if step is not None:
        return load(step)
    return _newest_that_reads(directory, load, ("params", "meta"))[1]
