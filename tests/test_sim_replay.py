"""The evaluation path reproduces the expert: recorded actions replayed through the policy-side
transforms and chunk execution, from the recorded reset keys, succeed as the expert did."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from data_pipeline import Dataset
from data_pipeline.replay import ReplayPolicy, reset_key_data
from data_pipeline.stats import compute_norm_stats
from experiments import collect
from sim.twin_rollout import TwinClosedLoop


@pytest.fixture(scope="module")
def move_pen_episodes(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay") / "data"
    rc = collect.main(
        ["--task", "move_pen", "--episodes", "3", "--out", str(root), "--image-size", "8",
         "--pano-height", "8"]
    )  # fmt: skip
    assert rc == 0
    ds = Dataset(root)
    return [ds.episode(i) for i in range(ds.num_episodes)], compute_norm_stats(
        ds, action_horizon=16, progress=False
    )


@pytest.mark.parametrize("steps_per_chunk", [5, 16])
def test_recorded_actions_succeed_through_the_evaluator(move_pen_episodes, steps_per_chunk):
    episodes, norm_stats = move_pen_episodes
    loop = TwinClosedLoop("move_pen", num_envs=len(episodes), image_size=8, pano_height=8)
    policy = ReplayPolicy(
        episodes, norm_stats, horizon=16, steps_per_chunk=steps_per_chunk, model_action_dim=32
    )
    keys = [jax.random.wrap_key_data(reset_key_data(e)) for e in episodes]
    res = loop.run_from(
        policy, keys, [e.spatial_setting for e in episodes], steps_per_chunk=steps_per_chunk
    )
    assert res.success.all(), res.stages
    # The stages complete at the frames the expert's episode recorded.
    recorded = np.array([e.stage_frames for e in episodes])
    np.testing.assert_array_equal(res.stage_steps, recorded)
    assert sorted(res.settings) == sorted(e.spatial_setting for e in episodes)


def test_replay_names_a_missing_reset_key(move_pen_episodes):
    episodes, _ = move_pen_episodes
    ep = episodes[0]
    stripped = type(ep)(**{**ep.__dict__, "extras": {}})
    with pytest.raises(ValueError, match="sim_reset_key"):
        reset_key_data(stripped, "episode 0")
