"""The simulated robot: MJCF builder (:mod:`.mjcf`) and base wheel kinematics (:mod:`.wheels`)."""

from panovla_jax.robot.mjcf import (
    CONTROL_SUBSTEPS,
    HOME_QPOS,
    TIMESTEP,
    add_robot,
    apply_sim_options,
    home_ctrl,
    home_qpos,
    robot_model,
    robot_spec,
)
from panovla_jax.robot.wheels import (
    WHEEL_NAMES,
    WHEEL_POSITIONS,
    BaseMode,
    clip_base_command,
    mode_command,
    mode_steer,
    wheel_kinematics,
)

__all__ = [
    "CONTROL_SUBSTEPS",
    "HOME_QPOS",
    "TIMESTEP",
    "WHEEL_NAMES",
    "WHEEL_POSITIONS",
    "BaseMode",
    "add_robot",
    "apply_sim_options",
    "clip_base_command",
    "home_ctrl",
    "home_qpos",
    "mode_command",
    "mode_steer",
    "robot_model",
    "robot_spec",
    "wheel_kinematics",
]
