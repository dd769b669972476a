"""`experiments.evaluate` on a tiny checkpoint: well-formed table, JSON, plot and video."""

import json
import os
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import expert_episodes  # noqa: E402
import serving_support as support  # noqa: E402

from data_pipeline import stats  # noqa: E402
from experiments import evaluate  # noqa: E402


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    tok = support.make_tokenizer(root)
    cfg = support.train_config(tokenizer=tok)
    run = support.write_checkpoint(
        root / "run", cfg, support.random_params(cfg.model), support.norm_stats()
    )
    return run


@pytest.mark.timeout(400)
def test_evaluate_two_trials_writes_table_json_plot_and_video(tiny_run, tmp_path, capsys):
    out = tmp_path / "eval"
    flags = "--task move_pen --setting left --trials 2 --envs 2 --max-steps 12"
    flags += " --steps-per-chunk 6 --video-envs 2 --backend twin"
    rc = evaluate.main(["--checkpoint", str(tiny_run), "--out", str(out), *flags.split()])
    assert rc == 0
    results = json.loads((out / "results.json").read_text())
    assert len(results) == 1
    r = results[0]
    o = r["overall"]
    assert o["num_trials"] == 2 and 0.0 <= o["scr"] <= 1.0 and 0.0 <= o["sr"] <= 1.0
    assert o["sr_ci"][0] <= o["sr"] <= o["sr_ci"][1]
    assert o["stage_names"] == list(evaluate.get_task("move_pen").stages)
    assert len(o["stage_rate"]) == len(o["stage_names"]) == len(o["cumulative"])
    # The episode is 12 control steps: two chunks of 6.
    assert r["timing"]["env_steps"] == 2 * 12
    assert set(r["settings"]) == {"left"}
    assert r["protocol"] == "custom"
    for name in ("stages_move_pen.png", "rollouts_move_pen.mp4", "results.md"):
        assert (out / name).stat().st_size > 0, name
    table = capsys.readouterr().out
    assert "| panovla |" in table and "SCR" in table


def test_evaluate_rejects_unknown_setting_and_missing_checkpoint(tiny_run, tmp_path, capsys):
    assert evaluate.main(["--checkpoint", str(tmp_path / "nope"), "--task", "move_pen"]) == 2
    assert "no checkpoint directory" in capsys.readouterr().err
    argv = ["--checkpoint", str(tiny_run), "--out", str(tmp_path / "o")]
    assert evaluate.main([*argv, *"--task move_pen --setting behind".split()]) == 2
    err = capsys.readouterr().err
    assert "behind" in err and "front" in err
    assert not Path(tmp_path / "o" / "results.json").exists()


@pytest.mark.slow  # the batched MJX path of the evaluator; its compile takes a minute here
@pytest.mark.timeout(400)
def test_evaluate_a_config_with_fresh_weights_reports_the_time_split(tmp_path):
    out = tmp_path / "eval"
    # Two batches of two envs: the second, compiled by the first, is timed apart as well.
    flags = "--task move_pen --setting left --trials 4 --envs 2 --max-steps 12"
    flags += " --steps-per-chunk 6 --video-envs 0 --backend mjx"
    assert evaluate.main(["--config", "debug", "--out", str(out), *flags.split()]) == 0
    (r,) = json.loads((out / "results.json").read_text())
    assert r["checkpoint"] == "random:debug" and r["method"] == "panovla"
    t = r["timing"]
    assert t["env_steps"] == 4 * 12 and t["policy_s"] > 0 and t["sim_s"] > 0
    busy = t["policy_s"] + t["sim_s"] + t["render_s"]
    assert t["env_steps_per_s"] == pytest.approx(4 * 12 / busy)
    w = t["warm"]
    assert w["env_steps"] == 2 * 12 and 0 < w["policy_s"] < t["policy_s"]
    assert w["env_steps_per_s"] == pytest.approx(
        2 * 12 / (w["policy_s"] + w["sim_s"] + w["render_s"])
    )


def test_evaluate_config_errors_are_messages(tmp_path, capsys):
    argv = ["--task", "move_pen", "--out", str(tmp_path / "o")]
    assert evaluate.main(["--config", "debug", "model.nope=1", *argv]) == 2
    assert "nope" in capsys.readouterr().err
    assert evaluate.main(["--config", "no_such_config", *argv]) == 2
    assert "no_such_config" in capsys.readouterr().err


# With the slow tests (2026-12-24: make test took 652-666 s on the VM, over its 10-minute bound).
@pytest.mark.slow
def test_the_paper_protocol_in_the_twin_spreads_15_trials_over_the_settings(tiny_run, tmp_path):
    out = tmp_path / "eval"
    flags = "--task move_pen --envs 5 --max-steps 8 --steps-per-chunk 4 --video-envs 1"
    rc = evaluate.main(["--checkpoint", str(tiny_run), "--out", str(out), "--backend", "twin",
                        *flags.split()])  # fmt: skip
    assert rc == 0
    (r,) = json.loads((out / "results.json").read_text())
    assert r["protocol"] == "paper" and r["overall"]["num_trials"] == 15
    assert {s: v["num_trials"] for s, v in r["settings"].items()} == {
        "front": 5, "left": 5, "right": 5,
    }  # fmt: skip
    assert r["timing"]["env_steps"] == 15 * 8
    assert "| paper | 15 |" in (out / "results.md").read_text()
    assert (out / "rollouts_move_pen.mp4").stat().st_size > 0


@pytest.fixture(scope="module")
def expert_data(tmp_path_factory):
    data = expert_episodes.collect_move_pen(tmp_path_factory, "expert", image_size=8)
    assert stats.main([str(data)]) == 0
    return data


def test_replayed_expert_actions_succeed_through_the_cli(expert_data, tmp_path):
    out = tmp_path / "eval"
    rc = evaluate.main(["--replay", str(expert_data), "--task", "move_pen", "--out", str(out)])
    assert rc == 0
    (r,) = json.loads((out / "results.json").read_text())
    assert r["method"] == "expert replay" and r["protocol"] == "replay"
    assert r["overall"]["num_trials"] == 3 and r["overall"]["sr"] == 1.0


def test_trials_start_from_a_datasets_recorded_layouts(expert_data, tiny_run, tmp_path, capsys):
    from data_pipeline import Dataset
    from data_pipeline.replay import reset_key_data

    ds = Dataset(expert_data)
    setting = ds.episodes[0]["spatial_setting"]
    (key,) = evaluate.dataset_layouts(str(expert_data), "move_pen", [setting], 1)[setting]
    recorded = reset_key_data(ds.episode(0), "episode 0")
    np.testing.assert_array_equal(jax.random.key_data(key), recorded)
    # The twin resets to the recorded episode's first state from that key.
    loop = evaluate.closed_loop("move_pen", 1, setting, None, 8, 8, "twin")
    loop.envs[0].reset(key, setting)
    np.testing.assert_allclose(loop.observe()["state"][0], ds.episode(0).state[0], atol=1e-5)

    argv = ["--checkpoint", str(tiny_run), "--task", "move_pen", "--setting", setting,
            "--backend", "twin", "--max-steps", "4", "--steps-per-chunk", "4",
            "--video-envs", "0", "--layouts-from", str(expert_data)]  # fmt: skip
    assert evaluate.main([*argv, "--trials", "1", "--out", str(tmp_path / "a")]) == 0
    (r,) = json.loads((tmp_path / "a" / "results.json").read_text())
    assert r["layouts_from"] == str(expert_data) and r["overall"]["num_trials"] == 1
    # More trials than the dataset has layouts of that setting: one line saying so.
    assert evaluate.main([*argv, "--trials", "5", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    have = sum(e["spatial_setting"] == setting for e in ds.episodes)
    assert "layouts wanted per setting" in err and f"{setting}: {have}" in err


def test_the_twin_executes_the_temporal_ensemble_of_overlapping_chunks(monkeypatch):
    from panovla_jax import embodiment
    from sim.twin_rollout import TwinClosedLoop

    loop = TwinClosedLoop("move_pen", num_envs=1, max_steps=6, image_size=8, pano_height=8)
    executed = []
    env = loop.envs[0]
    step = env.step
    monkeypatch.setattr(env, "step", lambda a: (executed.append(np.array(a)), step(a))[1])
    queries = []

    def policy_fn(obs):  # query q commands v_x = 0.1 q for all 4 steps of its chunk
        chunk = np.zeros((1, 4, embodiment.ACTION_DIM), np.float32)
        chunk[..., embodiment.ACTION.arm] = obs["state"][0, embodiment.STATE.arm]
        chunk[..., embodiment.ACTION.base.start] = 0.1 * len(queries)
        queries.append(len(queries))
        return chunk

    loop.run(policy_fn, jax.random.key(0), steps_per_chunk=2, ensemble=0.0)
    vx = [a[embodiment.ACTION.base.start] for a in executed]
    # Queries at steps 0, 2, 4; from step 2 on two chunks are live: the mean of their commands.
    assert len(queries) == 3
    assert np.allclose(vx, [0.0, 0.0, 0.05, 0.05, 0.15, 0.15], atol=1e-6)
    executed.clear(), queries.clear()
    loop.run(policy_fn, jax.random.key(0), steps_per_chunk=2)  # no ensemble: chunks in order
    vx = [a[embodiment.ACTION.base.start] for a in executed]
    assert np.allclose(vx, [0.0, 0.0, 0.1, 0.1, 0.2, 0.2], atol=1e-6)


def test_ensembling_is_refused_where_it_is_not_implemented(tiny_run, tmp_path, capsys):
    argv = ["--checkpoint", str(tiny_run), "--task", "move_pen", "--out", str(tmp_path / "o")]
    assert evaluate.main([*argv, "--backend", "mjx", "--ensemble", "0.01"]) == 2
    assert "--ensemble" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main([*argv, "--ensemble", "nan"])


class _Estimator:
    """A stand-in for a run with a views head: the same positions for every observation."""

    metadata = {"checkpoint": "estimator"}

    def __init__(self, positions):
        self.positions, self.calls = np.asarray(positions, np.float32), 0

    def auxiliary_positions(self, raws):
        self.calls += 1
        assert {"images", "pano", "state", "prompt"} <= set(raws[0])
        return np.tile(self.positions, (len(raws), 1))


def _privileged_obs(n):
    rng = np.random.default_rng(0)
    return {
        "images": {"front": np.zeros((n, 4, 4, 3), np.uint8)},
        "pano": np.zeros((n, 4, 8, 3), np.uint8),
        "state": np.zeros((n, 17), np.float32),
        "prompt": ["move the pen"] * n,
        "privileged": rng.uniform(-1, 1, (n, 6)).astype(np.float32),
    }


def test_a_position_source_replaces_what_a_privileged_policy_reads():
    from sim.closed_loops import PositionSource

    seen = []

    def policy_fn(obs):
        seen.append(obs["privileged"])
        return np.zeros((len(obs["state"]), 4, 17))

    obs = _privileged_obs(3)
    est = _Estimator([0.5, 0.1, 0.37, 0.9, -0.2, 0.36])
    source = PositionSource(est)
    source.wrap(policy_fn)(obs)
    np.testing.assert_array_equal(seen[-1], np.tile(est.positions, (3, 1)))
    np.testing.assert_allclose(
        source.errors_m[-1], np.linalg.norm(obs["privileged"][:, :2] - [0.5, 0.1], axis=1)
    )
    assert source.summary()["estimator"] == "estimator" and source.summary()["queries"] == 3
    # Noise moves x and y by about its std and leaves the heights alone.
    noisy = PositionSource(noise_m=0.05, seed=1)
    big = _privileged_obs(4000)
    noisy.wrap(policy_fn)(big)
    delta = seen[-1] - big["privileged"]
    np.testing.assert_array_equal(delta[:, 2::3], 0.0)
    assert 0.045 < delta[:, [0, 1, 3, 4]].std() < 0.055
    assert 5.0 < noisy.summary()["error_cm_median"] < 7.0  # Rayleigh: 1.18 σ
    with pytest.raises(ValueError, match="privileged=True"):
        noisy.wrap(policy_fn)({k: v for k, v in obs.items() if k != "privileged"})
    with pytest.raises(ValueError, match="finite and >= 0"):
        PositionSource(noise_m=-0.1)


def test_position_options_are_refused_where_they_mean_nothing(tiny_run, tmp_path, capsys):
    argv = ["--checkpoint", str(tiny_run), "--task", "move_pen", "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit):
        evaluate.main([*argv, "--position-noise", "-1"])
    assert "--position-noise must be finite" in capsys.readouterr().err
    assert evaluate.main([*argv, "--positions-from", str(tmp_path / "nope")]) == 2
    assert "no checkpoint directory" in capsys.readouterr().err
    # tiny_run was trained without the positions: there is nothing to replace
    flags = "--setting left --trials 1 --envs 1 --max-steps 4 --backend twin --video-envs 0"
    assert evaluate.main([*argv, "--position-noise", "0.05", *flags.split()]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trained without them" in err[0]


@pytest.mark.slow  # two closed loops of a privileged run
@pytest.mark.timeout(400)
def test_a_privileged_run_is_evaluated_on_noisy_or_estimated_positions(tmp_path):
    import dataclasses

    tok = support.make_tokenizer(tmp_path)
    base = support.train_config(dataclasses.replace(support.MODEL, state_token=True), tokenizer=tok)
    priv = dataclasses.replace(base, data=dataclasses.replace(base.data, privileged_state=True))
    priv_run = support.write_checkpoint(
        tmp_path / "priv", priv, support.random_params(priv.model), support.norm_stats()
    )
    views = dataclasses.replace(
        support.MODEL, method="pi05", state_token=True, pano_aux_dim=6, pano_aux_weight=1.0,
        pano_aux_source="views", aux_state_scale=0.1,
    )  # fmt: skip
    est_run = support.write_checkpoint(
        tmp_path / "est", support.train_config(views, tokenizer=tok),
        support.random_params(views), support.norm_stats(),
    )  # fmt: skip
    flags = "--task move_pen --setting left --trials 2 --envs 2 --max-steps 8"
    flags += " --steps-per-chunk 4 --backend twin --video-envs 0"
    for extra in (["--position-noise", "0.05"], ["--positions-from", str(est_run)]):
        out = tmp_path / extra[0].strip("-")
        argv = ["--checkpoint", str(priv_run), "--out", str(out), *flags.split(), *extra]
        assert evaluate.main(argv) == 0
        (r,) = json.loads((out / "results.json").read_text())
        assert r["positions"]["queries"] == 2 * 2  # two envs, two queries each
        error = r["positions"]["error_cm_median"]
        assert np.isfinite(error) and error > 0
