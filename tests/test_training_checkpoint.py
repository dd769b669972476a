"""Checkpoint restore falls back past a corrupted newest step (truncated params, truncated meta
JSON, missing params folder), naming the step it skipped and why; metrics.jsonl keeps each step
once across a resume."""

from __future__ import annotations

import json
import logging
import os
import sys

import jax
import numpy as np
import pytest

from panovla_jax.training import checkpoint
from panovla_jax.training.metrics_log import MetricsLog

sys.path.insert(0, os.path.dirname(__file__))
import checkpoint_faults  # noqa: E402


def _tree(step: int) -> dict:
    return {"w": np.full((64, 32), float(step), np.float32), "b": np.arange(8, dtype=np.float32)}


@pytest.fixture
def run(tmp_path):
    directory = tmp_path / "checkpoints"
    mngr = checkpoint.manager(directory, keep=5, async_save=False)
    for step in (10, 20, 30):
        checkpoint.save(mngr, step, _tree(step), {"m": np.zeros(3, np.float32)}, {"step": step})
    mngr.wait_until_finished()
    mngr.close()
    return directory


def _abstract():
    return (
        jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), _tree(0)),
        {"m": jax.ShapeDtypeStruct((3,), np.float32)},
    )


@pytest.mark.parametrize(
    "corrupt",
    [
        checkpoint_faults.truncate_params,
        checkpoint_faults.truncate_meta,
        checkpoint_faults.remove_params,
    ],
)
def test_restore_falls_back_to_the_newest_step_that_reads(run, corrupt, caplog):
    corrupt(run / "30")
    caplog.set_level(logging.WARNING, logger="panovla_jax.training.checkpoint")
    mngr = checkpoint.manager(run, keep=5, async_save=False)
    step, params, _, meta = checkpoint.restore_latest(mngr, *_abstract())
    mngr.close()
    assert step == 20 and meta["step"] == 20
    np.testing.assert_array_equal(params["w"], _tree(20)["w"])
    skipped = [r.getMessage() for r in caplog.records if "skipped" in r.getMessage()]
    assert len(skipped) == 1 and "step 30" in skipped[0] and str(run) in skipped[0]
    # The inference path falls back the same way.
    params, meta = checkpoint.load_for_inference(run)
    assert meta["step"] == 20
    np.testing.assert_array_equal(np.asarray(params["w"]), _tree(20)["w"])


def test_when_no_step_reads_the_error_lists_each_and_why(run):
    for step in (10, 20, 30):
        checkpoint_faults.remove_params(run / str(step))
    mngr = checkpoint.manager(run, keep=5, async_save=False)
    with pytest.raises(checkpoint.CheckpointError, match=r"step 30 .*missing.*step 20 .*step 10"):
        checkpoint.restore_latest(mngr, *_abstract())
    mngr.close()


def test_an_empty_directory_restores_nothing(tmp_path):
    mngr = checkpoint.manager(tmp_path / "none", async_save=False)
    assert checkpoint.restore_latest(mngr, *_abstract()) == (None, None, None, None)
    mngr.close()


def test_metrics_keep_each_step_once_across_a_resume(tmp_path):
    path = tmp_path / "metrics.jsonl"
    with MetricsLog(path) as log:
        for step in (10, 20, 30, 40):
            log.write({"step": step, "loss": 1.0 / step})
    with open(path, "a") as f:
        f.write('{"step": 50, "lo')  # killed mid-line
    # The last checkpoint was step 20: steps 30 and 40 are trained and logged again.
    with MetricsLog(path, resume_step=20) as log:
        assert log.dropped == 3
        for step in (30, 40):
            log.write({"step": step, "loss": 2.0 / step})
    steps = [json.loads(line)["step"] for line in path.read_text().splitlines()]
    assert steps == [10, 20, 30, 40]
    assert json.loads(path.read_text().splitlines()[-1])["loss"] == pytest.approx(2.0 / 40)
