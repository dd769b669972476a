"""`experiments.offline_eval`: chunk errors against recorded actions, and the turn agreement."""

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import serving_support as support  # noqa: E402

from data_pipeline import DatasetWriter  # noqa: E402
from data_pipeline.synthetic import synthetic_episode  # noqa: E402
from experiments import offline_eval  # noqa: E402
from panovla_jax import embodiment  # noqa: E402

OMEGA = embodiment.ACTION.index("base_omega")


def _chunk(rng, h, omega):
    a = rng.uniform(-1, 1, (h, embodiment.ACTION_DIM)).astype(np.float32)
    a[:, embodiment.ACTION.gripper] = rng.integers(0, 2, (h, 2))
    a[:, OMEGA] = omega
    return a


def test_a_perfect_chunk_has_no_error_and_the_horizon_is_cut_at_the_episode_end():
    rng = np.random.default_rng(0)
    truth = _chunk(rng, 5, 1.0)
    pred = np.concatenate([truth, _chunk(rng, 3, -9.0)])  # the 3 steps past the end are ignored
    row = offline_eval.compare(pred, truth)
    assert row["arm_se"] == 0 and row["base_se"] == 0 and row["grip_ok"] == row["grip_n"] == 10
    assert row["arm_n"] == 5 * 12 and row["omega_pred"] == row["omega_true"] == 1.0
    worse = pred.copy()
    worse[:5, embodiment.ACTION.arm] += 0.1
    assert offline_eval.compare(worse, truth)["arm_se"] == pytest.approx(5 * 12 * 0.01, rel=1e-4)


def test_turn_agreement_counts_only_search_frames_with_a_clear_turn():
    rng = np.random.default_rng(1)
    rows = []
    for omega_true, omega_pred, searching, frame in [
        (1.0, 0.3, True, 0),  # agrees, at the first frame
        (-1.0, 0.5, True, 4),  # disagrees
        (0.05, -1.0, True, 0),  # below the threshold: not counted
        (1.0, -1.0, False, 8),  # after the first stage: not counted
    ]:
        truth = _chunk(rng, 4, omega_true)
        row = offline_eval.compare(_chunk(rng, 4, omega_pred), truth)
        row["searching"], row["frame"] = searching, frame
        rows.append(row)
    s = offline_eval.summarise(rows, threshold=0.2)
    assert s["queries"] == 4 and s["turn_queries"] == 2 and s["turn_agreement"] == 0.5
    assert s["first_turn_queries"] == 1 and s["first_turn_agreement"] == 1.0


def test_offline_eval_on_held_out_episodes_writes_per_setting_tables(tmp_path, capsys):
    rng = np.random.default_rng(2)
    data = tmp_path / "heldout"
    lengths = (11, 7)
    with DatasetWriter(data) as w:
        for n in lengths:
            w.add_episode(synthetic_episode(rng, num_frames=n, image_size=(36, 28), pano_height=20))
    cfg = support.train_config(tokenizer=support.make_tokenizer(tmp_path))
    run = support.write_checkpoint(
        tmp_path / "run", cfg, support.random_params(cfg.model), support.norm_stats()
    )
    out = tmp_path / "offline"
    argv = ["--checkpoint", str(run), "--data", str(data), "--stride", "3", "--out", str(out)]
    assert offline_eval.main([*argv, "--no-progress"]) == 0
    (r,) = json.loads((out / "offline.json").read_text())
    assert r["method"] == "panovla"
    assert r["overall"]["queries"] == sum(-(-n // 3) for n in lengths)
    assert sum(s["queries"] for s in r["settings"].values()) == r["overall"]["queries"]
    o = r["overall"]
    assert o["arm_rmse"] > 0 and 0 <= o["gripper_acc"] <= 1 and o["base_rmse"] > 0
    table = (out / "offline.md").read_text()
    assert "| panovla | all |" in table and table == capsys.readouterr().out.split("wrote")[0]
    assert offline_eval.main(["--checkpoint", str(run), "--data", str(tmp_path / "nope")]) == 2
    assert "nope" in capsys.readouterr().err


# With the slow tests (2026-12-24: make test took 652-666 s on the VM, over its 10-minute bound).
@pytest.mark.slow
def test_the_panorama_swap_moves_only_a_policy_that_reads_the_panorama(tmp_path):
    import dataclasses

    import jax

    from experiments import policies

    rng = np.random.default_rng(3)
    data = tmp_path / "sides"
    with DatasetWriter(data) as w:
        for setting in ("left", "right", "left", "right", "front"):
            ep = synthetic_episode(rng, num_frames=4, image_size=(36, 28), pano_height=20)
            ep.spatial_setting = setting
            ep.pano = np.full_like(ep.pano, 230 if setting == "left" else 20)  # unmistakable
            w.add_episode(ep)
    ds = offline_eval.Dataset(data)
    tok = support.make_tokenizer(tmp_path)
    results = {}
    for method in ("panovla", "pi05"):
        cfg = support.train_config(dataclasses.replace(support.MODEL, method=method), tok)
        # weights 4x the helper's 0.05, so that the random panorama path moves the actions
        params = jax.tree.map(lambda x: 4 * x, support.random_params(cfg.model))
        run = support.write_checkpoint(tmp_path / method, cfg, params, support.norm_stats())
        results[method] = offline_eval.panorama_swap(policies.load_policy(run), ds)
    assert results["panovla"]["pairs"] == results["pi05"]["pairs"] == 2
    assert results["panovla"]["omega_change"] > 1e-4
    assert results["pi05"]["omega_change"] == 0.0 and results["pi05"]["flip_rate"] == 0.0
    assert results["pi05"]["expert_omega"] > 0


def test_a_privileged_run_is_queried_with_the_recorded_positions_or_refused(tmp_path, capsys):
    import dataclasses

    import jax

    from data_pipeline.transforms import PRIVILEGED_EXTRA

    rng = np.random.default_rng(4)
    eps = [synthetic_episode(rng, num_frames=6, image_size=(36, 28), pano_height=20)
           for _ in range(2)]  # fmt: skip
    roots = {}
    for name, scale in (("recorded", 1.0), ("zeroed", 0.0), ("without", None)):
        roots[name] = tmp_path / name
        with DatasetWriter(roots[name]) as w:
            for i, ep in enumerate(eps):
                if scale is not None:
                    pos = np.random.default_rng(i).uniform(-1, 1, (6, 6)).astype(np.float32)
                    ep = dataclasses.replace(ep, extras={PRIVILEGED_EXTRA: scale * pos})
                w.add_episode(ep)
    cfg = support.train_config(
        dataclasses.replace(support.MODEL, state_token=True), support.make_tokenizer(tmp_path)
    )
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, privileged_state=True))
    # weights 4x the helper's 0.05, so that the state token moves the actions visibly
    params = jax.tree.map(lambda x: 4 * x, support.random_params(cfg.model))
    run = support.write_checkpoint(tmp_path / "run", cfg, params, support.norm_stats())
    rmse = {}
    for name in ("recorded", "zeroed"):
        r = offline_eval.evaluate_checkpoint(
            str(run), offline_eval.Dataset(roots[name]), stride=2, threshold=0.2, batch=8,
            progress=False,
        )  # fmt: skip
        rmse[name] = r["overall"]["arm_rmse"]
    # The positions reach the model: with them zeroed (what a blind query would feed) the
    # chunks change.
    assert abs(rmse["recorded"] - rmse["zeroed"]) > 1e-6
    argv = ["--checkpoint", str(run), "--data", str(roots["without"]), "--no-progress"]
    assert offline_eval.main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and PRIVILEGED_EXTRA in err and "without" in err


def _braking_episode(rng, front_value: int, setting: str = "front"):
    """A synthetic episode whose base accelerates to 0.6 m/s and brakes before its first stage
    at frame 9; its front view one flat value (so two episodes' views are told apart)."""
    ep = synthetic_episode(rng, num_frames=12, image_size=(36, 28), pano_height=20)
    speed = np.array([0.0, 0.3, 0.6, 0.6, 0.5, 0.25, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0], np.float32)
    ep.action[:, embodiment.ACTION.base] = 0.0
    ep.action[:, embodiment.ACTION.index("base_vx")] = speed
    ep.stages, ep.stage_frames = ("approach",), (9,)
    ep.spatial_setting = setting
    ep.images["front"] = np.full_like(ep.images["front"], front_value)
    return ep


def test_the_braking_frame_is_the_first_slow_frame_after_the_peak():
    actions = _braking_episode(np.random.default_rng(5), 100).action
    episode = {"start": 0, "stage_frames": [9]}
    assert offline_eval.braking_frame(actions, episode) == 5  # 0.25 m/s, after the 0.6 peak
    assert offline_eval.braking_frame(actions, {"start": 0, "stage_frames": [-1]}) is None
    assert offline_eval.braking_frame(0.1 * actions, episode) is None  # never fast: no braking


def test_the_view_swap_moves_a_policy_only_when_the_front_views_differ(tmp_path):
    import jax

    from experiments import policies

    tok = support.make_tokenizer(tmp_path)
    cfg = support.train_config(tokenizer=tok)
    params = jax.tree.map(lambda x: 4 * x, support.random_params(cfg.model))
    policy = policies.load_policy(
        support.write_checkpoint(tmp_path / "run", cfg, params, support.norm_stats())
    )
    changes = {}
    for name, values in (("distinct", (20, 230)), ("alike", (120, 120))):
        rng = np.random.default_rng(6)
        with DatasetWriter(tmp_path / name) as w:
            for v in values:
                w.add_episode(_braking_episode(rng, v))
        result = offline_eval.view_swap(policy, offline_eval.Dataset(tmp_path / name))
        assert result["pairs"] == 1 and result["expert_difference"] == 0.0  # the same speeds
        changes[name] = result["velocity_change"]
    assert changes["distinct"] > 1e-5 and changes["alike"] == 0.0


def test_agreement_is_one_for_the_truth_and_minus_one_for_its_mirror():
    truth = np.array([0.1, -0.2, 0.3, 0.0])
    same = offline_eval.agreement(truth, truth)
    assert same["corr"] == pytest.approx(1.0) and same["rmse"] == 0.0
    assert offline_eval.agreement(-truth, truth)["corr"] == pytest.approx(-1.0)
    flat = offline_eval.agreement(np.zeros(4), truth)
    assert np.isnan(flat["corr"]) and flat["rmse"] == pytest.approx(np.sqrt(np.mean(truth**2)))
    assert flat["truth_std"] == pytest.approx(truth.std())


def test_near_table_counts_the_near_frames_and_reads_the_auxiliary_head(tmp_path):
    import dataclasses

    from data_pipeline.transforms import PRIVILEGED_EXTRA

    rng = np.random.default_rng(7)
    # The pen (first body) 0.5 m ahead for the first 6 frames, then 2 m away; 10 frames.
    pos = np.zeros((10, 6), np.float32)
    pos[:, 0] = np.where(np.arange(10) < 6, 0.5, 2.0)
    pos[:, 1] = np.linspace(-0.1, 0.1, 10)
    data, bare = tmp_path / "near", tmp_path / "bare"
    with DatasetWriter(data) as w, DatasetWriter(bare) as wb:
        for _ in range(2):
            ep = synthetic_episode(rng, num_frames=10, image_size=(36, 28), pano_height=20)
            wb.add_episode(ep)
            w.add_episode(dataclasses.replace(ep, extras={PRIVILEGED_EXTRA: pos}))
    tok = support.make_tokenizer(tmp_path)
    runs = {}
    for name, model in (
        ("plain", support.MODEL),
        ("aux", dataclasses.replace(support.MODEL, pano_aux_source="actions", pano_aux_dim=6)),
    ):
        cfg = support.train_config(model, tok)
        runs[name] = support.write_checkpoint(
            tmp_path / name, cfg, support.random_params(cfg.model), support.norm_stats()
        )
    ds = offline_eval.Dataset(data)
    policy = offline_eval.policies.load_policy(runs["aux"])
    near = offline_eval.near_table(policy, ds)  # one batch: the same noise as below
    assert near["frames"] == 2 * 2  # frames 0 and 4 of each episode: 8 is 2 m away
    assert set(near["vx"]) == {"corr", "rmse", "truth_std"}
    # the head's reading, as the policy gives it, against the recorded positions
    obs = [
        offline_eval.observation(ds.frame(e["start"] + t), e["instruction"])
        for e in ds.episodes
        for t in (0, 4)
    ]
    guess = policy.auxiliary_positions(obs)[:, :2]
    truth = np.stack([pos[0, :2], pos[4, :2]] * 2)
    want = np.median(np.linalg.norm(guess - truth, axis=1)) * 100
    assert near["aux"]["median_cm"] == pytest.approx(want, rel=1e-5)
    plain = offline_eval.policies.load_policy(runs["plain"])
    assert offline_eval.near_table(plain, ds)["aux"] is None
    with pytest.raises(ValueError, match="no auxiliary head"):
        plain.auxiliary_positions(obs)
    assert offline_eval.near_table(policy, offline_eval.Dataset(bare)) is None


def test_rows_name_the_run_when_two_runs_share_a_method():
    assert offline_eval.row_labels([{"method": "pi05", "checkpoint": "runs/a"}]) == ["pi05"]
    two = [{"method": "pi05", "checkpoint": "runs/a"}, {"method": "pi05", "checkpoint": "x/b/"}]
    assert offline_eval.row_labels(two) == ["a (pi05)", "b (pi05)"]
