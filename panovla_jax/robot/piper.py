"""The two AgileX PIPER arms, driven through the vendor's Python SDK (``piper_sdk``).

Each arm has its own CAN interface. The SDK (``C_PiperInterface_V2``) opens the bus with
python-can, runs a reader thread that decodes the arm's feedback frames, and encodes commands;
this module adds what the robot needs around it:

- enable / disable: CAN command mode + MOVE J (frame 0x151), all motors on or off (0x471), the
  gripper enabled (0x159), waiting until the six drivers report enabled (0x261..0x266, bit 6);
- joint position targets (0x155..0x157, 0.001° units) and gripper commands (0x159, 0.001 mm)
  sent once per control period (25 Hz); MOVE J is re-asserted with every command, as the
  vendor's control demos do, so an arm that fell back to standby picks the command up again;
- limits before sending: a target outside the embodiment's joint ranges, or not finite, is
  refused (:class:`CommandRangeError`, nothing sent); inside them it is clipped to the arm
  firmware's own ranges (the SDK's table, :data:`FIRMWARE_JOINT_RANGES`, which is narrower for
  joint 3, 4 and 6);
- feedback: joint angles (0x2A5..0x2A7) and the gripper opening (0x2A8) into the 17-D state;
  feedback older than ``feedback_timeout`` (the arm sends at ~200 Hz) means the bus or the arm
  is gone: reads and commands then raise :class:`StaleDataError` instead of acting on it.

Gripper state in the 17-D state follows the simulator's convention (the gripper command
currently applied, 1 = closed); before the first command it is read from the measured opening.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

from panovla_jax import embodiment
from panovla_jax.robot.can_bus import CanConfig, check_interface
from panovla_jax.robot.faults import (
    CanInterfaceError,
    CommandRangeError,
    RobotFault,
    StaleDataError,
)

# Joint ranges (rad) the PIPER firmware accepts, from the SDK's JointCtrl documentation.
FIRMWARE_JOINT_RANGES = (
    (-2.6179, 2.6179),
    (0.0, 3.14),
    (-2.967, 0.0),
    (-1.745, 1.745),
    (-1.22, 1.22),
    (-2.09439, 2.09439),
)
GRIPPER_STROKE = 0.07  # m, full opening (the SDK's gripper_range parameter)
MDEG_PER_RAD = 180_000.0 / math.pi  # SDK joint unit: 0.001 degree
UM_PER_M = 1_000_000.0  # SDK gripper unit: 0.001 mm
_CAN_COMMAND_MODE = 0x01  # MotionCtrl_2 ctrl_mode: commands come over CAN
_MOVE_J = 0x01  # MotionCtrl_2 move_mode: joint-space moves
_POSITION_VELOCITY = 0x00  # MotionCtrl_2 is_mit_mode: position-velocity control
_ALL_MOTORS = 7
_GRIPPER_ENABLE, _GRIPPER_DISABLE = 0x01, 0x00
_ESTOP, _RESUME = 0x01, 0x02

_LOWER = np.array([r[0] for r in FIRMWARE_JOINT_RANGES])
_UPPER = np.array([r[1] for r in FIRMWARE_JOINT_RANGES])
_EMB_LOWER = np.array([r[0] for r in embodiment.PIPER_JOINT_RANGES])
_EMB_UPPER = np.array([r[1] for r in embodiment.PIPER_JOINT_RANGES])


@dataclasses.dataclass(frozen=True)
class PiperConfig:
    """One PIPER arm."""

    can: CanConfig  # the arm's CAN interface
    speed_percent: int = 50  # MOVE J speed, % of the firmware's maximum joint speed
    gripper_open: float = GRIPPER_STROKE  # m, opening commanded for "open" (0)
    gripper_closed: float = 0.0  # m, opening commanded for "closed" (1)
    gripper_effort: float = 1.0  # N·m gripping torque (the SDK takes 0..5)
    feedback_timeout: float = 0.1  # s; the arm reports at ~200 Hz, so ~20 frames missed
    enable_timeout: float = 2.0  # s to wait for the six drivers to report enabled


def _sdk_factory(channel: str):
    try:
        from piper_sdk import C_PiperInterface_V2
    except ImportError as e:
        raise CanInterfaceError(
            f"the PIPER SDK is not installed ({e}); install the 'robot' extra (piper-sdk)"
        ) from None
    return C_PiperInterface_V2(
        can_name=channel,
        judge_flag=False,  # the interface is checked by can_bus.check_interface, with a hint
        can_auto_init=False,  # the bus is created below, on the configured interface
        start_sdk_joint_limit=False,  # limits are enforced here, before the SDK sees a target
        start_sdk_gripper_limit=False,
    )


class PiperArm:
    """One arm over the SDK; see the module docstring."""

    def __init__(
        self,
        name: str,
        config: PiperConfig,
        *,
        sdk_factory: Callable[[str], object] = _sdk_factory,
        clock: Callable[[], float] = time.time,  # the clock of CAN frame timestamps
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.name = name
        self.config = config
        self._sdk_factory = sdk_factory
        self._clock = clock
        self._sleep = sleep
        self._sdk = None
        self.gripper_command: float | None = None  # last commanded state (1 = closed)

    # -- connection -----------------------------------------------------------------------
    def connect(self) -> None:
        cfg = self.config.can
        check_interface(cfg)
        sdk = self._sdk_factory(cfg.channel)
        if sdk.get_connect_status():  # the SDK's one connection for this channel, reused
            self._sdk = sdk
            return
        try:
            sdk.CreateCanBus(
                cfg.channel, bustype=cfg.interface, expected_bitrate=cfg.bitrate, judge_flag=False
            )
            sdk.ConnectPort(can_init=False, piper_init=False, start_thread=True)
        except (ConnectionError, OSError, ValueError) as e:
            raise CanInterfaceError(
                f"{self.name} arm: cannot open CAN interface {cfg.channel!r} ({cfg.interface}): {e}"
            ) from None
        self._sdk = sdk

    @property
    def sdk(self):
        if self._sdk is None:
            raise RobotFault(f"{self.name} arm: not connected (call connect() first)")
        return self._sdk

    def close(self) -> None:
        """Stop using the arm. The SDK's connection stays open for the process: the SDK keeps
        one instance per channel whose reader thread cannot be restarted after a disconnect,
        so a later :meth:`connect` on the same channel reuses it instead."""
        self._sdk = None

    # -- enable / disable -----------------------------------------------------------------
    def _assert_mode(self) -> None:
        self.sdk.MotionCtrl_2(
            _CAN_COMMAND_MODE, _MOVE_J, int(self.config.speed_percent), _POSITION_VELOCITY
        )

    def enabled(self) -> list[bool]:
        """Enable flag of each of the six joint drivers, from their low-speed feedback."""
        return [bool(v) for v in self.sdk.GetArmEnableStatus()]

    def enable(self) -> None:
        """Power the motors in CAN/MOVE J mode; raises unless all six report enabled in time."""
        deadline = self._clock() + self.config.enable_timeout
        while True:  # the first feedback frames may still be on their way after connect()
            try:
                self.joints()
                self.gripper_opening()
                break
            except StaleDataError:
                if self._clock() > deadline:
                    raise
                self._sleep(0.01)
        while True:
            self.sdk.EnableArm(_ALL_MOTORS)
            self._assert_mode()
            self._gripper_frame(self._opening_for(self._current_gripper()), _GRIPPER_ENABLE)
            if all(self.enabled()):
                return
            if self._clock() > deadline:
                off = [i + 1 for i, on in enumerate(self.enabled()) if not on]
                raise RobotFault(
                    f"{self.name} arm on {self.config.can.channel!r}: joints {off} did not "
                    f"report enabled within {self.config.enable_timeout:.1f} s (power? E-stop?)"
                )
            self._sleep(0.02)

    def disable(self) -> None:
        """Motors off (the arm goes limp: support it first) and the gripper disabled."""
        self.sdk.DisableArm(_ALL_MOTORS)
        self._gripper_frame(0.0, _GRIPPER_DISABLE)

    def estop(self) -> None:
        """The arm's quick stop (it brakes and holds); :meth:`resume` releases it."""
        self.sdk.EmergencyStop(_ESTOP)

    def resume(self) -> None:
        self.sdk.EmergencyStop(_RESUME)

    # -- feedback -------------------------------------------------------------------------
    def _fresh(self, stamp: float, what: str) -> None:
        if not float(stamp) > 0.0:  # the SDK's stamps start at 0 until a frame arrives
            raise StaleDataError(
                f"{self.name} arm on {self.config.can.channel!r}: no {what} feedback received "
                "(is the arm powered and wired to this interface?)"
            )
        age = self._clock() - float(stamp)
        if not (age <= self.config.feedback_timeout):
            raise StaleDataError(
                f"{self.name} arm on {self.config.can.channel!r}: {what} feedback is "
                f"{age:.3f} s old (bound {self.config.feedback_timeout:.3f} s): bus or arm lost"
            )

    def joints(self) -> np.ndarray:
        """Measured joint angles [6] (rad), joint1..joint6."""
        msg = self.sdk.GetArmJointMsgs()
        self._fresh(msg.time_stamp, "joint")
        s = msg.joint_state
        raw = [s.joint_1, s.joint_2, s.joint_3, s.joint_4, s.joint_5, s.joint_6]
        return np.array(raw, np.float64) / MDEG_PER_RAD

    def gripper_opening(self) -> float:
        """Measured gripper opening (m)."""
        msg = self.sdk.GetArmGripperMsgs()
        self._fresh(msg.time_stamp, "gripper")
        return float(msg.gripper_state.grippers_angle) / UM_PER_M

    def _current_gripper(self) -> float:
        if self.gripper_command is not None:
            return self.gripper_command
        return float(self.gripper_opening() < 0.5 * GRIPPER_STROKE)

    def gripper_state(self) -> float:
        """The state's gripper value: the command applied (1 = closed), else the measurement."""
        return self._current_gripper()

    # -- commands -------------------------------------------------------------------------
    def _opening_for(self, closed: float) -> float:
        cfg = self.config
        return cfg.gripper_closed if closed >= 0.5 else cfg.gripper_open

    def _gripper_frame(self, opening: float, code: int) -> None:
        opening = min(max(opening, 0.0), GRIPPER_STROKE)
        effort = int(round(min(max(self.config.gripper_effort, 0.0), 5.0) * 1000))
        self.sdk.GripperCtrl(int(round(opening * UM_PER_M)), effort, code, 0)

    def check_targets(self, targets) -> np.ndarray:
        """Targets [6] (rad) checked against the embodiment, clipped to the firmware ranges."""
        q = np.asarray(targets, np.float64)
        where = f"{self.name} arm on {self.config.can.channel!r}"
        if q.shape != (embodiment.JOINTS_PER_ARM,):
            raise CommandRangeError(f"{where}: joint targets must have shape (6,), got {q.shape}")
        bad = ~np.isfinite(q) | (q < _EMB_LOWER - 1e-6) | (q > _EMB_UPPER + 1e-6)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise CommandRangeError(
                f"{where}: joint{i + 1} target {float(q[i])!r} rad is outside "
                f"[{_EMB_LOWER[i]}, {_EMB_UPPER[i]}]; nothing sent"
            )
        return np.clip(q, _LOWER, _UPPER)

    def send_joint_targets(self, targets) -> None:
        q = self.check_targets(targets)
        self.joints()  # refuses to command an arm whose feedback has stopped
        self._assert_mode()
        self.sdk.JointCtrl(*(int(round(v * MDEG_PER_RAD)) for v in q))

    def send_gripper(self, closed: bool) -> None:
        self.joints()
        self.gripper_command = 1.0 if closed else 0.0
        self._gripper_frame(self._opening_for(self.gripper_command), _GRIPPER_ENABLE)

    def hold(self) -> None:
        """Command the measured joint angles, so the arm stops where it is."""
        q = self.joints()
        self._assert_mode()
        self.sdk.JointCtrl(*(int(round(v * MDEG_PER_RAD)) for v in np.clip(q, _LOWER, _UPPER)))


class PiperArms:
    """Both arms as the serving layer's ``ArmDriver``, plus their part of the 17-D state."""

    def __init__(self, arms: dict[str, PiperArm]):
        missing = set(embodiment.ARMS) - set(arms)
        if missing:
            raise ValueError(f"PIPER arms missing: {sorted(missing)}; need {embodiment.ARMS}")
        self.arms = {name: arms[name] for name in embodiment.ARMS}

    def _arm(self, arm: str) -> PiperArm:
        try:
            return self.arms[arm]
        except KeyError:
            raise KeyError(f"unknown arm {arm!r}; known: {', '.join(embodiment.ARMS)}") from None

    def connect(self) -> None:
        for a in self.arms.values():
            a.connect()

    def enable(self) -> None:
        for a in self.arms.values():
            a.enable()

    def disable(self) -> None:
        for a in self.arms.values():
            a.disable()

    def hold(self) -> None:
        for a in self.arms.values():
            a.hold()

    def close(self) -> None:
        for a in self.arms.values():
            a.close()

    # ArmDriver
    def send_joint_targets(self, arm: str, targets: np.ndarray) -> None:
        self._arm(arm).send_joint_targets(targets)

    def send_gripper(self, arm: str, closed: bool) -> None:
        self._arm(arm).send_gripper(closed)

    # state parts
    def joint_state(self) -> np.ndarray:
        """[12] rad, left joint1..6 then right joint1..6 (``embodiment.STATE.arm``)."""
        return np.concatenate([self.arms[n].joints() for n in embodiment.ARMS])

    def gripper_state(self) -> np.ndarray:
        """[2] (left, right), 1 = closed (``embodiment.STATE.gripper``)."""
        return np.array([self.arms[n].gripper_state() for n in embodiment.ARMS])
