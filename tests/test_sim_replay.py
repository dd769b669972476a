"""The evaluation path reproduces the expert: recorded actions replayed through the policy-side
transforms and chunk execution, from the recorded reset keys, succeed as the expert did."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from data_pipeline import Dataset
from data_pipeline.manifest import jpeg_chroma, read_manifest
from data_pipeline.records import roundtrip_image
from data_pipeline.replay import EXECUTED_ACTION_EXTRA, ReplayPolicy, reset_key_data
from data_pipeline.stats import compute_norm_stats
from experiments import collect
from panovla_jax import embodiment
from sim.env import MujocoEnv
from sim.twin_rollout import TwinClosedLoop


@pytest.fixture(scope="module")
def move_pen_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay") / "data"
    rc = collect.main(
        ["--task", "move_pen", "--episodes", "3", "--out", str(root), "--image-size", "8",
         "--pano-height", "8"]
    )  # fmt: skip
    assert rc == 0
    return root


@pytest.fixture(scope="module")
def move_pen_episodes(move_pen_root):
    ds = Dataset(move_pen_root)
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


@pytest.mark.parametrize(
    "option", [["--action-noise", "0.02,0.05,0.3"], ["--detour", "0.05"]], ids=["dart", "detour"]
)
def test_perturbed_episodes_record_the_expert_and_replay_what_was_executed(tmp_path, option):
    """Collection with action noise or a detour: the env executed the perturbed commands
    (kept in an extra), the recorded actions are the expert's own, stepping the env with the
    executed ones reproduces the recorded states, and they succeed through the evaluator's
    action path."""
    root = tmp_path / "perturbed"
    rc = collect.main(
        ["--task", "move_pen", "--episodes", "1", "--out", str(root), "--image-size", "8",
         "--pano-height", "8", *option]
    )  # fmt: skip
    assert rc == 0
    ds = Dataset(root)
    ep = ds.episode(0)
    executed = ep.extras[EXECUTED_ACTION_EXTRA]
    assert executed.shape == ep.action.shape
    arm, base = embodiment.ACTION.arm, embodiment.ACTION.base
    gap = np.abs(executed[:, arm] - ep.action[:, arm])
    if option[0] == "--action-noise":
        assert 0.005 < gap.mean() < 0.05  # perturbed by about the requested 0.02 rad
    else:  # a detour leaves the arms alone and changes where the base goes
        assert gap.max() == 0.0
        assert np.abs(executed[:, base] - ep.action[:, base]).max() > 0.05
    np.testing.assert_array_equal(executed[:, embodiment.ACTION.gripper],
                                  ep.action[:, embodiment.ACTION.gripper])  # fmt: skip
    norm_stats = compute_norm_stats(ds, action_horizon=16, progress=False)
    loop = TwinClosedLoop("move_pen", num_envs=1, image_size=8, pano_height=8)
    policy = ReplayPolicy([ep], norm_stats, horizon=16, steps_per_chunk=8)
    res = loop.run_from(
        policy, [jax.random.wrap_key_data(reset_key_data(ep))], [ep.spatial_setting]
    )
    assert res.success.all()
    env = MujocoEnv("move_pen")
    env.reset(jax.random.wrap_key_data(reset_key_data(ep)), ep.spatial_setting)
    for t in range(len(executed) - 1):
        np.testing.assert_allclose(env.obs()["state"], ep.state[t], atol=1e-5)
        env.step(executed[t])


def test_collect_names_a_malformed_action_noise(tmp_path, capsys):
    rc = collect.main(
        ["--task", "move_pen", "--episodes", "1", "--out", str(tmp_path / "d"),
         "--action-noise", "0.02,fast"]
    )  # fmt: skip
    assert rc == 2
    assert "--action-noise" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
    with pytest.raises(SystemExit):
        collect.main(["--task", "move_pen", "--episodes", "1", "--out", str(tmp_path / "d"),
                      "--detour", "0.5"])  # fmt: skip
    assert "--detour must be in [0, 0.1]" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_the_closed_loops_views_reach_a_policy_as_its_training_frames_did(
    move_pen_root, move_pen_episodes
):
    # Rendered afresh from a recorded reset key, a view differs from the recorded frame by the
    # recording codec's artifacts alone: stored and read back as the dataset stores frames
    # (what serving does, experiments.policies), it is that frame exactly.
    episodes, _ = move_pen_episodes
    manifest = read_manifest(move_pen_root)
    codec = manifest["image_format"], manifest["jpeg_quality"], jpeg_chroma(manifest)
    # collect's and evaluate's ERP: stitched from the dual fisheye, as on the robot
    loop = TwinClosedLoop(
        "move_pen", num_envs=1, image_size=8, pano_height=8, pano_source="fisheye"
    )
    for e in episodes:
        loop.envs[0].reset(jax.random.wrap_key_data(reset_key_data(e)), e.spatial_setting)
        obs = loop.observe()
        pairs = [(obs["images"][c][0], e.images[c][0]) for c in embodiment.LOCAL_CAMERAS]
        pairs.append((obs["pano"][0], e.pano[0]))
        for rendered, recorded in pairs:
            assert rendered.shape == recorded.shape
            np.testing.assert_array_equal(roundtrip_image(rendered, *codec), recorded)
        assert any(not np.array_equal(r, rec) for r, rec in pairs)  # the artifacts are there
