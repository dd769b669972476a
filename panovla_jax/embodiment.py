"""The robot interface: one source of truth for the 17-D state and action layouts.

The paper's robot is an AgileX RANGER MINI 3 four-wheel-steering base carrying two 6-DoF AgileX
PIPER arms with parallel grippers, a top-mounted 360° dual-fisheye camera and three local RGB
cameras. Control and recording run at 25 Hz.

State (17):  12 arm joint positions (left 1..6, right 1..6), 2 gripper open/close states,
             base pose (x, y, θ) relative to the pose at the start of the episode.
Action (17): 12 arm joint position targets, 2 binary gripper commands (1 = closed),
             base velocity (v_x, v_y, ω) in the robot frame.

Every other module reads names, slices, masks and limits from here; nobody writes ``[12:14]``.
The MuJoCo names of joints, actuators, sites and cameras of the robot model are also defined
here, so that sim, teleop and the robot builder agree on them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

CONTROL_HZ = 25
CONTROL_DT = 1.0 / CONTROL_HZ

ARMS = ("left", "right")
JOINTS_PER_ARM = 6

# Cameras: the three local views the VLM sees, and the top-mounted panorama.
LOCAL_CAMERAS = ("front", "left_wrist", "right_wrist")
PANO_CAMERA = "pano"
WRIST_CAMERAS = ("left_wrist", "right_wrist")

# PIPER joint ranges (rad), from the public MuJoCo model of the arm.
PIPER_JOINT_RANGES = (
    (-2.618, 2.618),  # joint1: base yaw
    (0.0, 3.14),  # joint2: shoulder pitch
    (-2.697, 0.0),  # joint3: elbow
    (-1.832, 1.832),  # joint4: forearm roll
    (-1.22, 1.22),  # joint5: wrist pitch
    (-3.14, 3.14),  # joint6: wrist roll
)
# The public model gives no speed limits; 3 rad/s is below the vendor's quoted ~180 deg/s for
# every joint, which keeps retargeting and policies inside what the motors can follow.
PIPER_JOINT_VELOCITY_LIMIT = 3.0
PIPER_HOME = (0.0, 1.57, -1.3485, 0.0, 0.0, 0.0)
# Each finger slides 0..0.05 m; the two are coupled (the public range is symmetric about 0).
FINGER_RANGE = (0.0, 0.05)

# RANGER MINI 3 base (vendor ROS 2 driver parameters).
BASE_TRACK = 0.364
BASE_WHEELBASE = 0.494
BASE_WHEEL_RADIUS = 0.09
BASE_MAX_LINEAR = 1.5
BASE_MAX_ANGULAR = 4.8
BASE_MAX_STEER_ACKERMANN = 0.4782
BASE_MAX_STEER_CRAB = 1.570
BASE_MIN_TURN_RADIUS = 0.4764


def arm_joint_names(arm: str) -> tuple[str, ...]:
    """MuJoCo joint names of one arm, joint1..joint6."""
    return tuple(f"{arm}_joint{i}" for i in range(1, JOINTS_PER_ARM + 1))


def finger_joint_names(arm: str) -> tuple[str, str]:
    """MuJoCo joint names of one arm's two fingers."""
    return (f"{arm}_joint7", f"{arm}_joint8")


# MuJoCo names of the robot model (built in panovla_jax.robot).
BASE_JOINTS = ("base_x", "base_y", "base_yaw")  # slide x, slide y, hinge z: planar base
BASE_BODY = "base"
ARM_JOINTS = arm_joint_names("left") + arm_joint_names("right")
GRIPPER_ACTUATORS = ("left_gripper", "right_gripper")
BASE_ACTUATORS = ("base_x", "base_y", "base_yaw")  # velocity actuators on the planar joints
GRIPPER_SITES = ("left_gripper_site", "right_gripper_site")  # tool centre points


@dataclasses.dataclass(frozen=True)
class Layout:
    """Names and slices of a 17-D vector."""

    names: tuple[str, ...]  # one name per dimension
    arm: slice  # the 12 arm joint dims (left 1..6, right 1..6)
    gripper: slice  # the 2 gripper dims (left, right)
    base: slice  # the 3 base dims

    @property
    def dim(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of a named dimension; raises KeyError naming the unknown dimension."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no dimension named {name!r}; known: {', '.join(self.names)}") from None


_ARM = slice(0, 12)
_GRIPPER = slice(12, 14)
_BASE = slice(14, 17)

STATE = Layout(
    names=ARM_JOINTS + ("left_gripper", "right_gripper", "base_x", "base_y", "base_theta"),
    arm=_ARM,
    gripper=_GRIPPER,
    base=_BASE,
)
ACTION = Layout(
    names=tuple(f"{j}_target" for j in ARM_JOINTS)
    + ("left_gripper_cmd", "right_gripper_cmd", "base_vx", "base_vy", "base_omega"),
    arm=_ARM,
    gripper=_GRIPPER,
    base=_BASE,
)
STATE_DIM = STATE.dim
ACTION_DIM = ACTION.dim


def _mask(layout: Layout, part: slice) -> np.ndarray:
    m = np.zeros(layout.dim, dtype=bool)
    m[part] = True
    return m


# Action dims expressed relative to the current state for learning (arm joint targets minus the
# current joint positions). Grippers stay binary and absolute; base velocities are already rates.
RELATIVE_ACTION_MASK = _mask(ACTION, ACTION.arm)
# Binary dims (gripper open = 0, closed = 1), in both state and action.
BINARY_MASK = _mask(ACTION, ACTION.gripper)

# Which state dim each relative action dim is taken relative to (same index for the arms).
RELATIVE_STATE_INDEX = np.arange(ACTION.arm.start, ACTION.arm.stop)

ARM_JOINT_LOWER = np.array([r[0] for r in PIPER_JOINT_RANGES] * 2, dtype=np.float32)
ARM_JOINT_UPPER = np.array([r[1] for r in PIPER_JOINT_RANGES] * 2, dtype=np.float32)
ARM_JOINT_VELOCITY = np.full(12, PIPER_JOINT_VELOCITY_LIMIT, dtype=np.float32)
ARM_HOME = np.array(PIPER_HOME * 2, dtype=np.float32)

# Per-dim action bounds: joint targets within joint ranges, grippers in {0, 1}, base velocity
# within the base's limits (v_x, v_y share the linear limit).
ACTION_LOWER = np.concatenate(
    [ARM_JOINT_LOWER, [0.0, 0.0], [-BASE_MAX_LINEAR, -BASE_MAX_LINEAR, -BASE_MAX_ANGULAR]]
).astype(np.float32)
ACTION_UPPER = np.concatenate(
    [ARM_JOINT_UPPER, [1.0, 1.0], [BASE_MAX_LINEAR, BASE_MAX_LINEAR, BASE_MAX_ANGULAR]]
).astype(np.float32)


def clip_action(action, xp=np):
    """Clip absolute 17-D actions (..., 17) into the robot's limits; grippers rounded to {0, 1}.

    ``xp`` is numpy or jax.numpy (the batched sim clips inside jit). The result is a new array;
    float inputs keep their precision.
    """
    out = xp.clip(xp.asarray(action), ACTION_LOWER, ACTION_UPPER)
    grip = (out[..., ACTION.gripper] >= 0.5).astype(out.dtype)
    if xp is np:
        out[..., ACTION.gripper] = grip
        return out
    return out.at[..., ACTION.gripper].set(grip)


def to_relative(actions, state, xp=np):
    """Absolute actions (..., H, 17) → learning form, given the current state (..., 17).

    Arm targets become offsets from the current joint positions; other dims are unchanged.
    ``xp`` is numpy or jax.numpy, so the same code serves the loader and the policy.
    """
    offset = xp.zeros_like(actions)
    offset = _place_arm_offset(offset, state, xp)
    return actions - offset


def to_absolute(actions, state, xp=np):
    """Inverse of :func:`to_relative`: learning-form actions (..., H, 17) → absolute."""
    offset = xp.zeros_like(actions)
    offset = _place_arm_offset(offset, state, xp)
    return actions + offset


def _place_arm_offset(offset, state, xp):
    arm_state = state[..., None, RELATIVE_STATE_INDEX]  # (..., 1, 12), broadcast over the chunk
    if xp is np:
        offset = offset.copy()
        offset[..., ACTION.arm] = arm_state
        return offset
    return offset.at[..., ACTION.arm].set(arm_state)
