"""The AgileX RANGER MINI 3 base over python-can, speaking the vendor's CAN protocol (V2).

Protocol facts are from AgileX's public ``ugv_sdk`` (``src/protocol_v2/agilex_protocol_v2.h``,
``agilex_msg_parser_v2.c``, ``include/ugv_sdk/details/robot_base/ranger_base.hpp``) and its ROS 2
driver ``ranger_ros2`` (``ranger_base/src/ranger_messenger.cpp``); numbers are big-endian
two's-complement, 8-byte frames, 1 Mbit/s:

=========  ====================================================================================
0x421      control mode: byte 0 = 0x01 puts the base under CAN command
0x141      set motion mode: byte 0 = 0 dual Ackermann, 1 parallel (crab), 2 spin, 3 park
0x111      motion command: int16 linear (0.001 m/s), angular (0.001 rad/s), lateral
           (0.001 m/s), steering angle (0.001 rad); the firmware wants it at ≥ 50 Hz
0x211      system state: vehicle state (0 normal, 1 E-stop, 2 exception), control mode,
           battery (0.1 V), error code
0x221      motion state: the same four fields as 0x111, as measured
0x291      motion-mode state: current mode, mode change in progress
=========  ====================================================================================

What each mode takes (as in the vendor's ROS 2 driver): dual Ackermann the forward speed and
the *inner* front wheel's steer angle, signed + for a left turn (δ_i = atan((L/2)/(R − T/2)));
parallel the speed along one steer angle shared by all wheels; spin the yaw rate. The mode and
the executable twist come from the project's cost-driven selector
(``teleop.base_modes.ModeSelector``, kinematics in ``robot.wheels``), not the vendor's rule.
In parallel mode the steer is atan2(v_y, v_x) folded into ±π/2 with the speed's sign carrying
the direction, so that the vendor's odometry model (velocity = v·(cos δ, sin δ)) holds; the
vendor's ROS 2 driver instead negates the steer when reversing, a convention to check on the
real base (see the README).

Safety: a sender thread re-sends the latest command at ``send_hz``; if ``send_velocity`` has not
been called for ``watchdog`` seconds it sends zero twist (and counts a watchdog trip), so the
base never keeps moving on a stale command. While a mode change is in progress it sends zero.
:meth:`RangerBase.estop` latches zero twist and park mode until :meth:`RangerBase.clear_estop`;
the base's own E-stop (vehicle state 1) latches it too. A reader thread decodes feedback and
integrates odometry; a send or receive error marks the bus lost, after which every command
raises :class:`BusLostError`.

Odometry (x, y, θ) is relative to the pose at the last :meth:`RangerBase.reset_odometry` (the
episode start), integrated from the measured motion state (0x221) with the kinematics of the
mode the base reports, as the vendor's driver does.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import threading
import time
from collections.abc import Callable

import can
import numpy as np

from panovla_jax import embodiment
from panovla_jax.robot.can_bus import CanConfig, open_bus
from panovla_jax.robot.faults import BusLostError, CommandRangeError, EStopError, StaleDataError
from panovla_jax.robot.wheels import BaseMode
from panovla_jax.teleop.base_modes import ModeConfig, ModeSelector

MOTION_COMMAND_ID = 0x111
SET_MOTION_MODE_ID = 0x141
CTRL_MODE_CONFIG_ID = 0x421
SYSTEM_STATE_ID = 0x211
MOTION_STATE_ID = 0x221
MOTION_MODE_STATE_ID = 0x291

CONTROL_MODE_CAN = 0x01
VEHICLE_NORMAL, VEHICLE_ESTOP, VEHICLE_EXCEPTION = 0x00, 0x01, 0x02
MODE_DUAL_ACKERMANN, MODE_PARALLEL, MODE_SPIN, MODE_PARK = 0, 1, 2, 3
MODE_CODE = {BaseMode.ACKERMANN: MODE_DUAL_ACKERMANN, BaseMode.CRAB: MODE_PARALLEL,
             BaseMode.SPIN: MODE_SPIN}  # fmt: skip
_MOTION = struct.Struct(">hhhh")
_HALF_L = embodiment.BASE_WHEELBASE / 2
_HALF_T = embodiment.BASE_TRACK / 2


@dataclasses.dataclass(frozen=True)
class RangerConfig:
    """The base's CAN link and safety timing."""

    can: CanConfig  # the base's CAN interface
    send_hz: float = 50.0  # motion-command rate (the firmware needs ≥ 50 Hz)
    watchdog: float = 3 * embodiment.CONTROL_DT  # s without a command → zero twist
    feedback_timeout: float = 0.25  # s without motion-state feedback → odometry is stale
    mode_settle: float = 0.3  # s of zero twist after a mode change if the base has not
    #                          reported the new mode (0x291) by then
    modes: ModeConfig = ModeConfig()  # the cost-driven mode selector's parameters


def encode_motion(linear: float, angular: float, lateral: float, steer: float) -> bytes:
    """A 0x111 / 0x221 payload; values in m/s, rad/s, m/s, rad."""
    vals = []
    for v in (linear, angular, lateral, steer):
        n = int(round(v * 1000.0))
        vals.append(max(-32768, min(32767, n)))
    return _MOTION.pack(*vals)


def decode_motion(data: bytes) -> tuple[float, float, float, float]:
    return tuple(v / 1000.0 for v in _MOTION.unpack(bytes(data[:8])))


def twist_to_motion(mode: BaseMode, twist) -> tuple[float, float, float, float]:
    """(linear, angular, lateral, steer) of a 0x111 frame for a twist ``mode`` can execute."""
    vx, vy, omega = (float(v) for v in twist)
    if mode is BaseMode.SPIN:
        return 0.0, omega, 0.0, 0.0
    if mode is BaseMode.CRAB:
        if math.hypot(vx, vy) < 1e-9:
            return 0.0, 0.0, 0.0, 0.0
        steer = math.atan2(vy, vx)
        if steer > math.pi / 2:
            steer -= math.pi
        elif steer < -math.pi / 2:
            steer += math.pi
        steer = max(-embodiment.BASE_MAX_STEER_CRAB, min(embodiment.BASE_MAX_STEER_CRAB, steer))
        return vx * math.cos(steer) + vy * math.sin(steer), 0.0, 0.0, steer
    if mode is BaseMode.ACKERMANN:
        if abs(omega) < 1e-9 or abs(vx) < 1e-9:
            return vx, 0.0, 0.0, 0.0
        radius = abs(vx / omega)
        inner = math.atan(_HALF_L / (radius - _HALF_T)) if radius > _HALF_T else math.pi / 2
        inner = min(inner, embodiment.BASE_MAX_STEER_ACKERMANN)
        return vx, 0.0, 0.0, math.copysign(inner, omega * vx)
    raise ValueError(f"unknown base mode {mode!r}")


def motion_to_twist(mode_code: int, linear, angular, lateral, steer) -> tuple[float, float, float]:
    """Body twist (v_x, v_y, ω) from a measured motion state in the base's reported mode."""
    del lateral  # only the V1 side-slip mode uses it; the MINI 3 has no such mode
    if mode_code == MODE_SPIN:
        return 0.0, 0.0, angular
    if mode_code == MODE_PARALLEL:
        return linear * math.cos(steer), linear * math.sin(steer), 0.0
    if mode_code == MODE_DUAL_ACKERMANN:
        if abs(steer) < 1e-6:
            return linear, 0.0, 0.0
        radius = _HALF_T + _HALF_L / math.tan(abs(steer))  # ICR to base centre
        return linear, 0.0, math.copysign(1.0, steer) * linear / radius
    return 0.0, 0.0, 0.0  # park


class RangerBase:
    """The base as the serving layer's ``BaseDriver``; see the module docstring."""

    def __init__(
        self,
        config: RangerConfig,
        *,
        bus_factory: Callable[[CanConfig], can.BusABC] = open_bus,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.config = config
        self._bus_factory = bus_factory
        self._clock = clock
        self.selector = ModeSelector(config.modes)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.bus: can.BusABC | None = None
        # command side
        self._twist = np.zeros(3)  # executed twist of the latest command
        self._mode: BaseMode = self.selector.mode  # mode of the latest command
        self._last_command: float | None = None
        self._mode_sent: int | None = None
        self._mode_sent_at = 0.0
        self.watchdog_trips = 0
        self._watchdog_tripped = False
        self.estop_reason: str | None = None
        self.bus_error: str | None = None
        self.frames_sent = 0
        # feedback side
        self.vehicle_state: int | None = None
        self.reported_mode: int | None = None
        self.mode_changing = False
        self.motion_state: tuple[float, float, float, float] | None = None
        self._motion_stamp: float | None = None  # our clock at the last 0x221 (staleness)
        self._motion_frame_time: float | None = None  # that frame's own timestamp, if it has one
        self._pose = np.zeros(3)

    # -- connection -----------------------------------------------------------------------
    def connect(self) -> None:
        self.bus = self._bus_factory(self.config.can)
        self._stop.clear()
        self._send(CTRL_MODE_CONFIG_ID, bytes([CONTROL_MODE_CAN]) + bytes(7))
        for target in (self._reader, self._sender):
            t = threading.Thread(target=target, daemon=True, name=f"ranger-{target.__name__}")
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        """Zero twist, stop the threads, release the bus."""
        if self.bus is None:
            return
        with self._lock:  # the sender's last frames are zero from here on
            self._twist = np.zeros(3)
            self._last_command = None
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self._threads.clear()
        try:
            if self.bus_error is None:
                self._send(MOTION_COMMAND_ID, encode_motion(0, 0, 0, 0))
        except BusLostError:
            pass
        self.bus.shutdown()
        self.bus = None

    def _where(self) -> str:
        return f"RANGER base on {self.config.can.channel!r}"

    def _send(self, arbitration_id: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            self.bus.send(msg, timeout=0.05)
        except (can.CanError, OSError, AttributeError) as e:
            self.bus_error = f"send of 0x{arbitration_id:03X} failed: {e}"
            raise BusLostError(f"{self._where()}: {self.bus_error}") from None
        self.frames_sent += 1

    # -- commands -------------------------------------------------------------------------
    def _check_usable(self) -> None:
        if self.bus is None:
            raise BusLostError(f"{self._where()}: not connected (call connect() first)")
        if self.bus_error is not None:
            raise BusLostError(f"{self._where()}: bus lost ({self.bus_error})")
        if self.estop_reason is not None:
            raise EStopError(f"{self._where()}: E-stop latched ({self.estop_reason})")

    def send_velocity(self, v_x: float, v_y: float, omega: float) -> None:
        """Command a robot-frame twist (m/s, m/s, rad/s) for the next control period."""
        twist = np.array([v_x, v_y, omega], np.float64)
        if not np.isfinite(twist).all():
            raise CommandRangeError(f"{self._where()}: twist {twist.tolist()} is not finite")
        lin, ang = math.hypot(v_x, v_y), abs(omega)
        if lin > embodiment.BASE_MAX_LINEAR + 1e-6 or ang > embodiment.BASE_MAX_ANGULAR + 1e-6:
            raise CommandRangeError(
                f"{self._where()}: twist {twist.tolist()} exceeds the base limits "
                f"(|v| ≤ {embodiment.BASE_MAX_LINEAR} m/s, |ω| ≤ {embodiment.BASE_MAX_ANGULAR} "
                "rad/s); nothing sent"
            )
        with self._lock:
            self._check_usable()
            now = self._clock()
            cmd = self.selector.step(twist, now)
            self._mode, self._twist = cmd.mode, np.asarray(cmd.twist, np.float64)
            self._last_command = now
            self._watchdog_tripped = False

    def stop(self) -> None:
        """Zero twist now (the safe stop); the next command resumes motion."""
        with self._lock:
            self._twist = np.zeros(3)
            self.selector.hold()
            self._last_command = None
        if self.bus is not None and self.bus_error is None:
            self._send(MOTION_COMMAND_ID, encode_motion(0, 0, 0, 0))

    def estop(self, reason: str = "software E-stop") -> None:
        """Latch zero twist and park mode; commands raise :class:`EStopError` until cleared."""
        with self._lock:
            self.estop_reason = reason
            self._twist = np.zeros(3)
            self._last_command = None
        if self.bus is not None and self.bus_error is None:
            self._send(MOTION_COMMAND_ID, encode_motion(0, 0, 0, 0))
            self._send(SET_MOTION_MODE_ID, bytes([MODE_PARK]) + bytes(7))
            self._mode_sent = MODE_PARK

    def clear_estop(self) -> None:
        """Release a software E-stop (refused while the base reports its own E-stop)."""
        with self._lock:
            if self.vehicle_state == VEHICLE_ESTOP:
                raise EStopError(f"{self._where()}: the base's E-stop button is still pressed")
            self.estop_reason = None
            self.selector.reset()

    @property
    def watchdog_active(self) -> bool:
        return self._watchdog_tripped

    def _sender(self) -> None:
        period = 1.0 / self.config.send_hz
        next_t = self._clock()
        while not self._stop.is_set():
            try:
                self._send_once()
            except BusLostError:
                return
            next_t += period
            delay = next_t - self._clock()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = self._clock()

    def _send_once(self) -> None:
        with self._lock:
            now = self._clock()
            if self.estop_reason is not None:
                frame = encode_motion(0, 0, 0, 0)
                mode_code = None
            else:
                fresh = (
                    self._last_command is not None
                    and now - self._last_command <= self.config.watchdog
                )
                if not fresh and self._last_command is not None and not self._watchdog_tripped:
                    self._watchdog_tripped = True
                    self.watchdog_trips += 1
                    self.selector.hold()
                twist = self._twist if fresh else np.zeros(3)
                mode_code = MODE_CODE[self._mode]
                if mode_code != self._mode_sent:
                    self._mode_sent, self._mode_sent_at = mode_code, now
                    self.mode_changing = True
                settled = (
                    self.reported_mode == mode_code and not self.mode_changing
                ) or now - self._mode_sent_at >= self.config.mode_settle
                if not settled:
                    twist = np.zeros(3)
                frame = encode_motion(*twist_to_motion(self._mode, twist))
        if mode_code is not None:
            # Re-sent every cycle: a base that missed (or rejected) the change gets it again.
            self._send(SET_MOTION_MODE_ID, bytes([mode_code]) + bytes(7))
        self._send(MOTION_COMMAND_ID, frame)

    # -- feedback -------------------------------------------------------------------------
    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.05)
            except (can.CanError, OSError, ValueError, AttributeError) as e:
                if not self._stop.is_set():
                    self.bus_error = f"receive failed: {e}"
                return
            if msg is not None:
                self._on_frame(msg)

    def _on_frame(self, msg: can.Message) -> None:
        data = bytes(msg.data)
        with self._lock:
            if msg.arbitration_id == SYSTEM_STATE_ID and len(data) >= 1:
                self.vehicle_state = data[0]
                if data[0] == VEHICLE_ESTOP and self.estop_reason is None:
                    self.estop_reason = "the base reports its E-stop pressed"
            elif msg.arbitration_id == MOTION_MODE_STATE_ID and len(data) >= 2:
                self.reported_mode = data[0]
                self.mode_changing = bool(data[1])
            elif msg.arbitration_id == MOTION_STATE_ID and len(data) >= 8:
                state = decode_motion(data)
                now = self._clock()
                # Each frame's interval from its receive timestamp (the kernel's on SocketCAN)
                # where it has one: frames queued while this thread waited for a CPU are then
                # integrated over their own intervals, not squeezed into the late read's.
                stamp = msg.timestamp or None
                if self._motion_stamp is not None:
                    if stamp is not None and self._motion_frame_time is not None:
                        dt = stamp - self._motion_frame_time
                    else:
                        dt = now - self._motion_stamp
                    dt = min(max(dt, 0.0), 0.1)  # a gap in the feedback is not extrapolated
                    mode = self.reported_mode if self.reported_mode is not None else self._mode_sent
                    self._integrate(motion_to_twist(mode, *state), dt)
                self.motion_state, self._motion_stamp = state, now
                self._motion_frame_time = stamp

    def _integrate(self, twist, dt: float) -> None:
        vx, vy, omega = twist
        x, y, theta = self._pose
        mid = theta + 0.5 * omega * dt  # midpoint heading: exact for constant twist to O(dt²)
        x += (math.cos(mid) * vx - math.sin(mid) * vy) * dt
        y += (math.sin(mid) * vx + math.cos(mid) * vy) * dt
        theta = math.atan2(math.sin(theta + omega * dt), math.cos(theta + omega * dt))
        self._pose = np.array([x, y, theta])

    def reset_odometry(self) -> None:
        """The current pose becomes (0, 0, 0): call at the start of an episode."""
        with self._lock:
            self._pose = np.zeros(3)

    def pose(self) -> np.ndarray:
        """(x, y, θ) [3] since :meth:`reset_odometry` (m, m, rad); raises if feedback is stale."""
        with self._lock:
            if self.bus_error is not None:
                raise BusLostError(f"{self._where()}: bus lost ({self.bus_error})")
            age = math.inf if self._motion_stamp is None else self._clock() - self._motion_stamp
            if age > self.config.feedback_timeout:
                raise StaleDataError(
                    f"{self._where()}: motion-state feedback (0x221) is {age:.3f} s old "
                    f"(bound {self.config.feedback_timeout:.3f} s): bus or base lost"
                )
            return self._pose.copy()
