"""Where a robot meets the policy loop: the adapter interface and the hardware (dry-run) side.

A :class:`RobotAdapter` gives the control loop (``panovla_jax.serving.runtime``) four calls:
``read_observation()`` (cameras and proprioception, in the server's observation schema without
the prompt), ``apply(action)`` (one absolute 17-D action, ``embodiment.ACTION``, executed for
one 25 Hz control period), and the two safe-stop calls the loop makes whenever it has no fresh
commands: ``stop()`` (zero base velocity) and ``hold()`` (arms and grippers keep where they are
now). The simulator implements it in ``experiments/run_robot.py``.

:class:`HardwareAdapter` is the real robot's adapter, assembled from four narrow parts; the real
drivers plug in there:

- :class:`BaseDriver`    the RANGER MINI 3 base: ``send_velocity(v_x, v_y, ω)`` in the robot
                         frame (m/s, m/s, rad/s); ``panovla_jax.robot.wheels`` has the wheel
                         kinematics and base modes a driver turns it into;
- :class:`ArmDriver`     the two PIPER arms: ``send_joint_targets(arm, q[6])`` (rad) and
                         ``send_gripper(arm, closed)``;
- :class:`CameraSource`  ``read()`` → {camera: uint8 [h, w, 3]} of the local cameras, plus
                         under ``embodiment.PANO_CAMERA`` either the ERP panorama
                         [P, 2P, 3] or the top camera's raw dual-fisheye pair [2, S, S, 3]
                         (the policy reprojects it: ``panovla_jax.policy``);
- :class:`StateSource`   ``read()`` → float32 [17] (``embodiment.STATE``).

Actions are clipped into the robot's limits (``embodiment.clip_action``) before any driver sees
them. :func:`dry_run_adapter` wires logging drivers and a simulated state in: it shows every
command a real run would send, without hardware.
"""

from __future__ import annotations

import logging
import math
import typing

import numpy as np

from panovla_jax import embodiment

log = logging.getLogger(__name__)


class RobotAdapter(typing.Protocol):
    def read_observation(self) -> dict:
        """{"images": {camera: uint8 [h, w, 3]}, "pano": uint8 [P, 2P, 3] (or a dual-fisheye
        pair [2, S, S, 3]), "state": f32 [17]}."""
        ...

    def apply(self, action: np.ndarray) -> None:
        """Execute one absolute action [17] for one control period."""
        ...

    def stop(self) -> None:
        """Command zero base velocity (v_x = v_y = ω = 0) now."""
        ...

    def hold(self) -> None:
        """Command the arms to their current joint positions and the grippers to their current
        open/closed state, so nothing moves on an old target."""
        ...


def hold_action(state: np.ndarray) -> np.ndarray:
    """The absolute action [17] that keeps a robot in ``state`` [17] where it is: joint targets
    at the current joint positions, grippers as they are, zero base velocity."""
    state = np.asarray(state, np.float32)
    action = np.zeros(embodiment.ACTION_DIM, np.float32)
    action[embodiment.ACTION.arm] = state[embodiment.STATE.arm]
    action[embodiment.ACTION.gripper] = state[embodiment.STATE.gripper] >= 0.5
    return embodiment.clip_action(action)


class BaseDriver(typing.Protocol):
    def send_velocity(self, v_x: float, v_y: float, omega: float) -> None: ...


class ArmDriver(typing.Protocol):
    def send_joint_targets(self, arm: str, targets: np.ndarray) -> None: ...

    def send_gripper(self, arm: str, closed: bool) -> None: ...


class CameraSource(typing.Protocol):
    def read(self) -> dict[str, np.ndarray]: ...


class StateSource(typing.Protocol):
    def read(self) -> np.ndarray: ...


def split_action(action: np.ndarray) -> dict:
    """A clipped absolute action [17] as driver commands, by the embodiment layout."""
    action = embodiment.clip_action(np.asarray(action, np.float32))
    arm = action[embodiment.ACTION.arm].reshape(len(embodiment.ARMS), embodiment.JOINTS_PER_ARM)
    grip = action[embodiment.ACTION.gripper]
    v_x, v_y, omega = (float(v) for v in action[embodiment.ACTION.base])
    return {
        "arms": {name: arm[i] for i, name in enumerate(embodiment.ARMS)},
        "grippers": {name: bool(grip[i] >= 0.5) for i, name in enumerate(embodiment.ARMS)},
        "base": (v_x, v_y, omega),
    }


class HardwareAdapter:
    """The robot adapter over drivers and sensors (see the module docstring)."""

    def __init__(
        self, *, base: BaseDriver, arms: ArmDriver, cameras: CameraSource, state: StateSource
    ):
        self.base, self.arms, self.cameras, self.state = base, arms, cameras, state

    def read_observation(self) -> dict:
        frames = dict(self.cameras.read())
        pano = frames.pop(embodiment.PANO_CAMERA)
        return {"images": frames, "pano": pano, "state": np.asarray(self.state.read(), np.float32)}

    def apply(self, action: np.ndarray) -> None:
        cmd = split_action(action)
        for name in embodiment.ARMS:
            self.arms.send_joint_targets(name, cmd["arms"][name])
            self.arms.send_gripper(name, cmd["grippers"][name])
        self.base.send_velocity(*cmd["base"])

    def stop(self) -> None:
        self.base.send_velocity(0.0, 0.0, 0.0)

    def hold(self) -> None:
        cmd = split_action(hold_action(self.state.read()))
        for name in embodiment.ARMS:
            self.arms.send_joint_targets(name, cmd["arms"][name])
            self.arms.send_gripper(name, cmd["grippers"][name])


# ------------------------------------------------------------------------------ dry run


class LoggingBaseDriver:
    """Dry-run base: logs each velocity command where a real driver would send it to the base."""

    def __init__(self, logger: logging.Logger = log):
        self.log = logger
        self.commands: list[tuple[float, float, float]] = []

    def send_velocity(self, v_x: float, v_y: float, omega: float) -> None:
        self.commands.append((v_x, v_y, omega))
        self.log.info("base  v_x=%+.3f m/s v_y=%+.3f m/s omega=%+.3f rad/s", v_x, v_y, omega)


class LoggingArmDriver:
    """Dry-run arms: logs joint targets and gripper commands (a real driver sends them to PIPER)."""

    def __init__(self, logger: logging.Logger = log):
        self.log = logger
        self.joint_targets: list[tuple[str, np.ndarray]] = []
        self.gripper_commands: list[tuple[str, bool]] = []

    def send_joint_targets(self, arm: str, targets: np.ndarray) -> None:
        self.joint_targets.append((arm, np.array(targets)))
        self.log.info("arm   %-5s q=[%s] rad", arm, " ".join(f"{q:+.3f}" for q in targets))

    def send_gripper(self, arm: str, closed: bool) -> None:
        self.gripper_commands.append((arm, closed))
        self.log.info("grip  %-5s %s", arm, "close" if closed else "open")


class DryRunRobot:
    """A stand-in for the sensors in a dry run: blank camera frames, and a state that follows
    the commands (joints move toward their targets at the velocity limit, grippers take their
    command, the base pose integrates its velocity), so the policy sees a consistent robot."""

    def __init__(self, image_size: tuple[int, int], pano_height: int, *, fisheye: bool = False):
        self.image_size = tuple(image_size)
        self.pano_height = int(pano_height)
        self.fisheye = fisheye  # send the panorama as a dual-fisheye pair [2, P, P, 3]
        self.state_vec = np.zeros(embodiment.STATE_DIM, np.float32)
        self.state_vec[embodiment.STATE.arm] = embodiment.ARM_HOME

    # CameraSource
    def read(self) -> dict[str, np.ndarray]:
        h, w = self.image_size
        frames = {c: np.zeros((h, w, 3), np.uint8) for c in embodiment.LOCAL_CAMERAS}
        p = self.pano_height
        shape = (2, p, p, 3) if self.fisheye else (p, 2 * p, 3)
        frames[embodiment.PANO_CAMERA] = np.zeros(shape, np.uint8)
        return frames

    def read_state(self) -> np.ndarray:
        return self.state_vec.copy()

    def follow(self, action: np.ndarray) -> None:
        action = embodiment.clip_action(action)
        s = self.state_vec
        step = embodiment.ARM_JOINT_VELOCITY * embodiment.CONTROL_DT
        arm = s[embodiment.STATE.arm]
        s[embodiment.STATE.arm] = arm + np.clip(action[embodiment.ACTION.arm] - arm, -step, step)
        s[embodiment.STATE.gripper] = action[embodiment.ACTION.gripper]
        x, y, theta = (float(v) for v in s[embodiment.STATE.base])
        v_x, v_y, omega = (float(v) for v in action[embodiment.ACTION.base])
        dt = embodiment.CONTROL_DT
        x += (math.cos(theta) * v_x - math.sin(theta) * v_y) * dt
        y += (math.sin(theta) * v_x + math.cos(theta) * v_y) * dt
        theta = math.atan2(math.sin(theta + omega * dt), math.cos(theta + omega * dt))
        s[embodiment.STATE.base] = (x, y, theta)


class _DryRunState:
    def __init__(self, robot: DryRunRobot):
        self._robot = robot

    def read(self) -> np.ndarray:
        return self._robot.read_state()


class DryRunAdapter(HardwareAdapter):
    """:class:`HardwareAdapter` with logging drivers and a :class:`DryRunRobot` for sensors."""

    def __init__(
        self, image_size: tuple[int, int], pano_height: int, logger=log, *, fisheye: bool = False
    ):
        self.robot = DryRunRobot(image_size, pano_height, fisheye=fisheye)
        super().__init__(
            base=LoggingBaseDriver(logger),
            arms=LoggingArmDriver(logger),
            cameras=self.robot,
            state=_DryRunState(self.robot),
        )

    def apply(self, action: np.ndarray) -> None:
        super().apply(action)
        self.robot.follow(action)

    def hold(self) -> None:
        super().hold()
        self.robot.follow(hold_action(self.robot.read_state()))


def dry_run_adapter(
    image_size: tuple[int, int],
    pano_height: int,
    logger: logging.Logger = log,
    *,
    fisheye: bool = False,
) -> DryRunAdapter:
    """The dry-run robot: logs base and arm commands where the real drivers would send them.
    ``fisheye``: its top camera sends the dual-fisheye pair instead of an ERP."""
    return DryRunAdapter(image_size, pano_height, logger, fisheye=fisheye)
