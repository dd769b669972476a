"""Bad tracking stops the robot within the cycle it is seen; resuming never jumps; and over
arbitrary streams every command stays within joint position/velocity and base limits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

from panovla_jax import embodiment
from panovla_jax.robot import robot_model
from panovla_jax.teleop import stream as st
from panovla_jax.teleop import synthetic
from panovla_jax.teleop.body import calibrate
from panovla_jax.teleop.controller import Phase, TeleopConfig, TeleopController
from panovla_jax.teleop.safety import SafetyConfig, SafetyMonitor

DT = embodiment.CONTROL_DT
STEP_MAX = embodiment.ARM_JOINT_VELOCITY * DT


@pytest.fixture(scope="module")
def stream():
    """Ticks (time, frames) of: calibration, ready pose, a walk with a reach, more walking."""
    rec = synthetic.generate("calibrate+ready+walk+reach+walk", seed=5, noise=0.001)
    cal = calibrate([f for f in rec.frames if f.pressed("left_controller", st.BUTTON_PRIMARY)])
    ready_end = next(b for n, _, b in rec.meta["segments"] if n == "ready")
    ticks = [
        (t, frames) for t, frames in st.RecordedSource(rec).ticks(1.0 / DT) if t >= ready_end - 0.4
    ]
    return cal, ticks


@pytest.fixture(scope="module")
def controller(stream):
    cal, _ = stream
    return TeleopController(robot_model(), calibration=cal)


def _check_command(cmd, prev_arm, prev_grip) -> None:
    a = cmd.action
    assert a.dtype == np.float32 and a.shape == (embodiment.ACTION_DIM,)
    assert np.isfinite(a).all()
    arm = a[embodiment.ACTION.arm].astype(np.float64)
    assert np.all(arm >= embodiment.ARM_JOINT_LOWER - 1e-6)
    assert np.all(arm <= embodiment.ARM_JOINT_UPPER + 1e-6)
    assert np.all(np.abs(arm - prev_arm) <= STEP_MAX + 1e-5)
    vx, vy, w = a[embodiment.ACTION.base]
    assert np.hypot(vx, vy) <= embodiment.BASE_MAX_LINEAR + 1e-5
    assert abs(w) <= embodiment.BASE_MAX_ANGULAR + 1e-5
    assert set(a[embodiment.ACTION.gripper].tolist()) <= {0.0, 1.0}
    if cmd.phase is not Phase.OPERATING:
        assert (vx, vy, w) == (0.0, 0.0, 0.0)
        np.testing.assert_allclose(arm, prev_arm, atol=1e-6)
        np.testing.assert_array_equal(a[embodiment.ACTION.gripper], prev_grip)


class Run:
    """Steps a controller tick by tick, checking every command against the previous one."""

    def __init__(self, controller: TeleopController):
        self.c = controller
        controller.reset()
        self.arm = embodiment.ARM_HOME.astype(np.float64)
        self.grip = np.zeros(2, np.float32)
        self.commands = []

    def step(self, t, frames):
        cmd = self.c.step(frames, t)
        _check_command(cmd, self.arm, self.grip)
        self.arm = cmd.action[embodiment.ACTION.arm].astype(np.float64)
        self.grip = cmd.action[embodiment.ACTION.gripper].copy()
        self.commands.append(cmd)
        return cmd


def _corrupt(kind: str, frames, previous):
    """This tick's frames with one fault of ``kind`` (``previous``: frames of earlier ticks)."""
    f = frames[-1]
    pos, quat, valid = f.position.copy(), f.orientation.copy(), f.valid.copy()
    if kind == "lost":
        valid[st.RIGHT_CONTROLLER] = False
        pos[st.RIGHT_CONTROLLER] = np.nan
    elif kind == "nan":
        pos[st.WAIST, 1] = np.nan
    elif kind == "inf":
        quat[st.HEADSET, 0] = np.inf
    elif kind == "jump":
        pos[st.LEFT_CONTROLLER] += [0.5, 0.0, 0.0]  # 0.5 m within one 11 ms sample
    elif kind == "stale":
        return [previous[-1]] * len(frames)  # a frozen sender re-sends its last sample
    elif kind == "out_of_order":
        return frames + [previous[-3]]
    return frames[:-1] + [f.replace(position=pos, orientation=quat, valid=valid)]


def _operate_until_walking(run: Run, ticks) -> int:
    """Step clean ticks until the base is driving; returns the next tick index."""
    for k, (t, frames) in enumerate(ticks):
        cmd = run.step(t, frames)
        if cmd.phase is Phase.OPERATING and abs(cmd.action[embodiment.ACTION.base][0]) > 0.2:
            return k + 1
    raise AssertionError("the stream never started walking")


@pytest.mark.parametrize("kind", ["lost", "nan", "inf", "jump", "stale", "out_of_order"])
def test_fault_holds_in_its_cycle_and_resumes_without_a_jump(controller, stream, kind):
    _, ticks = stream
    run = Run(controller)
    k = _operate_until_walking(run, ticks)
    before = run.commands[-1]
    earlier = [f for _, fs in ticks[:k] for f in fs]
    t, frames = ticks[k]
    cmd = run.step(t, _corrupt(kind, frames, earlier))  # _check_command: hold ⇒ zero, same arms
    assert cmd.phase is Phase.HOLD, cmd.status
    reason = {"nan": "nonfinite", "inf": "nonfinite"}.get(kind, kind)
    assert any(r.split(":")[0] == reason for r in cmd.status.reasons), cmd.status.reasons
    np.testing.assert_array_equal(
        cmd.action[embodiment.ACTION.arm], before.action[embodiment.ACTION.arm]
    )
    # Clean data again (the operator kept walking meanwhile): hold until re-acquired, then go.
    resumed = None
    for t, frames in ticks[k + 1 : k + 40]:
        cmd = run.step(t, frames)
        if cmd.phase is Phase.OPERATING:
            resumed = cmd
            break
    assert resumed is not None
    held_for = resumed.timestamp - ticks[k][0]
    assert held_for >= controller.config.safety.reacquire_time
    # Re-anchored: the first targets coincide with where the grippers are, the base target with
    # where the base is, and velocity limits start ramped down.
    r = resumed.retarget
    assert np.all(r.position_error < 0.015)
    np.testing.assert_allclose(r.base_target[:2], controller.base_pose[:2], atol=0.05)
    ramp = controller.config.retarget.ramp_start
    arm_step = np.abs(
        resumed.action[embodiment.ACTION.arm] - run.commands[-2].action[embodiment.ACTION.arm]
    )
    assert np.all(arm_step <= ramp * STEP_MAX + 1e-5)
    speed = np.hypot(*resumed.action[embodiment.ACTION.base][:2])
    assert speed <= ramp * controller.config.retarget.base_linear_velocity * np.sqrt(2) + 1e-5


def test_a_silent_stream_holds_once_its_newest_sample_is_too_old(controller, stream):
    _, ticks = stream
    run = Run(controller)
    k = _operate_until_walking(run, ticks)
    last_sample = ticks[k - 1][1][-1].timestamp
    for t, _ in ticks[k : k + 3]:
        cmd = run.step(t, [])
        too_old = t - last_sample > controller.config.safety.max_age
        assert (cmd.phase is Phase.HOLD) == too_old
        if too_old:
            assert "stale" in cmd.status.reasons


def test_monitor_rejects_unknown_devices_in_config():
    with pytest.raises(ValueError, match="unknown device"):
        SafetyConfig(required=("headset", "tail"))


def test_a_sample_from_the_future_is_rejected_without_poisoning_the_clock(stream):
    _, ticks = stream
    mon = SafetyMonitor(SafetyConfig(reacquire_time=0.0, reacquire_frames=1))
    t, frames = ticks[0]
    assert mon.check(frames, t).ok
    t, frames = ticks[1]
    future = frames[-1].replace(timestamp=t + 1e6)
    status = mon.check([*frames, future], t)
    assert not status.ok and "bad_timestamp" in status.reasons
    t, frames = ticks[2]
    assert mon.check(frames, t).ok  # later samples are not "out of order" behind it


def test_reacquisition_needs_a_clean_stretch(stream):
    _, ticks = stream
    mon = SafetyMonitor(SafetyConfig(reacquire_time=0.2))
    oks = [mon.check(frames, t).ok for t, frames in ticks[:12]]
    # 0.2 s at 25 Hz: ok from the 6th cycle on (the first frames start the clean run).
    assert oks[:5] == [False] * 5 and all(oks[6:])


# --- property: arbitrary streams -------------------------------------------------------------

# Clean ticks and slow (plausible) drifts of a device dominate, so the IK also runs on arbitrary
# but accepted poses; the rest are faults of every kind.
OPS = (
    ("clean",) * 4
    + ("drift",) * 6
    + ("drop", "invalid", "nonfinite", "jump", "repeat", "old", "random_pose", "stamp", "trigger")
)
_finite = hs.floats(-5.0, 5.0, allow_nan=False)


@hs.composite
def tick_ops(draw):
    op = draw(hs.sampled_from(OPS))
    dev = draw(hs.integers(0, st.N_DEVICES - 1))
    return {
        "op": op,
        "dev": dev,
        "pos": [draw(_finite) for _ in range(3)],
        "quat": [draw(hs.floats(-2.0, 2.0, allow_nan=False)) for _ in range(4)],
        "bad": draw(hs.sampled_from([np.nan, np.inf, -np.inf])),
        "shift": draw(hs.floats(-0.2, 0.2)),
        "mag": draw(hs.floats(0.05, 3.0)),
        "trigger": [draw(hs.floats(0.0, 1.0)) for _ in range(2)],
        "drift": [draw(hs.floats(-0.03, 0.03)) for _ in range(3)],
    }


def _apply(op, frames, history, drift):
    """This tick's frames after ``op``; ``drift`` [6, 3] persists across ticks (mutated)."""
    if op["op"] == "drift":
        drift[op["dev"]] += op["drift"]  # ≤ 3 cm per tick: below every plausible-speed limit
    frames = [f.replace(position=f.position + drift) for f in frames]
    if op["op"] in ("clean", "drift") or not frames:
        return frames
    if op["op"] == "drop":
        return []
    if op["op"] == "repeat":
        return frames + [history[-1]] if history else frames
    if op["op"] == "old":
        return frames + [history[-min(len(history), 7)]] if history else frames
    f = frames[-1]
    pos, quat, valid = f.position.copy(), f.orientation.copy(), f.valid.copy()
    trig, t, d = f.trigger.copy(), f.timestamp, op["dev"]
    if op["op"] == "invalid":
        valid[d] = False
    elif op["op"] == "nonfinite":
        pos[d, 0] = op["bad"]
    elif op["op"] == "jump":
        pos[d] += op["mag"]
    elif op["op"] == "random_pose":
        pos[d] = op["pos"]
        quat[d] = op["quat"]
    elif op["op"] == "stamp":
        t = t + op["shift"]
    elif op["op"] == "trigger":
        trig = np.array(op["trigger"])
    g = st.make_frame(t, f.seq, pos, quat, valid, trig, f.buttons)
    return frames[:-1] + [g]


@pytest.fixture(scope="module")
def quick_controller(stream):
    """Re-acquires after one clean cycle, so arbitrary streams also exercise many resumptions."""
    cal, _ = stream
    config = TeleopConfig(safety=SafetyConfig(reacquire_time=0.0, reacquire_frames=1))
    return TeleopController(robot_model(), config, calibration=cal)


@settings(
    max_examples=30,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(ops=hs.lists(tick_ops(), min_size=10, max_size=45))
def test_every_command_within_limits_on_arbitrary_streams(quick_controller, stream, ops):
    _, ticks = stream
    run = Run(quick_controller)
    history: list[st.TrackerFrame] = []
    drift = np.zeros((st.N_DEVICES, 3))
    clean = 8  # start engaged, in the ready pose
    for t, frames in ticks[:clean]:
        run.step(t, frames)
        history.extend(frames)
    for op, (t, frames) in zip(ops, ticks[clean:]):
        sent = _apply(op, list(frames), history, drift)
        run.step(t, sent)  # _check_command asserts the limits on every command
        history.extend(sent)
