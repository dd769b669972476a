"""Scripted experts solve every spatial setting of every task in plain MuJoCo, stages turn true
in order, and the jax.numpy predicates replay the same stage sequence."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim.env import MujocoEnv
from sim.experts import ArmIK, make_expert, run_episode
from sim.tasks import TASKS, get_task

# Episodes per (task, setting): randomised layouts from fresh keys. 90% of 8 allows no failure
# either, but keeps every setting covered within the suite's time budget.
N_PER_SETTING = 8
CASES = [(name, s) for name in TASKS for s in get_task(name).settings]


@functools.cache
def _ik():
    return ArmIK()


@functools.cache
def _env_and_expert(task: str):
    env = MujocoEnv(task)
    return env, make_expert(env, _ik())


@pytest.mark.parametrize("task,setting", CASES)
def test_expert_succeeds_and_stages_complete_in_order(task, setting):
    env, expert = _env_and_expert(task)
    base = jax.random.key(1000 + CASES.index((task, setting)))
    successes = 0
    for i in range(N_PER_SETTING):
        out = run_episode(env, expert, jax.random.fold_in(base, i), setting=setting)
        assert out["setting"] == setting
        frames = out["stage_frames"]
        done = frames >= 0
        # Latched, in-order stages: the completed ones form a prefix, at non-decreasing frames.
        assert np.all(done[:-1] >= done[1:]), frames
        assert np.all(np.diff(frames[done]) >= 0), frames
        if out["success"]:
            successes += 1
            assert np.all(done) and frames[-1] == out["steps"]
    assert successes >= 0.9 * N_PER_SETTING, f"{task}/{setting}: {successes}/{N_PER_SETTING}"


@pytest.mark.parametrize("task", list(TASKS))
def test_jnp_predicates_replay_the_episode(task):
    """The same predicate code, run as jitted jax.numpy over the recorded views, gives the stage
    flags the numpy MujocoEnv computed at every frame."""
    env, expert = _env_and_expert(task)
    t = env.task

    def hook(e):
        # Copies: the view's arrays are views into MjData, which the next step overwrites.
        return {"view": jax.tree.map(np.array, e.view()), "stages": e.stages.copy()}

    out = run_episode(env, expert, jax.random.key(5), record=True, frame_hook=hook)
    assert out["success"]
    views = jax.tree.map(
        lambda *x: jnp.asarray(np.stack(x), jnp.float32), *[f["view"] for f in out["frames"]]
    )
    layout = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), env.layout)

    @jax.jit
    def replay(views):
        def body(carry, view):
            stages, memory = carry
            memory = t.update_memory(memory, view, layout, jnp)
            stages = t.stage_flags(stages, view, memory, layout, jnp)
            return (stages, memory), stages

        init = (jnp.zeros(len(t.stages), bool), t.init_memory(layout, jnp))
        return jax.lax.scan(body, init, views)[1]

    flags = np.asarray(replay(views))  # [frames, stages]
    expected = np.stack([f["stages"] for f in out["frames"]])
    np.testing.assert_array_equal(flags, expected)
    assert flags[-1].all() and not flags[0].any()


def test_collect_writes_annotated_episodes(tmp_path, capsys):
    from data_pipeline.manifest import MANIFEST_NAME
    from data_pipeline.reader import Dataset
    from experiments import collect
    from panovla_jax import embodiment
    from sim import scene

    args = ["--task", "move_pen", "--setting", "left", "--image-size", "16", "--pano-height", "8"]
    out = tmp_path / "demos"
    assert collect.main(args + ["--episodes", "1", "--out", str(out)]) == 0
    assert "left: 1/1 succeeded" in capsys.readouterr().out
    ds = Dataset(out)
    assert ds.num_episodes == 1
    ep = ds.episode(0)
    t = ep.num_frames
    task = get_task("move_pen")
    assert (ep.task, ep.spatial_setting, ep.instruction) == (
        "move_pen", "left", task.instruction("left"),
    )  # fmt: skip
    assert ep.stages == task.stages
    frames = np.asarray(ep.stage_frames)
    assert np.all(np.diff(frames) >= 0) and frames[0] > 0 and frames[-1] == t - 1
    assert set(ep.images) == set(embodiment.LOCAL_CAMERAS)
    assert ep.images["front"].shape == (t, 16, 16, 3) and ep.pano.shape == (t, 8, 16, 3)
    depth, seg = ep.extras["pano_depth"], ep.extras["pano_seg"]
    assert depth.shape == (t, 8, 16) and depth.dtype == np.float32
    assert seg.shape == (t, 8, 16) and seg.dtype == np.uint8
    seen = set(np.unique(seg).tolist())
    assert {scene.SEG_ID[c] for c in ("floor", "wall", "table", "robot")} <= seen
    assert np.all(depth[seg > 0] > 0)
    np.testing.assert_array_equal(ep.state[0, embodiment.STATE.base], 0.0)
    assert set(np.unique(ep.action[:, embodiment.ACTION.gripper]).tolist()) == {0.0, 1.0}

    # An attempt cut short fails: it goes to the failures dataset, with unfinished stages at -1.
    failed = tmp_path / "failed"
    short = ["--episodes", "1", "--max-steps", "20", "--out", str(tmp_path / "none")]
    assert collect.main(args + short + ["--failures-out", str(failed)]) == 0
    assert "left: 0/1 succeeded" in capsys.readouterr().out
    ep = Dataset(failed).episode(0)
    assert ep.num_frames == 21 and ep.stage_frames[-1] == -1
    assert not (tmp_path / "none" / MANIFEST_NAME).exists()

    with pytest.raises(SystemExit):
        collect.main(["--task", "fold_laundry", "--episodes", "1", "--out", str(out)])
    with pytest.raises(SystemExit):
        collect.main(args + ["--episodes", "1", "--out", str(out), "--standoff", "0.5"])
    assert "--standoff must be in [0, 0.08] m, got 0.5" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        collect.main(args + ["--episodes", "1", "--out", str(out), "--grasp-dwell", "99"])
    assert "--grasp-dwell must be in [0, 50] steps, got 99" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        collect.main(args + ["--episodes", "1", "--out", str(out), "--inset", "0.2"])
    assert "--inset must be in [0, 0.15] m, got 0.2" in capsys.readouterr().err


def test_expert_sweep_reports_success_and_mode_usage():
    """The sweep behind BENCHMARKS' expert table: every setting, executable modes only."""
    from sim.experts import expert_sweep

    out = expert_sweep("move_pen", 1, ik=_ik())
    assert set(out) == set(get_task("move_pen").settings)
    for row in out.values():
        assert row["success"] == 1 and row["episodes"] == 1
        assert row["stage_rate"].tolist() == [1.0, 1.0, 1.0]
        # The expert spins to face the table, then crabs: both modes carry the base.
        assert row["mode_steps"][1] > 0 and row["mode_steps"][2] > 0
        assert row["switches"][0] >= 1


def test_a_standoff_varies_where_the_arm_grasps_from_and_the_expert_still_succeeds():
    from panovla_jax import embodiment
    from sim.experts import MAX_STANDOFF

    env = MujocoEnv("move_pen")
    plain, jittered = make_expert(env, _ik()), make_expert(env, _ik(), standoff=0.05)
    right = embodiment.ACTION.arm.start + 6 + np.arange(5)  # right joints 1-5
    grip = embodiment.ACTION.gripper.start + 1

    def grasp_joints(expert, key, rng=None):
        out = run_episode(env, expert, key, setting="front", record=True, expert_rng=rng)
        assert out["success"]
        a = out["actions"]
        return a[np.nonzero(a[:, grip] > 0.5)[0][0], right]

    keys = [jax.random.key(300 + i) for i in range(3)]
    base = [grasp_joints(plain, k) for k in keys]
    varied = [grasp_joints(jittered, k, np.random.default_rng(i)) for i, k in enumerate(keys)]
    # Without a standoff the reach is nearly one motion; with it, the IK aims from elsewhere.
    assert np.ptp(np.stack(base), axis=0).max() < 0.05
    assert max(np.abs(v - b).max() for v, b in zip(varied, base)) > 0.05
    # The same generator seed gives the same episode.
    again = grasp_joints(jittered, keys[0], np.random.default_rng(0))
    np.testing.assert_array_equal(again, varied[0])
    with pytest.raises(ValueError, match="rng"):
        run_episode(env, jittered, keys[0])
    with pytest.raises(ValueError, match="standoff"):
        make_expert(env, _ik(), standoff=MAX_STANDOFF + 0.01)


def test_an_inset_stops_with_the_pen_between_the_arms_and_the_expert_still_succeeds():
    """With an inset the base stops so that the pen lies that far inside the right arm's mount
    line (where the front camera sees it past the arm), and the pick and place still succeed."""
    from sim.experts import ARM_MOUNT_Y, MAX_INSET

    env = MujocoEnv("move_pen")
    pen = list(env.sim.index.body).index("pen")

    def pen_y_at_close(inset, key, setting):
        expert = make_expert(env, _ik(), inset=inset)
        env.reset(key, setting)
        expert.reset(None)
        y = None
        while not env.done:
            env.step(expert.act())
            if y is None and expert.grip[1] > 0.5:  # the right gripper's first close
                y = float(env.privileged_state()[3 * pen + 1])
        assert env.success, (inset, setting)
        return y

    for i, setting in enumerate(env.task.settings):
        key = jax.random.key(320 + i)
        plain, inset = pen_y_at_close(0.0, key, setting), pen_y_at_close(0.12, key, setting)
        assert abs(plain - ARM_MOUNT_Y["right"]) < 0.03, setting
        assert abs(inset - (ARM_MOUNT_Y["right"] + 0.12)) < 0.03, setting
    for bad in (-0.01, MAX_INSET + 0.01):
        with pytest.raises(ValueError, match="inset"):
            make_expert(env, _ik(), inset=bad)


def test_a_grasp_dwell_holds_the_grasp_pose_longer_before_the_close():
    """The pick holds its pose for grasp_dwell steps, then closes: 7 steps later with 10 than
    with the default 3, the arm still through the dwell, and the pick still succeeds."""
    from panovla_jax import embodiment
    from sim.experts import GRASP_DWELL, MAX_GRASP_DWELL

    env = MujocoEnv("move_pen")
    grip = embodiment.ACTION.gripper.start + 1
    arm = embodiment.ACTION.arm

    def first_close(dwell):
        out = run_episode(env, make_expert(env, _ik(), grasp_dwell=dwell), jax.random.key(310),
                          setting="front", record=True)  # fmt: skip
        assert out["success"]
        a = out["actions"]
        return int(np.nonzero(a[:, grip] > 0.5)[0][0]), a

    short, b = first_close(GRASP_DWELL)
    long, a = first_close(10)
    assert long - short == 10 - GRASP_DWELL
    held = a[long - 10 : long, arm]
    np.testing.assert_array_equal(held, np.broadcast_to(held[0], held.shape))
    # The same grasp pose, reached by the same descent: only the wait before the close differs.
    np.testing.assert_array_equal(a[long, arm], b[short, arm])
    np.testing.assert_array_equal(a[: short - GRASP_DWELL], b[: short - GRASP_DWELL])
    for bad in (-1, MAX_GRASP_DWELL + 1, 2.5):
        with pytest.raises(ValueError, match="grasp_dwell"):
            make_expert(env, _ik(), grasp_dwell=bad)


def test_a_detour_records_the_correction_toward_the_real_goal_and_still_succeeds():
    """With a detour the base first settles on a decoy goal while the recorded base commands
    already aim at the real one: after the detour the labels point from where the base stands
    to where the clean expert stops, the executed commands do not, and the episode succeeds."""
    from panovla_jax import embodiment
    from sim.experts import MAX_DETOUR

    env = MujocoEnv("move_pen")
    plain, detouring = make_expert(env, _ik()), make_expert(env, _ik(), detour=0.05)
    key = jax.random.key(310)
    clean = run_episode(env, plain, key, setting="front", record=True)
    out = run_episode(
        env, detouring, key, setting="front", record=True, expert_rng=np.random.default_rng(3)
    )
    assert clean["success"] and out["success"]
    assert "executed" not in clean
    base = embodiment.ACTION.base
    xy = embodiment.STATE.base.start + np.arange(2)
    lin = base.start + np.arange(2)
    split = np.nonzero(np.abs(out["actions"][:, lin] - out["executed"][:, lin]).max(1) > 1e-3)[0]
    assert len(split) > 10
    np.testing.assert_array_equal(out["actions"][:, : base.start], out["executed"][:, : base.start])
    # The clean expert's stop before the grasp: the same pose the detour's run reaches.
    grip = embodiment.ACTION.gripper.start + 1
    stop = clean["states"][np.nonzero(clean["actions"][:, grip] > 0.5)[0][0], xy]
    close = np.nonzero(out["actions"][:, grip] > 0.5)[0][0]
    reached = out["states"][close, xy]
    assert np.linalg.norm(reached - stop) < 0.02
    # The first drive's last detour frame: the base has settled on the decoy, away from the
    # stop, and the recorded twist (robot frame) points at the stop while the executed one is
    # near zero.
    t = split[split < close][-1]
    s = out["states"][t]
    theta = s[embodiment.STATE.base.start + 2]
    c, si = np.cos(theta), np.sin(theta)
    to_stop = stop - s[xy]
    assert np.linalg.norm(to_stop) > 0.01
    label = out["actions"][t, lin]
    world = np.array([c * label[0] - si * label[1], si * label[0] + c * label[1]])
    cos = world @ to_stop / (np.linalg.norm(world) * np.linalg.norm(to_stop))
    assert cos > 0.95
    assert np.linalg.norm(out["executed"][t, lin]) < 0.5 * np.linalg.norm(label)
    # Recorded as driven: the same executed path, the base labels now the detour's own.
    driven = make_expert(env, _ik(), detour=0.05, detour_labels="executed")
    rec = run_episode(
        env, driven, key, setting="front", record=True, expert_rng=np.random.default_rng(3)
    )
    assert rec["success"] and "executed" not in rec
    np.testing.assert_allclose(rec["states"], out["states"], atol=1e-6)
    np.testing.assert_allclose(rec["actions"][t, lin], out["executed"][t, lin], atol=1e-6)
    with pytest.raises(ValueError, match="rng"):
        run_episode(env, detouring, key)
    with pytest.raises(ValueError, match="detour"):
        make_expert(env, _ik(), detour=MAX_DETOUR + 0.01)
    with pytest.raises(ValueError, match="detour_labels"):
        make_expert(env, _ik(), detour=0.05, detour_labels="both")


def test_correlated_action_noise_keeps_its_std_and_persists_over_steps():
    """``tau`` turns the per-step noise into an OU process of the same std, and the
    speed-relative part scales with the commanded speed and vanishes at rest."""
    from panovla_jax import embodiment
    from sim.experts import ActionNoise

    lin = embodiment.ACTION.base.start
    moving = np.zeros(embodiment.ACTION_DIM, np.float32)
    moving[lin] = 0.5

    def draws(noise, action, n=4000):
        perturb = noise.sampler(np.random.default_rng(0))
        return np.stack([perturb(action) - action for _ in range(n)])

    white = draws(ActionNoise(base_linear=0.02), moving)[:, lin]
    red = draws(ActionNoise.parse("linear=0.02,tau=0.5"), moving)[:, lin]
    for x in (white, red):
        assert 0.016 < x.std() < 0.024
    lag1 = [np.corrcoef(x[:-1], x[1:])[0, 1] for x in (white, red)]
    assert abs(lag1[0]) < 0.1 and lag1[1] > 0.85  # exp(-0.04 / 0.5) = 0.92
    rel = ActionNoise.parse("relative=0.3,tau=0.5")
    sideways = draws(rel, moving)[:, lin + 1]
    assert 0.1 < sideways.std() < 0.2  # 0.3 of 0.5 m/s, across the direction of travel too
    assert np.abs(draws(rel, np.zeros_like(moving), n=50)).max() == 0.0
    assert ActionNoise.parse("0.02,0.02,0.1") == ActionNoise(0.02, 0.02, 0.1)
    for bad, what in (("speed=1", "key"), ("tau=x", "tau"), ("linear=-1", "base_linear")):
        with pytest.raises(ValueError, match=what):
            ActionNoise.parse(bad)
