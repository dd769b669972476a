"""RANGER MINI 3 base driver against a simulated base on python-can's virtual bus."""

import math
import time
import uuid

import can
import numpy as np
import pytest

from panovla_jax import embodiment
from panovla_jax.robot import faults
from panovla_jax.robot.can_bus import CanConfig
from panovla_jax.robot.ranger import (
    MODE_DUAL_ACKERMANN,
    MODE_PARALLEL,
    MODE_PARK,
    MODE_SPIN,
    RangerBase,
    RangerConfig,
    encode_motion,
    motion_to_twist,
    twist_to_motion,
)
from panovla_jax.robot.wheels import BaseMode
from tests.robot_sim_devices import SimRanger, wait_until


@pytest.fixture
def base_and_sim():
    channel = f"ranger-{uuid.uuid4().hex[:8]}"
    sim = SimRanger(channel)
    # A wider feedback bound than the real base needs: the simulator shares 2 loaded cores.
    base = RangerBase(RangerConfig(CanConfig(channel, interface="virtual"), feedback_timeout=0.5))
    base.connect()
    yield base, sim
    base.close()
    sim.stop()


def _drive(base, twist, seconds):
    """Command ``twist`` at 25 Hz for about ``seconds``; returns the wall time it took."""
    t0 = time.monotonic()
    for _ in range(int(round(seconds / embodiment.CONTROL_DT))):
        base.send_velocity(*twist)
        time.sleep(embodiment.CONTROL_DT)
    return time.monotonic() - t0


@pytest.mark.parametrize(
    "twist, mode",
    [
        ((0.3, 0.0, 0.0), MODE_DUAL_ACKERMANN),
        ((0.0, 0.3, 0.0), MODE_PARALLEL),
        ((0.0, 0.0, 0.8), MODE_SPIN),
    ],  # fmt: skip
)
def test_mode_selection_command_and_odometry(base_and_sim, twist, mode):
    base, sim = base_and_sim
    assert wait_until(lambda: sim.can_control)  # 0x421 put the base under CAN control
    assert wait_until(lambda: _pose_ok(base))
    base.reset_odometry()
    elapsed = _drive(base, twist, 1.0)
    assert sim.mode == mode
    # The frames carry the vendor's encoding of the mode's twist.
    _, cmd = sim.last_command()
    assert cmd == pytest.approx(twist_to_motion(base._mode, twist), abs=1e-3)
    pose = base.pose()
    # The base moved for the commanded time, less the mode change and the feedback delay.
    expected = np.array(twist) * elapsed
    np.testing.assert_allclose(pose, expected, atol=0.2 * max(np.abs(expected)) + 0.02)


def _pose_ok(base):
    try:
        base.pose()
        return True
    except faults.StaleDataError:
        return False


def test_watchdog_zeroes_the_twist(base_and_sim):
    base, sim = base_and_sim
    assert wait_until(lambda: _pose_ok(base))
    _drive(base, (0.5, 0.0, 0.0), 0.5)
    assert sim.last_command()[1][0] == pytest.approx(0.5)
    t_last = time.monotonic()  # the controller stops sending here
    assert wait_until(lambda: sim.last_command()[1] == (0.0, 0.0, 0.0, 0.0), timeout=1.0)
    t_zero = sim.last_command()[0]
    # 3 control periods + a send period + scheduling slack, well before the firmware's own stop.
    assert t_zero - t_last < base.config.watchdog + 0.1
    assert base.watchdog_trips == 1
    time.sleep(0.1)
    assert all(c == (0.0, 0.0, 0.0, 0.0) for t, c in sim.commands if t > t_zero)
    _drive(base, (0.5, 0.0, 0.0), 0.2)  # a fresh command resumes
    assert sim.last_command()[1][0] == pytest.approx(0.5)


def test_estop_latches_until_cleared(base_and_sim):
    base, sim = base_and_sim
    _drive(base, (0.4, 0.0, 0.0), 0.4)
    base.estop()
    assert sim.mode == MODE_PARK or wait_until(lambda: sim.mode == MODE_PARK)
    with pytest.raises(faults.EStopError, match="E-stop latched"):
        base.send_velocity(0.4, 0.0, 0.0)
    time.sleep(0.1)
    assert sim.last_command()[1] == (0.0, 0.0, 0.0, 0.0)
    base.clear_estop()
    _drive(base, (0.4, 0.0, 0.0), 0.6)
    assert sim.mode == MODE_DUAL_ACKERMANN and sim.last_command()[1][0] == pytest.approx(0.4)
    sim.vehicle_state = 1  # the base's own E-stop button
    assert wait_until(lambda: base.estop_reason is not None)
    with pytest.raises(faults.EStopError, match="E-stop pressed"):
        base.send_velocity(0.1, 0.0, 0.0)
    with pytest.raises(faults.EStopError, match="still pressed"):
        base.clear_estop()


def test_out_of_range_refused(base_and_sim):
    base, sim = base_and_sim
    with pytest.raises(faults.CommandRangeError, match="exceeds the base limits"):
        base.send_velocity(2.0, 0.0, 0.0)
    with pytest.raises(faults.CommandRangeError, match="not finite"):
        base.send_velocity(0.0, float("nan"), 0.0)
    time.sleep(0.1)
    assert all(c == (0.0, 0.0, 0.0, 0.0) for _, c in sim.commands)


def test_bus_loss(base_and_sim):
    base, sim = base_and_sim
    _drive(base, (0.2, 0.0, 0.0), 0.3)
    sim.stop()  # the base falls silent
    time.sleep(base.config.feedback_timeout + 0.1)
    with pytest.raises(faults.StaleDataError, match=r"0x221\) is .* old"):
        base.pose()
    base.bus.shutdown()  # the adapter is unplugged
    assert wait_until(lambda: base.bus_error is not None)
    with pytest.raises(faults.BusLostError, match="bus lost"):
        base.send_velocity(0.1, 0.0, 0.0)


@pytest.mark.parametrize(
    "mode, twist",
    [
        (BaseMode.ACKERMANN, (0.6, 0.0, 0.5)),
        (BaseMode.ACKERMANN, (-0.6, 0.0, 0.5)),
        (BaseMode.CRAB, (0.3, 0.4, 0.0)),
        (BaseMode.CRAB, (-0.3, 0.4, 0.0)),
        (BaseMode.SPIN, (0.0, 0.0, -1.2)),
    ],  # fmt: skip
)
def test_command_encoding_round_trips_through_the_odometry_model(mode, twist):
    code = {BaseMode.ACKERMANN: MODE_DUAL_ACKERMANN, BaseMode.CRAB: MODE_PARALLEL,
            BaseMode.SPIN: MODE_SPIN}[mode]  # fmt: skip
    linear, angular, lateral, steer = twist_to_motion(mode, twist)
    np.testing.assert_allclose(motion_to_twist(code, linear, angular, lateral, steer), twist,
                               atol=1e-9)  # fmt: skip
    if mode is BaseMode.ACKERMANN:  # inner wheel angle, + for a left turn
        radius = abs(twist[0] / twist[2])
        inner = math.atan((embodiment.BASE_WHEELBASE / 2) / (radius - embodiment.BASE_TRACK / 2))
        assert steer == pytest.approx(math.copysign(inner, twist[0] * twist[2]))


def test_close_leaves_the_base_stopped(base_and_sim):
    base, sim = base_and_sim
    _drive(base, (0.4, 0.0, 0.0), 0.3)
    base.close()
    time.sleep(0.05)
    assert sim.last_command()[1] == (0.0, 0.0, 0.0, 0.0)
    with pytest.raises(faults.BusLostError, match="not connected"):
        base.send_velocity(0.1, 0.0, 0.0)


def test_frames_read_late_are_integrated_over_their_own_timestamps():
    """A receive thread that waited for a CPU reads queued 0x221 frames in a burst: each is
    integrated over its own timestamp's interval, not the burst's (near zero)."""
    base = RangerBase(RangerConfig(CanConfig("unused", interface="virtual")), clock=lambda: 5.0)
    base.reported_mode = MODE_DUAL_ACKERMANN
    motion = encode_motion(0.5, 0.0, 0.0, 0.0)  # 0.5 m/s straight ahead
    for k in range(26):  # 25 intervals of 20 ms, all read at the same instant
        base._on_frame(can.Message(arbitration_id=0x221, data=motion, timestamp=100.0 + 0.02 * k))
    np.testing.assert_allclose(base.pose(), [0.25, 0.0, 0.0], atol=1e-6)
