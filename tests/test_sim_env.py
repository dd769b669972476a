"""The envs: plain-MuJoCo smoke per task, action and state semantics, and the batched MJX env
(deterministic, and in agreement with plain MuJoCo from the same initial state)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from panovla_jax import embodiment
from sim.env import Env, MujocoEnv, env_keys
from sim.tasks import TASKS

ACT = embodiment.ACTION
# XLA's cheapest compile: MJX's step takes most of this module's time to compile on a CPU.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def hold_action(state) -> np.ndarray:
    """Keep the arms where they are, grippers as they are, base still."""
    a = np.zeros(embodiment.ACTION_DIM, np.float32)
    a[ACT.arm] = state[embodiment.STATE.arm]
    a[ACT.gripper] = state[embodiment.STATE.gripper]
    return a


@pytest.mark.parametrize("name", list(TASKS))
def test_mujoco_env_smoke(name):
    env = MujocoEnv(name)
    obs = env.reset(3)
    s = obs["state"]
    assert s.shape == (embodiment.STATE_DIM,) and s.dtype == np.float32
    np.testing.assert_allclose(s[embodiment.STATE.base], 0.0, atol=1e-6)
    np.testing.assert_allclose(s[embodiment.STATE.arm], embodiment.ARM_HOME, atol=1e-6)
    assert env.stages.shape == (len(env.task.stages),) and not env.stages.any()
    assert env.setting in env.task.settings and env.instruction
    for _ in range(5):
        obs = env.step(hold_action(obs["state"]))
    assert env.t == 5 and not env.done
    assert np.all(np.isfinite(obs["state"])) and np.all(np.isfinite(env.data.qpos))
    # Holding still keeps the robot where it started.
    np.testing.assert_allclose(obs["state"][embodiment.STATE.base], 0.0, atol=1e-3)
    with pytest.raises(ValueError, match="action must be"):
        env.step(np.zeros(3))


def test_same_key_same_episode_and_settings_override():
    env = MujocoEnv("move_block")
    env.reset(11)
    q1 = env.data.qpos.copy()
    env.reset(11)
    np.testing.assert_array_equal(env.data.qpos, q1)
    env.reset(12)
    assert not np.allclose(env.data.qpos, q1)
    for s in env.task.settings:
        env.reset(11, setting=s)
        assert env.setting == s
    with pytest.raises(ValueError, match="known"):
        env.reset(11, setting="behind")
    fixed = MujocoEnv("move_block", setting="both")
    assert {fixed.reset(k) and fixed.setting for k in range(4)} == {"both"}


def test_base_command_is_in_the_robot_frame_and_state_in_the_start_frame():
    env = MujocoEnv("open_curtain")  # starts turned about +-90 deg: world and robot frames differ
    obs = env.reset(4)
    yaw0 = env.start_pose[2]
    assert abs(np.sin(yaw0)) > 0.5
    a = hold_action(obs["state"])
    a[ACT.base] = (0.5, 0.0, 0.0)  # forward
    for _ in range(10):
        obs = env.step(a)
    x, y, th = obs["state"][embodiment.STATE.base]
    assert 0.15 < x < 0.21 and abs(y) < 0.01 and abs(th) < 0.01
    moved = env.data.qpos[env.index.base_qpos[:2]] - env.start_pose[:2]
    np.testing.assert_allclose(
        moved / np.linalg.norm(moved), [np.cos(yaw0), np.sin(yaw0)], atol=0.02
    )
    # Rightward while turning left: no mode executes both; crab (cheapest) drops the turn.
    a[ACT.base] = (0.0, -0.5, 1.0)
    obs = env.reset(4)
    for _ in range(10):
        obs = env.step(a)
    x, y, th = obs["state"][embodiment.STATE.base]
    assert y < -0.1 and abs(th) < 0.01
    assert env.info["base_mode"] == "crab"
    np.testing.assert_allclose(env.info["base_twist"], (0.0, -0.5, 0.0), atol=1e-3)


MODE_ZERO = {"spin": (0, 1), "crab": (2,), "ackermann": (1,)}  # components a mode cannot move


def test_base_executes_only_what_the_selected_mode_can():
    """Property over random commanded twists (plain MuJoCo): the executed twist has the zero
    components of the reported mode, the base moves by it (not by the command), and a new
    mode is taken only after the dwell."""
    from panovla_jax.robot import wheels
    from sim.env import BASE_MODES

    env = MujocoEnv("move_pen")
    obs = env.reset(0)
    rng = np.random.default_rng(0)
    dwell_steps = round(BASE_MODES.dwell / embodiment.CONTROL_DT)
    seen, last_switch, prev = set(), -100, None
    turned = executed = commanded = 0.0
    for t in range(120):
        a = hold_action(obs["state"])
        if t % 3 == 0:  # a fresh random command every 3 steps: the dwell must hold modes
            cmd = rng.normal(0.0, [0.4, 0.4, 1.0]) * rng.choice([0.0, 1.0], 3, p=[0.3, 0.7])
        a[ACT.base] = cmd
        preview = env.preview_base(a[ACT.base])
        before = env.data.qpos[env.index.base_qpos].copy()
        obs = env.step(a)
        info = env.info
        mode, twist = info["base_mode"], info["base_twist"]
        seen.add(mode)
        np.testing.assert_array_equal(twist, preview)
        for i in MODE_ZERO[mode]:
            assert twist[i] == 0.0, (mode, twist)
        if mode == "ackermann":
            assert abs(twist[2]) <= abs(twist[0]) / wheels.ACKERMANN_MIN_RADIUS + 1e-5
        if info["mode_switched"]:
            assert t - last_switch >= dwell_steps, (t, last_switch)
            last_switch = t
        # The base turns by the executed yaw rate, not the commanded one (servo lag aside).
        turned += env.data.qpos[env.index.base_qpos[2]] - before[2]
        executed += twist[2] * embodiment.CONTROL_DT
        commanded += np.clip(cmd[2], -4.8, 4.8) * embodiment.CONTROL_DT
        prev = mode
    assert seen == {"spin", "crab", "ackermann"} and prev is not None
    assert abs(turned - executed) < 0.1 < abs(turned - commanded), (turned, executed, commanded)


def test_actions_are_clipped_and_grippers_binarised():
    env = MujocoEnv("move_pen")
    obs = env.reset(0)
    a = hold_action(obs["state"])
    a[ACT.index("left_gripper_cmd")] = 0.7
    a[ACT.index("right_gripper_cmd")] = 0.2
    a[ACT.index("left_joint2_target")] = 10.0  # beyond the 3.14 limit
    obs = env.step(a)
    grip = obs["state"][embodiment.STATE.gripper]
    assert grip.tolist() == [1.0, 0.0]
    ctrl = env.data.ctrl[env.index.arm_actuator[1]]
    assert ctrl == pytest.approx(embodiment.ARM_JOINT_UPPER[1])


# ---- batched MJX ----------------------------------------------------------------------------

N_ENVS = 2
N_STEPS = 10


@pytest.fixture(scope="module")
def mjx_env():
    env = Env("wipe_table", num_envs=N_ENVS, render=True, image_size=16, pano_height=8)
    reset = jax.jit(env.reset, compiler_options=FAST_COMPILE)
    step = jax.jit(env.step, compiler_options=FAST_COMPILE)
    return env, reset, step


def _actions(state0: np.ndarray) -> np.ndarray:
    """[N_STEPS, n, 17]: move both arms, close a gripper, drive and turn the base."""
    a = np.zeros((N_STEPS, N_ENVS, embodiment.ACTION_DIM), np.float32)
    for t in range(N_STEPS):
        a[t, :, ACT.arm] = state0[:, embodiment.STATE.arm] + 0.02 * (t + 1)
        a[t, :, ACT.index("right_gripper_cmd")] = 1.0
        a[t, :, ACT.base] = (0.4, -0.2, 0.8)
    return a


def _rollout(reset, step, rng, actions):
    state = reset(rng)
    traj = [state]
    for a in actions:
        state = step(state, jnp.asarray(a))
        traj.append(state)
    return traj


@pytest.mark.slow  # moved out of make test for its 10-minute bound (2026-12-23: 720 s); CI runs it
@pytest.mark.timeout(900)
def test_mjx_env_shapes_determinism_and_agreement_with_mujoco(mjx_env):
    env, reset, step = mjx_env
    rng = jax.random.key(21)
    s0 = reset(rng)
    k = len(env.task.stages)
    assert s0.obs["state"].shape == (N_ENVS, embodiment.STATE_DIM)
    assert s0.stages.shape == (N_ENVS, k) and s0.done.shape == (N_ENVS,)
    images = s0.obs["images"]
    for cam in embodiment.LOCAL_CAMERAS:
        assert images[cam]["rgb"].shape == (N_ENVS, 16, 16, 3)
        assert images[cam]["rgb"].dtype == jnp.uint8
    assert images[embodiment.PANO_CAMERA]["depth"].shape == (N_ENVS, 8, 16)
    assert env.instructions(s0) == [env.task.instruction("long_table")] * N_ENVS
    # Two envs of one batch get different layouts.
    assert not np.allclose(s0.data.qpos[0], s0.data.qpos[1])

    actions = _actions(np.asarray(s0.obs["state"]))
    traj = _rollout(reset, step, rng, actions)
    again = _rollout(reset, step, rng, actions)
    for a, b in zip(traj, again):
        np.testing.assert_array_equal(np.asarray(a.data.qpos), np.asarray(b.data.qpos))
        np.testing.assert_array_equal(np.asarray(a.obs["state"]), np.asarray(b.obs["state"]))
    final = traj[-1]
    assert np.all(np.asarray(final.t) == N_STEPS)
    assert np.all(np.isfinite(np.asarray(final.data.qpos)))
    assert not np.asarray(final.done).any()

    # Plain MuJoCo from each env's key reproduces the batch.
    menv = MujocoEnv("wipe_table")
    for i, key in enumerate(env_keys(rng, N_ENVS)):
        obs = menv.reset(key)
        assert menv.setting_index == int(s0.setting[i])
        np.testing.assert_allclose(menv.data.qpos, np.asarray(s0.data.qpos[i]), atol=1e-6)
        np.testing.assert_allclose(obs["state"], np.asarray(s0.obs["state"][i]), atol=1e-6)
        # The reset computed the poses the predicates and cameras read.
        for field in ("xpos", "site_xpos", "geom_xpos", "cam_xpos", "cam_xmat"):
            ref = getattr(menv.data, field)
            got = np.asarray(getattr(s0.data, field)[i]).reshape(ref.shape)
            np.testing.assert_allclose(ref, got, atol=1e-5, err_msg=field)
        for t in range(N_STEPS):
            obs = menv.step(actions[t, i])
            np.testing.assert_allclose(
                obs["state"], np.asarray(traj[t + 1].obs["state"][i]), atol=2e-4
            )
        np.testing.assert_allclose(menv.data.qpos, np.asarray(final.data.qpos[i]), atol=2e-4)
        np.testing.assert_array_equal(menv.stages, np.asarray(final.stages[i]))
    # The base really moved, so the agreement covers the robot-frame base command.
    assert np.all(np.abs(np.asarray(final.obs["state"])[:, embodiment.STATE.base]).max(1) > 0.05)


@pytest.mark.timeout(900)
def test_mjx_env_rejects_bad_actions(mjx_env):
    env, reset, _ = mjx_env
    state = reset(jax.random.key(0))
    with pytest.raises(ValueError, match="action must be"):
        env.step(state, jnp.zeros((N_ENVS + 1, embodiment.ACTION_DIM)))
