"""The learning diagnostic end to end: a privileged-state policy trained by the same trainer and
loader fits its data, and its chunk at a training frame follows the expert's."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from data_pipeline import Dataset, prompt_vocab, stats
from data_pipeline.replay import reset_key_data
from experiments import collect, evaluate, policies, train
from panovla_jax import embodiment
from sim.twin_rollout import TwinClosedLoop


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_privileged_policy_fits_and_its_first_chunk_follows_the_expert(tmp_path):
    data = tmp_path / "data"
    argv = ["--task", "move_pen", "--episodes", "1", "--setting", "front", "--out", str(data),
            "--image-size", "28", "--pano-height", "16", "--pano-source", "direct"]  # fmt: skip
    assert collect.main(argv) == 0
    prompt_vocab.build(data)
    assert stats.main([str(data)]) == 0
    run = tmp_path / "run"
    rc = train.main(
        ["--config", "cpu_pi05_move_pen", "--no-progress", f"data.dataset={data}",
         "data.privileged_state=true", "batch_size_per_device=8", "num_train_steps=300",
         "optimizer.peak_lr=3e-3", "optimizer.warmup_steps=20", "optimizer.decay_steps=300",
         "save_every=300", "log_every=50", f"checkpoint_dir={run}"]
    )  # fmt: skip
    assert rc == 0
    losses = [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert np.mean(losses[-2:]) < 0.3 * losses[0], losses

    # The policy at frame 0 of its training episode, observed through the evaluator's twin.
    episode = Dataset(data).episode(0)
    policy = policies.load_policy(run)
    assert policy.metadata["privileged_state"]
    loop = TwinClosedLoop("move_pen", num_envs=1, image_size=28, pano_height=16,
                          privileged=True, pano_source="direct")  # fmt: skip
    env = loop.envs[0]
    env.reset(jax.random.wrap_key_data(reset_key_data(episode)), episode.spatial_setting)
    chunk = evaluate.policy_fn_for(policy)(loop.observe())[0]  # [H, 17]
    expert = episode.action[: chunk.shape[0]]
    base = embodiment.ACTION.base
    err = np.abs(chunk[:8, base] - expert[:8, base]).mean()
    still = np.abs(expert[:8, base]).mean()  # the error of predicting a base at rest
    assert err < 0.75 * still, (chunk[:8, base], expert[:8, base])
    # The expert first spins to face the table; the policy turns the same way.
    omega = embodiment.ACTION.index("base_omega")
    assert np.sign(chunk[:8, omega].mean()) == np.sign(expert[:8, omega].mean())
