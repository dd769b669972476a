"""PIPER arm driver through the vendor SDK, against a simulated arm on python-can's virtual bus."""

import time
import uuid

import numpy as np
import pytest

from panovla_jax import embodiment
from panovla_jax.robot import faults
from panovla_jax.robot.can_bus import CanConfig, check_interface
from panovla_jax.robot.piper import MDEG_PER_RAD, PiperArm, PiperArms, PiperConfig
from tests.robot_sim_devices import SimPiper, wait_until

pytest.importorskip("piper_sdk", reason="the 'robot' extra (piper-sdk) is not installed")


@pytest.fixture
def arm_and_sim():
    channel = f"piper-{uuid.uuid4().hex[:8]}"  # the SDK keeps one instance per channel name
    sim = SimPiper(channel)
    # The simulated arm's 200 Hz feedback thread shares 2 loaded cores with the test: a wider
    # staleness bound than the real arm needs (0.1 s) keeps scheduling gaps from reading as loss
    # (a 1.27 s gap was seen under make test on 2026-12-24 with 0.5 s).
    arm = PiperArm(
        "left", PiperConfig(CanConfig(channel, interface="virtual"), feedback_timeout=2.0)
    )
    arm.connect()
    yield arm, sim
    sim.stop()
    arm.close()


def test_enable_command_and_feedback(arm_and_sim):
    arm, sim = arm_and_sim
    assert wait_until(lambda: arm.joints() is not None if _fresh(arm) else False)
    np.testing.assert_allclose(arm.joints(), embodiment.PIPER_HOME, atol=1e-5)
    arm.enable()
    assert sim.enabled and sim.can_mode and all(arm.enabled())
    target = np.array([0.3, 1.2, -1.0, 0.2, -0.3, 0.5])
    for _ in range(40):  # 25 Hz for 1.6 s: the sim moves at 2 rad/s
        arm.send_joint_targets(target)
        time.sleep(embodiment.CONTROL_DT)
    # The frames on the bus carry the targets in 0.001° (0x155..0x157).
    assert sim.target == pytest.approx(list(target * MDEG_PER_RAD), abs=1.0)
    assert wait_until(lambda: np.allclose(arm.joints(), target, atol=1e-4))
    arm.send_gripper(True)
    assert wait_until(lambda: arm.gripper_opening() < 1e-3)
    assert arm.gripper_state() == 1.0
    arm.send_gripper(False)
    assert wait_until(lambda: arm.gripper_opening() > 0.069)
    assert arm.gripper_state() == 0.0
    arm.disable()
    assert wait_until(lambda: not sim.enabled)


def _fresh(arm):
    try:
        arm.joints()
        return True
    except faults.StaleDataError:
        return False


def test_out_of_range_refused_and_firmware_clip(arm_and_sim):
    arm, sim = arm_and_sim
    assert wait_until(lambda: _fresh(arm))
    arm.enable()
    before = len(sim.frames(0x155))
    bad = np.array(embodiment.PIPER_HOME)
    bad[2] = 0.5  # elbow range is [-2.697, 0]
    with pytest.raises(faults.CommandRangeError, match=r"joint3 target 0\.5"):
        arm.send_joint_targets(bad)
    with pytest.raises(faults.CommandRangeError, match="joint1"):
        arm.send_joint_targets([np.nan, 1.57, -1.3, 0, 0, 0])
    time.sleep(0.05)
    assert len(sim.frames(0x155)) == before  # nothing sent
    # Inside the embodiment, outside the firmware's joint6 range (±2.094): clipped, sent.
    arm.send_joint_targets([0.0, 1.57, -1.3485, 0.0, 0.0, 3.0])
    assert wait_until(lambda: abs(sim.target[5] - 2.09439 * MDEG_PER_RAD) < 1.0)


def test_bus_loss_refuses_commands(arm_and_sim):
    arm, sim = arm_and_sim
    assert wait_until(lambda: _fresh(arm))
    arm.enable()
    sim.stop()  # the arm falls silent
    time.sleep(arm.config.feedback_timeout + 0.1)
    with pytest.raises(faults.StaleDataError, match="left arm.*feedback is .* old"):
        arm.send_joint_targets(embodiment.PIPER_HOME)
    with pytest.raises(faults.StaleDataError):
        arm.joints()


class _StuckPiper(SimPiper):
    """An arm whose drivers never enable (its E-stop pressed, say)."""

    def on_frame(self, msg):
        if msg.arbitration_id != 0x471:
            super().on_frame(msg)


def test_enable_times_out_naming_joints():
    channel = f"piper-{uuid.uuid4().hex[:8]}"
    arm = PiperArm(
        "right", PiperConfig(CanConfig(channel, interface="virtual"), enable_timeout=0.2)
    )
    arm.connect()
    try:
        with pytest.raises(faults.StaleDataError, match="no joint feedback received"):
            arm.enable()  # nothing on the other end yet
        sim = _StuckPiper(channel)
        assert wait_until(lambda: _fresh(arm))
        with pytest.raises(faults.RobotFault, match=r"joints \[1, 2, 3, 4, 5, 6\] did not report"):
            arm.enable()
        sim.stop()
    finally:
        arm.close()


def test_missing_socketcan_interface_names_it_and_the_fix(tmp_path):
    cfg = CanConfig("can7")
    with pytest.raises(faults.CanInterfaceError) as e:
        check_interface(cfg, sysfs=tmp_path)
    assert "'can7' not found" in str(e.value)
    assert "ip link set can7 up type can bitrate 1000000" in str(e.value)
    (tmp_path / "can7").mkdir()
    (tmp_path / "can7" / "operstate").write_text("down\n")
    with pytest.raises(faults.CanInterfaceError, match="is down; bring it up with: sudo ip link"):
        check_interface(cfg, sysfs=tmp_path)
    (tmp_path / "can7" / "operstate").write_text("up\n")
    check_interface(cfg, sysfs=tmp_path)


def test_piper_arms_state_layout():
    channels = {n: f"piper-{n}-{uuid.uuid4().hex[:6]}" for n in embodiment.ARMS}
    starts = {"left": (0.1, 1.0, -1.0, 0.0, 0.0, 0.0), "right": (-0.1, 1.5, -0.5, 0.0, 0.2, 0.0)}
    sims = {n: SimPiper(channels[n], start=starts[n]) for n in embodiment.ARMS}
    configs = {
        n: PiperConfig(CanConfig(c, "virtual"), feedback_timeout=0.5) for n, c in channels.items()
    }
    arms = PiperArms({n: PiperArm(n, cfg) for n, cfg in configs.items()})
    arms.connect()
    try:
        assert wait_until(lambda: all(_fresh(a) for a in arms.arms.values()))
        q = arms.joint_state()
        assert q.shape == (12,)
        np.testing.assert_allclose(q[embodiment.STATE.index("left_joint2")], 1.0, atol=1e-5)
        np.testing.assert_allclose(q[embodiment.STATE.index("right_joint5")], 0.2, atol=1e-5)
        np.testing.assert_array_equal(arms.gripper_state(), [0.0, 0.0])  # open, from feedback
        with pytest.raises(KeyError, match="unknown arm 'middle'"):
            arms.send_gripper("middle", True)
    finally:
        for s in sims.values():
            s.stop()
        arms.close()


def test_reconnect_on_the_same_channel(arm_and_sim):
    """A device check, then the run, in one process: the second arm object gets feedback."""
    arm, sim = arm_and_sim
    assert wait_until(lambda: _fresh(arm))
    arm.close()
    again = PiperArm("left", arm.config)
    again.connect()
    time.sleep(arm.config.feedback_timeout + 0.1)
    np.testing.assert_allclose(again.joints(), embodiment.PIPER_HOME, atol=1e-5)
