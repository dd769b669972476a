"""The task-free plain-MuJoCo robot (``MujocoEnv(None)``) keeps the simulator's action and state
semantics, and ``sim.cameras`` renders what an MjData shows."""

import numpy as np
import pytest

from panovla_jax import embodiment
from sim.cameras import Cameras, frame_poses
from sim.env import MujocoEnv

ACT = embodiment.ACTION


def _hold(state) -> np.ndarray:
    a = np.zeros(embodiment.ACTION_DIM, np.float32)
    a[ACT.arm] = state[embodiment.STATE.arm]
    a[ACT.gripper] = state[embodiment.STATE.gripper]
    return a


def test_task_free_robot_drives_in_its_own_frame_and_never_ends():
    env = MujocoEnv(None, max_steps=1000)
    obs = env.reset()
    s = obs["state"]
    np.testing.assert_allclose(s[embodiment.STATE.base], 0.0, atol=1e-6)
    np.testing.assert_allclose(s[embodiment.STATE.arm], embodiment.ARM_HOME, atol=1e-6)
    assert env.setting is None and env.instruction is None and env.stages.shape == (0,)
    # Turn a quarter, then drive "forward" in the robot frame: the base moves along world +y.
    a = _hold(s)
    a[ACT.base] = [0.0, 0.0, np.pi / 2]
    for _ in range(25):
        obs = env.step(a)
    yaw = env.data.qpos[env.index.base_qpos[2]]
    assert yaw == pytest.approx(np.pi / 2, abs=0.1)
    x0, y0 = env.data.qpos[env.index.base_qpos[:2]]
    a[ACT.base] = [0.2, 0.0, 0.0]
    for _ in range(25):
        obs = env.step(a)
    x1, y1 = env.data.qpos[env.index.base_qpos[:2]]
    assert y1 - y0 == pytest.approx(0.2, abs=0.05) and abs(x1 - x0) < 0.05
    # The state's base pose is the one the simulator reports, in the start frame.
    np.testing.assert_allclose(obs["state"][embodiment.STATE.base][:2], [x1, y1], atol=1e-5)
    assert env.t == 50 and not env.success and not env.done
    with pytest.raises(ValueError, match="needs a task"):
        MujocoEnv(None, setting="left")


def test_cameras_render_the_state_of_the_mjdata():
    env = MujocoEnv("move_pen")
    env.reset(0)
    cams = Cameras(env.model, env.sim.geom_class, image_size=16, pano_height=8)
    images, pano = cams.capture(env.data)
    assert set(images) == set(embodiment.LOCAL_CAMERAS)
    assert all(v.shape == (16, 16, 3) and v.dtype == np.uint8 for v in images.values())
    assert pano.shape == (8, 16, 3) and pano.dtype == np.uint8
    # Recorded poses render as the live state does (collect records, then renders).
    poses = frame_poses(env.data)
    out = cams.render(poses)
    np.testing.assert_array_equal(out[embodiment.PANO_CAMERA]["rgb"], pano)
    assert out[embodiment.PANO_CAMERA]["depth"].shape[:2] == (8, 16)
    # Moving the robot changes what its front camera sees.
    a = _hold(env.obs()["state"])
    a[ACT.base] = [0.0, 0.0, 1.0]
    for _ in range(25):
        env.step(a)
    turned, _ = cams.capture(env.data)
    assert not np.array_equal(turned["front"], images["front"])
