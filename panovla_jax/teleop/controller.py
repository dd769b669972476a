"""The 25 Hz whole-body teleoperation loop, and the episode recorder.

Each control cycle (:meth:`TeleopController.step`): safety verdict on the frames that arrived →
body state → retargeting (mink IK) → base mode choice → one timestamped whole-body command, the
17-D action of ``embodiment.ACTION``: 12 arm joint position targets, 2 binary gripper commands
(from the triggers, with hysteresis), base velocity (v_x, v_y, ω) in the robot frame as executed
by the chosen base mode.

Phases: until calibrated the robot holds; the operator calibrates by holding the calibration
button (primary, both controllers) in the reference pose and releasing it (or the caller passes
a :class:`~panovla_jax.teleop.body.Calibration`), then brings the controllers to the ready pose
(in front, elbows bent), which engages the robot. Afterwards every cycle is either *operating*
or a *hold*: zero base velocity, arm targets and grippers unchanged. After a hold the operator
is re-anchored (the teleoperation frame is re-tied to where the robot is, the hand offsets fade
in, velocity limits ramp up), so resuming never jumps.

Whatever the retargeting produces, the emitted arm targets are clamped into the joint ranges and
to |Δq| ≤ v_max·dt per cycle from the previous targets, and the base velocity into the base
limits — the command stream is safe by construction, not only by tuning.

The recorder appends (state, action, camera frames) per cycle and hands finished episodes to an
injected sink (anything with ``add_episode(episode) -> int``, e.g. the data pipeline's
``DatasetWriter``), building them with an injected ``make_episode(**fields)`` (e.g. the data
pipeline's ``Episode``) — this package does not import the pipeline.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import mink
import mujoco
import numpy as np

from panovla_jax import embodiment
from panovla_jax.teleop import rotations as fr
from panovla_jax.teleop import stream as st
from panovla_jax.teleop.base_modes import MODE_INDEX, BaseCommand, ModeConfig, ModeSelector
from panovla_jax.teleop.body import (
    BodyConfig,
    BodyEstimator,
    BodyState,
    Calibration,
    CalibrationError,
    calibrate,
)
from panovla_jax.teleop.retarget import RetargetConfig, Retargeter, RetargetResult
from panovla_jax.teleop.safety import SafetyConfig, SafetyMonitor, SafetyStatus


class Phase(enum.Enum):
    UNCALIBRATED = "uncalibrated"  # waiting for the operator's reference pose
    HOLD = "hold"  # calibrated, robot held (fault, or re-acquiring)
    OPERATING = "operating"  # retargeting drives the robot


@dataclasses.dataclass(frozen=True)
class TeleopConfig:
    """Everything the loop is tuned by."""

    retarget: RetargetConfig = RetargetConfig()  # IK weights, limits and human→robot mapping
    modes: ModeConfig = ModeConfig()  # base mode switching
    safety: SafetyConfig = SafetyConfig()  # fault thresholds
    body: BodyConfig = BodyConfig()  # anthropometric ratios, foot cues
    dt: float = embodiment.CONTROL_DT  # s, control period
    gripper_close: float = 0.6  # trigger above this closes the gripper
    gripper_open: float = 0.4  # trigger below this opens it (hysteresis in between)
    calibrate_button: int = st.BUTTON_PRIMARY  # held on both controllers in the reference pose
    calibration_min_frames: int = 10  # frames needed before a release triggers calibration
    hand_neutral: str = "pose"  # calibrate(): "pose" for VR controllers, "identity" for SMPL-X
    engage_tolerance: float = 0.12  # first engagement after calibration waits until both hands
    # are within this fraction of stature of the ready pose (RetargetConfig.ready_pose)

    def __post_init__(self):
        needed = {"waist", "left_controller", "right_controller"}
        if not needed <= set(self.safety.required):
            raise ValueError(
                f"safety.required must include {sorted(needed)} (they drive the robot); got "
                f"{self.safety.required}"
            )
        if abs(self.retarget.dt - self.dt) > 1e-12:
            raise ValueError(f"retarget.dt ({self.retarget.dt}) must equal dt ({self.dt})")
        if self.hand_neutral not in ("pose", "identity"):
            raise ValueError(
                f"hand_neutral must be 'pose' or 'identity', got {self.hand_neutral!r}"
            )
        if not 0.0 <= self.gripper_open <= self.gripper_close <= 1.0:
            raise ValueError(
                f"need 0 ≤ gripper_open ≤ gripper_close ≤ 1, got {self.gripper_open}, "
                f"{self.gripper_close}"
            )


@dataclasses.dataclass(frozen=True)
class WholeBodyCommand:
    """The output of one control cycle."""

    timestamp: float  # s, the cycle's time (tracker clock)
    action: np.ndarray  # [17] float32, embodiment.ACTION layout
    phase: Phase
    base: BaseCommand  # mode, executed twist, wheel steer/speeds
    status: SafetyStatus
    body: BodyState | None  # the operator this cycle (None when not operating)
    retarget: RetargetResult | None  # IK targets and errors (None when not operating)
    note: str = ""  # e.g. a calibration error message


class TeleopController:
    """Stateful 25 Hz loop; one :meth:`step` per control cycle."""

    def __init__(
        self,
        model: mujoco.MjModel,
        config: TeleopConfig = TeleopConfig(),
        calibration: Calibration | None = None,
    ):
        self.model = model
        self.config = config
        self.safety = SafetyMonitor(config.safety)
        self.modes = ModeSelector(config.modes)
        self.retargeter: Retargeter | None = None
        self.estimator: BodyEstimator | None = None
        self._lower = embodiment.ARM_JOINT_LOWER.astype(np.float64)
        self._upper = embodiment.ARM_JOINT_UPPER.astype(np.float64)
        self._step_max = embodiment.ARM_JOINT_VELOCITY.astype(np.float64) * config.dt
        self.calibration: Calibration | None = None
        self.reset()
        if calibration is not None:
            self.set_calibration(calibration)

    # --- setup -------------------------------------------------------------------------------

    def reset(self, arm_q: np.ndarray | None = None, base_pose=(0.0, 0.0, 0.0)) -> None:
        """New episode: robot at ``arm_q`` [12] (default home), ``base_pose`` [3]; holds."""
        self.safety.reset()
        self.modes.reset()
        q = embodiment.ARM_HOME if arm_q is None else arm_q
        self.arm_target = np.clip(np.asarray(q, dtype=np.float64), self._lower, self._upper)
        self.gripper = np.zeros(2)
        self.base_pose = np.asarray(base_pose, dtype=np.float64).copy()
        self._calib_frames: list[st.TrackerFrame] = []
        self._was_operating = False
        self._last_body: BodyState | None = None
        self._engaged_once = False
        if self.retargeter is not None:
            self.retargeter.reset(self.arm_target, self.base_pose)
        if self.estimator is not None:
            self.estimator.reset()

    def set_calibration(self, calibration: Calibration) -> None:
        """Use ``calibration`` (builds the retargeter for this operator)."""
        self.calibration = calibration
        self.estimator = BodyEstimator(calibration, self.config.body)
        self.retargeter = Retargeter(self.model, calibration, self.config.retarget)
        self.retargeter.reset(self.arm_target, self.base_pose)
        self.safety.engaged = False  # the first clean stretch afterwards anchors the operator
        self._engaged_once = False

    @property
    def last_body(self) -> BodyState | None:
        """The most recent operator body state (also while holding for the ready pose)."""
        return self._last_body

    @property
    def phase(self) -> Phase:
        if self.calibration is None:
            return Phase.UNCALIBRATED
        return Phase.OPERATING if self._was_operating else Phase.HOLD

    # --- the cycle ---------------------------------------------------------------------------

    def step(
        self,
        frames: Sequence[st.TrackerFrame],
        now: float,
        base_pose: np.ndarray | None = None,
    ) -> WholeBodyCommand:
        """One control cycle at time ``now`` with the frames arrived since the previous one.

        ``base_pose``: the robot's measured (x, y, θ) in the episode frame, if available
        (odometry / simulator); otherwise the executed base commands are integrated.
        """
        if base_pose is not None:
            self.base_pose = np.asarray(base_pose, dtype=np.float64).copy()
        status = self.safety.check(frames, now)
        note = ""
        if self.calibration is None:
            note = self._collect_calibration(frames)
        if self.calibration is None or not status.ok:
            return self._hold(now, status, note)

        assert self.estimator is not None and self.retargeter is not None
        frame = status.frame
        assert frame is not None
        if status.reacquired:
            self.estimator.reset()
        body = self.estimator.update(frame) if status.fresh or status.reacquired else None
        if body is None:
            body = self._last_body
        if body is None:
            return self._hold(now, status, "no body state yet")
        if not self._engaged_once:
            if not self._in_ready_pose(body):
                self._last_body = body
                return self._hold(now, status, "waiting for the ready pose")
            self._engaged_once = True
        self.retargeter.set_base_pose(self.base_pose)
        if status.reacquired or not self._was_operating:
            self.retargeter.anchor(body, now)
        try:
            result = self.retargeter.step(body, now)
        except mink.NoSolutionFound as e:
            self.retargeter.reset(self.arm_target, self.base_pose)
            self.safety.engaged = False
            return self._hold(now, status, f"ik failed: {e}")
        arm = self._safe_arm(result.arm_q)
        if not np.array_equal(arm, result.arm_q):
            self.retargeter.set_arm_q(arm)
        base = self.modes.step(result.base_velocity, now)
        self.arm_target = arm
        self.gripper = self._gripper(body.trigger)
        self._integrate_base(base.twist)
        self._was_operating = True
        self._last_body = body
        return WholeBodyCommand(
            timestamp=now,
            action=self._action(base.twist),
            phase=Phase.OPERATING,
            base=base,
            status=status,
            body=body,
            retarget=result,
            note=note,
        )

    def _hold(self, now: float, status: SafetyStatus, note: str) -> WholeBodyCommand:
        self._was_operating = False
        base = self.modes.hold()
        return WholeBodyCommand(
            timestamp=now,
            action=self._action(base.twist),
            phase=Phase.UNCALIBRATED if self.calibration is None else Phase.HOLD,
            base=base,
            status=status,
            body=None,
            retarget=None,
            note=note,
        )

    def _in_ready_pose(self, body: BodyState) -> bool:
        assert self.calibration is not None
        h = self.calibration.height
        ready = h * np.array([self.config.retarget.ready_pose] * 2)
        ready[1, 1] *= -1.0  # outward is −y for the right arm
        dist = np.linalg.norm(body.hand_from_shoulder - ready, axis=1)
        return bool(np.all(dist <= self.config.engage_tolerance * h))

    def _collect_calibration(self, frames: Sequence[st.TrackerFrame]) -> str:
        """Gather reference-pose frames while the button is held; calibrate on release."""
        button = self.config.calibrate_button
        released = False
        for f in frames:
            held = all(f.pressed(c, button) for c in st.CONTROLLERS)
            if held:
                self._calib_frames.append(f)
            elif self._calib_frames:
                released = True
        if not released:
            return ""
        collected, self._calib_frames = self._calib_frames, []
        if len(collected) < self.config.calibration_min_frames:
            return (
                f"calibration: button held for {len(collected)} frames, need "
                f"{self.config.calibration_min_frames}"
            )
        try:
            self.set_calibration(calibrate(collected, self.config.body, self.config.hand_neutral))
        except CalibrationError as e:
            return f"calibration failed: {e}"
        return "calibrated"

    def _safe_arm(self, q: np.ndarray) -> np.ndarray:
        """Arm targets within joint ranges and one cycle's velocity limit of the last ones."""
        q = np.where(np.isfinite(q), q, self.arm_target)
        q = np.clip(q, self.arm_target - self._step_max, self.arm_target + self._step_max)
        return np.clip(q, self._lower, self._upper)

    def _gripper(self, trigger: np.ndarray) -> np.ndarray:
        cfg = self.config
        out = self.gripper.copy()
        out[trigger >= cfg.gripper_close] = 1.0
        out[trigger <= cfg.gripper_open] = 0.0
        return out

    def _integrate_base(self, twist: np.ndarray) -> None:
        """Advance the base pose estimate by one cycle of the executed robot-frame twist."""
        dt = self.config.dt
        mid = self.base_pose[2] + 0.5 * twist[2] * dt
        self.base_pose[:2] += fr.rot_2d(mid) @ twist[:2] * dt
        self.base_pose[2] += twist[2] * dt

    def _action(self, twist: np.ndarray) -> np.ndarray:
        a = np.zeros(embodiment.ACTION_DIM, dtype=np.float32)
        a[embodiment.ACTION.arm] = self.arm_target
        a[embodiment.ACTION.gripper] = self.gripper
        a[embodiment.ACTION.base] = twist
        return np.clip(a, embodiment.ACTION_LOWER, embodiment.ACTION_UPPER)


def run_recording(
    controller: TeleopController,
    source: st.RecordedSource,
    *,
    base_pose_fn: Callable[[], np.ndarray] | None = None,
    on_command: Callable[[WholeBodyCommand], None] | None = None,
) -> list[WholeBodyCommand]:
    """Drive ``controller`` from a recorded source at its control rate; returns all commands.

    ``base_pose_fn`` supplies the measured base pose each cycle (e.g. from a simulator);
    ``on_command`` sees each command as it is made (e.g. to step a simulator).
    """
    rate = 1.0 / controller.config.dt
    out = []
    for t, frames in source.ticks(rate):
        pose = base_pose_fn() if base_pose_fn is not None else None
        cmd = controller.step(frames, t, pose)
        if on_command is not None:
            on_command(cmd)
        out.append(cmd)
    return out


# --- recording --------------------------------------------------------------------------------


class EpisodeSink(Protocol):
    """Where finished episodes go (the data pipeline's DatasetWriter satisfies this)."""

    def add_episode(self, episode: Any) -> int: ...


@dataclasses.dataclass
class _Buffer:
    state: list = dataclasses.field(default_factory=list)
    action: list = dataclasses.field(default_factory=list)
    timestamp: list = dataclasses.field(default_factory=list)
    images: dict = dataclasses.field(default_factory=dict)
    pano: list = dataclasses.field(default_factory=list)
    mode: list = dataclasses.field(default_factory=list)
    operating: list = dataclasses.field(default_factory=list)
    hand_target: list = dataclasses.field(default_factory=list)


class EpisodeRecorder:
    """Accumulates one episode of teleoperation and writes it through an injected sink.

    ``make_episode`` is called with the keyword fields images ({cam: [t, h, w, 3] uint8}),
    pano ([t, H, 2H, 3] uint8), state ([t, 17] float32), action ([t, 17] float32, absolute),
    timestamp ([t] float64, seconds since the episode start), instruction, task,
    spatial_setting, stages, stage_frames and extras (per-frame arrays: ``teleop_mode`` [t]
    int8 — index in base_modes.MODE_ORDER, ``teleop_operating`` [t] bool, ``teleop_hand_target``
    [t, 2, 3] float32 world gripper targets, NaN-free: the last target is repeated in holds).
    """

    def __init__(
        self,
        sink: EpisodeSink,
        make_episode: Callable[..., Any],
        cameras: Sequence[str] = embodiment.LOCAL_CAMERAS,
    ):
        unknown = [c for c in cameras if c not in embodiment.LOCAL_CAMERAS]
        if unknown:
            raise ValueError(
                f"unknown camera(s) {unknown}; known: {', '.join(embodiment.LOCAL_CAMERAS)}"
            )
        self.sink = sink
        self.make_episode = make_episode
        self.cameras = tuple(cameras)
        self._buf: _Buffer | None = None
        self._meta: dict = {}
        self._t0 = 0.0
        self._last_target = np.zeros((2, 3), np.float32)

    @property
    def recording(self) -> bool:
        return self._buf is not None

    @property
    def num_frames(self) -> int:
        return 0 if self._buf is None else len(self._buf.state)

    def start(
        self,
        *,
        instruction: str,
        task: str,
        spatial_setting: str,
        stages: tuple[str, ...] = (),
    ) -> None:
        """Begin an episode (discarding any unfinished one)."""
        self._buf = _Buffer(images={c: [] for c in self.cameras})
        self._meta = dict(
            instruction=instruction, task=task, spatial_setting=spatial_setting, stages=stages
        )
        self._t0 = 0.0

    def append(
        self,
        command: WholeBodyCommand,
        state: np.ndarray,
        images: Mapping[str, np.ndarray],
        pano: np.ndarray,
    ) -> None:
        """One synchronous frame: robot ``state`` [17] at the command's time, its ``action``,
        the local camera ``images`` ({cam: [h, w, 3] uint8}) and the ``pano`` [H, 2H, 3]."""
        if self._buf is None:
            raise RuntimeError("EpisodeRecorder.append before start()")
        b = self._buf
        state = np.asarray(state, dtype=np.float32)
        if state.shape != (embodiment.STATE_DIM,):
            raise ValueError(f"state must be [{embodiment.STATE_DIM}], got {state.shape}")
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise ValueError(f"frame at t={command.timestamp}: missing camera image(s) {missing}")
        if not b.state:
            self._t0 = command.timestamp
        b.state.append(state)
        b.action.append(np.asarray(command.action, dtype=np.float32))
        b.timestamp.append(float(command.timestamp - self._t0))
        for c in self.cameras:
            b.images[c].append(np.asarray(images[c], dtype=np.uint8))
        b.pano.append(np.asarray(pano, dtype=np.uint8))
        b.mode.append(MODE_INDEX[command.base.mode])
        b.operating.append(command.phase is Phase.OPERATING)
        if command.retarget is not None:
            self._last_target = command.retarget.hand_target_pos.astype(np.float32)
        b.hand_target.append(self._last_target.copy())

    def finish(self, stage_frames: tuple[int, ...] = ()) -> int:
        """Write the episode through the sink; returns the sink's episode index."""
        if self._buf is None or not self._buf.state:
            raise RuntimeError("EpisodeRecorder.finish with no frames recorded")
        b = self._buf
        episode = self.make_episode(
            images={c: np.stack(v) for c, v in b.images.items()},
            pano=np.stack(b.pano),
            state=np.stack(b.state),
            action=np.stack(b.action),
            timestamp=np.asarray(b.timestamp, dtype=np.float64),
            instruction=self._meta["instruction"],
            task=self._meta["task"],
            spatial_setting=self._meta["spatial_setting"],
            stages=tuple(self._meta["stages"]),
            stage_frames=tuple(stage_frames),
            extras={
                "teleop_mode": np.asarray(b.mode, dtype=np.int8),
                "teleop_operating": np.asarray(b.operating, dtype=bool),
                "teleop_hand_target": np.stack(b.hand_target),
            },
        )
        index = self.sink.add_episode(episode)
        self._buf = None
        return index

    def discard(self) -> None:
        self._buf = None
