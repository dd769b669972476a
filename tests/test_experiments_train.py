"""``experiments.train`` as a user meets it: a corrupted newest checkpoint is skipped (named, and
moved aside) and training resumes from the previous step with each metrics step logged once; a
missing, empty or not-a-directory dataset is one ``error:`` line, leaves no ``run.json``, and
the corrected command then trains; and the README's debug path: a synthetic run serves as it
is (its tokenizer is saved, or rebuilt for a run saved without one), through ``experiments.serve``
with its message cap. Tiny ``debug`` config, CPU."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import websockets

from data_pipeline import DatasetWriter
from data_pipeline.synthetic import synthetic_episode
from experiments import policies, train
from panovla_jax import embodiment
from panovla_jax.serving.client import PolicyClient
from panovla_jax.serving.robot_adapter import dry_run_adapter
from panovla_jax.training import checkpoint

sys.path.insert(0, os.path.dirname(__file__))
import checkpoint_faults  # noqa: E402

# Small and fast: 6 steps, a checkpoint every 3, every step logged.
FLAGS = ["num_train_steps=6", "save_every=3", "log_every=1", "batch_size_per_device=2"]


def _main(run_dir, *overrides) -> int:
    return train.main(["--config", "debug", f"checkpoint_dir={run_dir}", *FLAGS, *overrides,
                       "--no-progress"])  # fmt: skip


def _metric_steps(run_dir) -> list[int]:
    lines = (run_dir / train.METRICS_FILE).read_text().splitlines()
    return [json.loads(line)["step"] for line in lines]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A debug run trained to step 6 (checkpoints at 3 and 6)."""
    run_dir = tmp_path_factory.mktemp("train") / "debug"
    assert _main(run_dir) == 0
    assert checkpoint.steps_newest_first(run_dir / policies.CHECKPOINTS) == [6, 3]
    assert _metric_steps(run_dir) == [1, 2, 3, 4, 5, 6]
    return run_dir


@pytest.mark.parametrize(
    "corrupt",
    [
        pytest.param(checkpoint_faults.truncate_params, marks=pytest.mark.slow),  # the bound
        checkpoint_faults.truncate_meta,
        checkpoint_faults.remove_params,
    ],
)
def test_a_corrupted_newest_checkpoint_is_skipped_and_training_resumes_before_it(
    trained, tmp_path, corrupt, capsys, caplog
):
    run_dir = tmp_path / "debug"
    shutil.copytree(trained, run_dir)
    corrupt(run_dir / policies.CHECKPOINTS / "6")
    caplog.set_level(logging.WARNING, logger="panovla_jax.training.checkpoint")
    capsys.readouterr()
    assert _main(run_dir, "num_train_steps=9") == 0
    out = capsys.readouterr().out
    assert f"resumed {run_dir} at step 3 (skipped unreadable step(s) 6" in out
    skipped = [r.getMessage() for r in caplog.records if "skipped" in r.getMessage()]
    assert len(skipped) == 1 and "step 6" in skipped[0]
    # Trained on from 3 to 9: step 6 saved again, the bad one kept aside; each step logged once.
    assert checkpoint.steps_newest_first(run_dir / policies.CHECKPOINTS)[:2] == [9, 6]
    assert (run_dir / train.UNREADABLE / "6").is_dir()
    assert _metric_steps(run_dir) == list(range(1, 10))
    meta = json.loads((run_dir / policies.CHECKPOINTS / "9" / "meta" / "metadata").read_text())
    assert meta["step"] == 9


def test_when_no_checkpoint_reads_training_stops_with_one_line(trained, tmp_path, capsys):
    run_dir = tmp_path / "debug"
    shutil.copytree(trained, run_dir)
    for step in (3, 6):
        checkpoint_faults.remove_params(run_dir / policies.CHECKPOINTS / str(step))
    capsys.readouterr()
    assert _main(run_dir, "num_train_steps=9") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: no checkpoint under")
    assert "step 6" in err[0] and "step 3" in err[0]


def _dataset(root):
    from data_pipeline.stats import main as stats_main

    rng = np.random.default_rng(3)
    with DatasetWriter(root) as w:
        for n in (20, 18):
            w.add_episode(synthetic_episode(rng, num_frames=n))
    assert stats_main([str(root), "--action-horizon", "8"]) == 0
    tok = policies.tiny_tokenizer(root.parent / "tok")
    shutil.copyfile(tok, root / "tokenizer.model")
    return root


@pytest.mark.parametrize(
    "make_bad, message",
    [
        (lambda p: p, "no such dataset"),
        (lambda p: (p.mkdir(), p)[1], "holds no manifest.json"),
        (lambda p: (p.write_text("x"), p)[1], "a file, not a dataset"),
    ],
    ids=["missing", "empty", "file"],
)
def test_a_bad_dataset_is_one_line_and_the_corrected_rerun_trains(
    tmp_path, make_bad, message, capsys
):
    bad = make_bad(tmp_path / "data")
    run_dir = tmp_path / "run"
    data = ["data.source=dataset", "num_train_steps=2", "save_every=2"]
    assert _main(run_dir, *data, f"data.dataset={bad}") == 1
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], captured.err
    assert "Traceback" not in captured.err
    assert not (run_dir / checkpoint.RUN_FILE).exists()
    good = _dataset(tmp_path / "good")
    assert _main(run_dir, *data, f"data.dataset={good}") == 0
    assert json.loads((run_dir / checkpoint.RUN_FILE).read_text())["config"]["data"][
        "dataset"
    ] == str(good)
    assert checkpoint.steps_newest_first(run_dir / policies.CHECKPOINTS) == [2]
    # and the run keeps how its dataset stored the frames, which serving applies to raw images
    codec = json.loads((run_dir / policies.ASSETS / policies.IMAGE_CODEC_NAME).read_text())
    # the writer's defaults
    assert codec == {"image_format": "jpeg", "jpeg_quality": 95, "jpeg_chroma": "444"}


def test_the_readme_debug_run_serves(trained, tmp_path):
    """`experiments.train --config debug` → `experiments.serve --checkpoint runs/debug`: the run
    holds a tokenizer, and its policy answers an observation with a [H, 17] chunk."""
    assert (trained / policies.ASSETS / "tokenizer.model").is_file()
    obs = dry_run_adapter((28, 28), 16).read_observation() | {"prompt": "move the pen"}
    policy = policies.load_policy(trained)
    assert policy.metadata["tokenizer_source"].endswith("tokenizer.model")
    chunk = policy.infer(obs)["actions"]
    assert chunk.shape == (8, embodiment.ACTION_DIM) and np.isfinite(chunk).all()
    # A synthetic run saved before runs kept a tokenizer gets the same one rebuilt.
    old = tmp_path / "old"
    shutil.copytree(trained, old)
    (old / policies.ASSETS / "tokenizer.model").unlink()
    rebuilt = policies.load_policy(old)
    assert rebuilt.metadata["tokenizer_source"] == policies.SYNTHETIC_TOKENIZER
    np.testing.assert_allclose(rebuilt.infer(obs)["actions"], chunk, atol=1e-5)


def test_the_readme_debug_run_serves_over_the_cli_with_a_message_cap(trained):
    """`python -m experiments.serve --checkpoint RUN --max-message-mb 1`: the debug run serves,
    the cap is in the metadata, a bigger message closes only that connection."""
    repo = Path(__file__).parent.parent
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.serve", "--checkpoint", str(trained), "--port", "0",
         "--max-message-mb", "1", "--workers", "1"],
        cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )  # fmt: skip
    try:
        lines = []
        for line in proc.stdout:  # the address is printed once the sampler is warm
            lines.append(line)
            if line.startswith("serving on "):
                break
        assert lines and lines[-1].startswith("serving on "), lines
        uri = lines[-1].split()[2]
        obs = dry_run_adapter((28, 28), 16).read_observation() | {"prompt": "move the pen"}
        with PolicyClient(uri) as client:
            assert client.metadata["max_message_bytes"] == 2**20
            assert client.infer(obs)["actions"].shape == (8, embodiment.ACTION_DIM)
            with pytest.raises(websockets.ConnectionClosed):
                client.send_raw(b"\0" * (2 * 2**20), timeout=30)
        with PolicyClient(uri) as client:  # the server went on
            assert client.infer(obs)["actions"].shape == (8, embodiment.ACTION_DIM)
        proc.terminate()
        assert proc.wait(timeout=30) == 0
    finally:
        proc.kill()
        proc.wait()


def test_a_frozen_group_with_nothing_to_load_names_the_override(capsys):
    from experiments import train

    rc = train.main(["--config", "pi05_move_pen", "data.dataset=/nonexistent"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "pretrained=" in err and "allow_random_frozen" in err
