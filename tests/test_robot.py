"""The robot model (panovla_jax.robot.mjcf) and the base's wheel kinematics (robot.wheels)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from panovla_jax import embodiment as E
from panovla_jax.robot import mjcf, wheels


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mjcf.robot_model()


def _home_data(model):
    data = mujoco.MjData(model)
    data.qpos[:] = mjcf.home_qpos(model)
    data.ctrl[:] = mjcf.home_ctrl(model)
    mujoco.mj_forward(model, data)
    return data


def _run(model, data, seconds):
    for _ in range(round(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)


# --------------------------------------------------------------------------------------------
# Model structure


def test_every_embodiment_name_exists(model):
    for name in E.BASE_JOINTS + E.ARM_JOINTS:
        model.joint(name)
    for arm in E.ARMS:
        for name in E.finger_joint_names(arm):
            assert model.jnt_type[model.joint(name).id] == mujoco.mjtJoint.mjJNT_SLIDE
    for name in E.ARM_JOINTS:  # arm servos are named as their joints and drive them
        assert model.actuator_trnid[model.actuator(name).id, 0] == model.joint(name).id
    for name in E.GRIPPER_ACTUATORS + E.BASE_ACTUATORS:
        model.actuator(name)
    for name in E.GRIPPER_SITES:
        model.site(name)
    for name in E.LOCAL_CAMERAS + (E.PANO_CAMERA,):
        model.camera(name)
    model.body(E.BASE_BODY)
    assert model.nu == E.ACTION_DIM
    assert model.nmat >= 1  # mjx 3.17 needs a material
    assert abs(model.opt.timestep * mjcf.CONTROL_SUBSTEPS - E.CONTROL_DT) < 1e-9


def test_only_primitive_geoms_and_no_cylinder_collisions(model):
    primitives = {
        mujoco.mjtGeom.mjGEOM_PLANE,
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
    }
    for g in range(model.ngeom):
        assert model.geom_type[g] in {int(p) for p in primitives}, model.geom(g).name
        collides = model.geom_contype[g] or model.geom_conaffinity[g]
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER:
            assert not collides, f"cylinder {model.geom(g).name} collides (no MJX cylinder-box)"


def test_joint_ranges_match_piper(model):
    for arm in E.ARMS:
        for name, (lo, hi) in zip(E.arm_joint_names(arm), E.PIPER_JOINT_RANGES):
            j = model.joint(name).id
            assert model.jnt_limited[j]
            np.testing.assert_allclose(model.jnt_range[j], (lo, hi), atol=1e-9)
        for name in E.finger_joint_names(arm):
            np.testing.assert_allclose(model.jnt_range[model.joint(name).id], E.FINGER_RANGE)


def test_masses(model):
    for arm in E.ARMS:
        for link in ("link1", "link2", "link3", "link4", "link5"):
            assert 0.09 <= model.body(f"{arm}_{link}").mass[0] <= 0.3
        wrist = model.body(f"{arm}_link6").subtreemass[0]
        assert 1.1 <= wrist <= 1.3
    assert model.body(E.BASE_BODY).mass[0] > 40.0


# --------------------------------------------------------------------------------------------
# Kinematics


def _hand_tcp(q1, q2, q3, mount):
    """PIPER TCP for q4 = q5 = q6 = 0, written out from the public link offsets.

    With joint1 = 0 the arm moves in the mounting frame's x-z plane. Joint2 sits 0.123 above
    the plate; link2's x axis is (-cos q2, 0, sin q2) and its y axis (sin q2, 0, cos q2).
    Link3 is 0.28358 along link2 x and 0.028726 along link2 y, turned by β = 2·asin(0.0504536)
    about the same axis, so link3 axes use the angle a = q2 + β + q3. The wrist centre is
    (-0.24221, 0.068514) in link3; from there the straight wrist points along
    z4 = -0.98235·x3 + 0.18708·y3 (third column of link4's quaternion) for 0.091 + 0.135 m,
    with a 0.0014165 m lateral offset along the joint2 axis (+y). Joint1 turns all of this
    about the plate's z axis.
    """
    beta = 2.0 * np.arcsin(0.0504536)
    x2 = np.array([-np.cos(q2), 0.0, np.sin(q2)])
    y2 = np.array([np.sin(q2), 0.0, np.cos(q2)])
    p3 = np.array([0.0, 0.0, 0.123]) + 0.28358 * x2 + 0.028726 * y2
    a = q2 + beta + q3
    x3 = np.array([-np.cos(a), 0.0, np.sin(a)])
    y3 = np.array([np.sin(a), 0.0, np.cos(a)])
    wrist = p3 - 0.24221 * x3 + 0.068514 * y3
    z4 = -0.98235 * x3 + 0.18708 * y3
    z4 /= np.linalg.norm(z4)
    tcp = wrist + (0.091 + 0.135) * z4 + np.array([0.0, 0.0014165, 0.0])
    rz = np.array([[np.cos(q1), -np.sin(q1), 0], [np.sin(q1), np.cos(q1), 0], [0, 0, 1]])
    return np.asarray(mount) + rz @ tcp, rz @ z4


@pytest.mark.parametrize(
    "q123", [E.PIPER_HOME[:3], (0.5, 1.0, -0.5), (-1.2, 2.2, -2.0)], ids=["home", "p1", "p2"]
)
def test_forward_kinematics_against_hand_chain(model, q123):
    data = _home_data(model)
    for arm in E.ARMS:
        for name, value in zip(E.arm_joint_names(arm), q123 + (0.0, 0.0, 0.0)):
            data.qpos[model.joint(name).qposadr[0]] = value
    mujoco.mj_kinematics(model, data)
    for arm, site in zip(E.ARMS, E.GRIPPER_SITES):
        tcp, approach = _hand_tcp(*q123, mjcf.ARM_MOUNT_POS[arm])
        np.testing.assert_allclose(data.site(site).xpos, tcp, atol=2e-4)
        site_z = data.site(site).xmat.reshape(3, 3)[:, 2]
        np.testing.assert_allclose(site_z, approach, atol=1e-3)


def test_home_pose_values(model):
    """Home TCP: ~0.5 m in front of and ~0.36 m above each plate, approach nearly horizontal."""
    data = _home_data(model)
    for arm, site in zip(E.ARMS, E.GRIPPER_SITES):
        rel = data.site(site).xpos - np.array(mjcf.ARM_MOUNT_POS[arm])
        np.testing.assert_allclose(rel, (0.5039, 0.0014, 0.3646), atol=5e-4)
        # Fingers open along the site's y axis, which is the base's +y at home.
        np.testing.assert_allclose(data.site(site).xmat.reshape(3, 3)[:, 1], (0, 1, 0), atol=1e-3)


def test_no_contacts_at_home(model):
    data = _home_data(model)
    assert data.ncon == 0
    data.ctrl[model.actuator("left_gripper").id] = 1.0
    data.ctrl[model.actuator("right_gripper").id] = 1.0
    _run(model, data, 0.4)
    assert data.ncon == 0, "fingers or arms touch each other"


# --------------------------------------------------------------------------------------------
# Actuation


def test_arm_servo_tracks_without_overshoot(model):
    data = _home_data(model)
    j2 = model.joint("left_joint2").qposadr[0]
    target = 1.0
    data.ctrl[model.actuator("left_joint2").id] = target
    traj = []
    for _ in range(round(0.5 / model.opt.timestep)):
        mujoco.mj_step(model, data)
        traj.append(data.qpos[j2])
    traj = np.array(traj)
    assert traj.min() > target - 0.01, "overshoot"
    settle = np.argmax(np.abs(traj - target) < 0.01) * model.opt.timestep
    assert 0.0 < settle < 0.3
    # Held there afterwards (gravity compensated, no drift).
    assert abs(traj[-1] - target) < 2e-3


def test_joint_limits_enforced(model):
    data = _home_data(model)
    for name in E.ARM_JOINTS:
        data.ctrl[model.actuator(name).id] = 10.0  # beyond every upper limit; ctrl is clamped
    # Push joints past their limits with external torques as well.
    for name in E.ARM_JOINTS:
        data.qfrc_applied[model.joint(name).dofadr[0]] = 30.0
    _run(model, data, 1.0)
    for name in E.ARM_JOINTS:
        j = model.joint(name)
        lo, hi = model.jnt_range[j.id]
        q = data.qpos[j.qposadr[0]]
        assert lo - 0.03 <= q <= hi + 0.03, (name, q, hi)
    for name in E.ARM_JOINTS:
        data.ctrl[model.actuator(name).id] = -10.0
        data.qfrc_applied[model.joint(name).dofadr[0]] = -30.0
    _run(model, data, 1.0)
    for name in E.ARM_JOINTS:
        j = model.joint(name)
        lo, hi = model.jnt_range[j.id]
        assert lo - 0.03 <= data.qpos[j.qposadr[0]] <= hi + 0.03, name


def _fingers(model, data, arm):
    return [data.qpos[model.joint(n).qposadr[0]] for n in E.finger_joint_names(arm)]


def test_gripper_ctrl_maps_open_to_closed(model):
    data = _home_data(model)
    for ctrl, expected in ((1.0, 0.0), (0.5, 0.025), (0.0, 0.05)):
        for act in E.GRIPPER_ACTUATORS:
            data.ctrl[model.actuator(act).id] = ctrl
        _run(model, data, 0.5)
        for arm in E.ARMS:
            f7, f8 = _fingers(model, data, arm)
            assert abs(f7 - expected) < 2e-3 and abs(f8 - expected) < 2e-3, (ctrl, f7, f8)
    np.testing.assert_allclose(model.actuator("left_gripper").ctrlrange, (0.0, 1.0))


def test_gripper_squeezes_an_object(model):
    """A box between the pads stops the fingers at its width and is held against gravity."""
    spec = mjcf.robot_spec()
    data0 = _home_data(model)
    tcp = data0.site("left_gripper_site").xpos.copy()
    body = spec.worldbody.add_body(name="block", pos=list(tcp))
    body.add_freejoint()
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.015, 0.02, 0.015], mass=0.1, friction=[1, 0.01, 0]
    )
    m = spec.compile()
    data = mujoco.MjData(m)
    data.qpos[:] = mjcf.home_qpos(m)
    data.qpos[m.joint(m.body("block").jntadr[0]).qposadr[0] :][:3] = tcp
    data.ctrl[:] = mjcf.home_ctrl(m)
    data.ctrl[m.actuator("left_gripper").id] = 1.0
    _run(m, data, 1.0)
    f7, f8 = _fingers(m, data, "left")
    assert abs(f7 - 0.02) < 4e-3 and abs(f8 - 0.02) < 4e-3, (f7, f8)
    # Lift the arm: the block comes along.
    data.ctrl[m.actuator("left_joint2").id] = E.PIPER_HOME[1] - 0.3
    _run(m, data, 1.0)
    block = data.body("block").xpos
    np.testing.assert_allclose(block, data.site("left_gripper_site").xpos, atol=0.02)


def test_base_velocity_servo_world_frame(model):
    data = _home_data(model)
    yaw = model.joint("base_yaw").qposadr[0]
    data.qpos[yaw] = np.pi / 2  # facing +y: base_x still moves along world x
    mujoco.mj_forward(model, data)
    data.ctrl[model.actuator("base_x").id] = 0.8
    data.ctrl[model.actuator("base_y").id] = -0.3
    data.ctrl[model.actuator("base_yaw").id] = 1.0
    _run(model, data, 1.0)
    dofs = [model.joint(n).dofadr[0] for n in E.BASE_JOINTS]
    np.testing.assert_allclose(data.qvel[dofs], (0.8, -0.3, 1.0), atol=0.01)
    qs = [data.qpos[model.joint(n).qposadr[0]] for n in E.BASE_JOINTS]
    np.testing.assert_allclose(qs, (0.8, -0.3, np.pi / 2 + 1.0), atol=0.05)
    lo, hi = model.actuator("base_yaw").ctrlrange
    assert hi == pytest.approx(E.BASE_MAX_ANGULAR) and lo == pytest.approx(-E.BASE_MAX_ANGULAR)


@pytest.mark.timeout(120)
def test_mjx_model_and_kinematics(model):
    """The model converts to MJX (every feature supported) and MJX's forward kinematics put the
    sites and cameras where MuJoCo does. (Stepping in MJX against MuJoCo is covered by the task
    env tests, whose scenes hold this robot.)"""
    data = _home_data(model)
    rng = np.random.default_rng(0)
    for name in E.ARM_JOINTS + E.BASE_JOINTS:
        j = model.joint(name)
        lo, hi = model.jnt_range[j.id] if model.jnt_limited[j.id] else (-1.0, 1.0)
        data.qpos[j.qposadr[0]] = rng.uniform(lo, hi)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    mx = mjx.put_model(model)
    dx = mjx.put_data(model, data)
    dx = jax.jit(mjx.kinematics)(mx, dx)
    dx = jax.jit(mjx.camlight)(mx, dx)
    np.testing.assert_allclose(np.asarray(dx.site_xpos), data.site_xpos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(dx.cam_xpos), data.cam_xpos, atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(dx.cam_xmat).reshape(-1, 9), data.cam_xmat.reshape(-1, 9), atol=1e-5
    )


# --------------------------------------------------------------------------------------------
# Wheel kinematics


def test_wheel_positions():
    L, T = E.BASE_WHEELBASE, E.BASE_TRACK
    expected = [[L / 2, T / 2], [L / 2, -T / 2], [-L / 2, T / 2], [-L / 2, -T / 2]]
    np.testing.assert_allclose(wheels.WHEEL_POSITIONS, expected)
    assert wheels.WHEEL_NAMES[0] == "front_left"


def test_pure_spin_gives_tangent_wheels():
    steer, speed = wheels.wheel_kinematics(0.0, 0.0, 2.0)
    for (x, y), s, v in zip(wheels.WHEEL_POSITIONS, steer, speed):
        direction = np.array([np.cos(s), np.sin(s)]) * np.sign(v)
        assert abs(direction @ np.array([x, y])) < 1e-6  # perpendicular to the radius
        # Rolling direction is counter-clockwise (ω > 0): cross(r, v) > 0.
        assert x * direction[1] - y * direction[0] > 0
        np.testing.assert_allclose(abs(v), 2.0 * np.hypot(x, y) / E.BASE_WHEEL_RADIUS, rtol=1e-5)
    assert np.all(np.abs(steer) <= np.pi / 2)
    m_steer, m_speed = wheels.mode_steer(wheels.BaseMode.SPIN, 0.3, 0.2, 2.0)
    np.testing.assert_allclose(m_steer, steer, atol=1e-6)
    np.testing.assert_allclose(m_speed, speed, rtol=1e-5)


def test_pure_forward_gives_zero_steer_equal_speeds():
    steer, speed = wheels.wheel_kinematics(1.2, 0.0, 0.0)
    np.testing.assert_allclose(steer, 0.0)
    np.testing.assert_allclose(speed, 1.2 / E.BASE_WHEEL_RADIUS, rtol=1e-6)
    steer, speed = wheels.wheel_kinematics(-0.6, 0.0, 0.0)  # reversing: steer stays 0
    np.testing.assert_allclose(steer, 0.0, atol=1e-7)
    np.testing.assert_allclose(speed, -0.6 / E.BASE_WHEEL_RADIUS, rtol=1e-6)
    steer, speed = wheels.wheel_kinematics(0.0, 0.0, 0.0)
    np.testing.assert_array_equal(steer, 0.0)
    np.testing.assert_array_equal(speed, 0.0)


def test_steer_outside_range_flips_with_reversed_speed():
    # Pure backward-left diagonal: raw angle 135°, beyond ±90°, so -45° with negative speed.
    steer, speed = wheels.wheel_kinematics(-0.5, 0.5, 0.0)
    np.testing.assert_allclose(steer, -np.pi / 4, atol=1e-6)
    assert np.all(speed < 0)
    # The wheel still moves along the commanded direction.
    vel = np.stack([np.cos(steer), np.sin(steer)], -1) * speed[:, None] * E.BASE_WHEEL_RADIUS
    np.testing.assert_allclose(vel, [[-0.5, 0.5]] * 4, atol=1e-6)


def test_ackermann_inner_outer_angles():
    L, T = E.BASE_WHEELBASE, E.BASE_TRACK
    vx, R = 0.8, 1.5
    steer, speed = wheels.mode_steer(wheels.BaseMode.ACKERMANN, vx, 0.3, vx / R)
    inner = np.arctan((L / 2) / (R - T / 2))
    outer = np.arctan((L / 2) / (R + T / 2))
    # Left turn: front-left is inner; rear wheels mirror the front.
    np.testing.assert_allclose(steer, [inner, outer, -inner, -outer], atol=1e-6)
    assert np.all(speed > 0)
    # The general wheel kinematics agree with the Ackermann formulas for the same twist.
    k_steer, _ = wheels.wheel_kinematics(vx, 0.0, vx / R)
    np.testing.assert_allclose(k_steer, steer, atol=1e-6)
    # Right turn mirrors left/right.
    steer_r, _ = wheels.mode_steer(wheels.BaseMode.ACKERMANN, vx, 0.0, -vx / R)
    np.testing.assert_allclose(steer_r, [-outer, -inner, outer, inner], atol=1e-6)


def test_mode_commands():
    vx, vy, w = wheels.mode_command(wheels.BaseMode.SPIN, 0.5, 0.2, 1.0)
    assert (vx, vy, w) == (0.0, 0.0, 1.0)
    vx, vy, w = wheels.mode_command(wheels.BaseMode.CRAB, 0.5, 0.2, 1.0)
    np.testing.assert_allclose((vx, vy, w), (0.5, 0.2, 0.0), atol=1e-7)
    # Pure sideways asks for 90°, just beyond the crab limit 1.570: projected onto the limit.
    vx, vy, w = wheels.mode_command(wheels.BaseMode.CRAB, 0.0, 1.0, 0.0)
    assert np.arctan2(vy, vx) == pytest.approx(E.BASE_MAX_STEER_CRAB, abs=1e-6)
    assert np.hypot(vx, vy) == pytest.approx(np.cos(np.pi / 2 - E.BASE_MAX_STEER_CRAB), abs=1e-6)
    steer, _ = wheels.mode_steer(wheels.BaseMode.CRAB, 0.0, 1.0, 0.0)
    np.testing.assert_allclose(steer, E.BASE_MAX_STEER_CRAB, atol=1e-6)
    # Ackermann: v_y dropped, ω limited by the turn radius and front steer limit.
    vx, vy, w = wheels.mode_command(wheels.BaseMode.ACKERMANN, 0.5, 0.4, 4.0)
    assert vy == 0.0 and vx == pytest.approx(0.5)
    assert abs(vx / w) >= E.BASE_MIN_TURN_RADIUS - 1e-6
    steer, _ = wheels.mode_steer(wheels.BaseMode.ACKERMANN, 0.5, 0.4, 4.0)
    assert np.abs(steer).max() == pytest.approx(E.BASE_MAX_STEER_ACKERMANN, abs=1e-5)
    vx, vy, w = wheels.mode_command(wheels.BaseMode.ACKERMANN, 0.0, 0.0, 1.0)
    assert (vx, vy, w) == (0.0, 0.0, 0.0)  # cannot turn in place
    vx, vy, w = wheels.mode_command(wheels.BaseMode.ACKERMANN, 1.0, 0.0, 0.5)
    assert w == pytest.approx(0.5)  # within limits: unchanged


def test_clip_base_command():
    vx, vy, w = wheels.clip_base_command(3.0, 4.0, -10.0)
    np.testing.assert_allclose((vx, vy, w), (0.9, 1.2, -E.BASE_MAX_ANGULAR), rtol=1e-6)
    vx, vy, w = wheels.clip_base_command(0.3, -0.4, 1.0)
    np.testing.assert_allclose((vx, vy, w), (0.3, -0.4, 1.0), rtol=1e-6)


def test_wheels_batched_in_jax():
    cmd = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 1.0], [-0.5, 0.5, 0.0], [0.8, 0.1, 0.6]])

    @jax.jit
    def everything(c):
        out = {"kin": wheels.wheel_kinematics(c[:, 0], c[:, 1], c[:, 2], xp=jnp)}
        for mode in wheels.BaseMode:
            out[mode.name] = wheels.mode_steer(mode, c[:, 0], c[:, 1], c[:, 2], xp=jnp)
        return out

    out = everything(jnp.asarray(cmd))
    assert out["kin"][0].shape == (4, 4)
    np.testing.assert_allclose(out["kin"][0], wheels.wheel_kinematics(*cmd.T)[0], atol=1e-6)
    np.testing.assert_allclose(out["kin"][1], wheels.wheel_kinematics(*cmd.T)[1], rtol=1e-5)
    for mode in wheels.BaseMode:
        ref_steer, ref_speed = wheels.mode_steer(mode, *cmd.T)
        np.testing.assert_allclose(out[mode.name][0], ref_steer, atol=1e-6)
        np.testing.assert_allclose(out[mode.name][1], ref_speed, rtol=1e-5, atol=1e-6)
