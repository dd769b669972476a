"""The Task interface: scene, layout sampler, instruction, and stage predicates of one task.

A task owns (1) the fixtures and objects it adds to the robot's scene (geometry is fixed per
task, because MJX batches one model over all envs), (2) a sampler of randomised layouts per
spatial setting, written in ``jax.numpy`` with ``jax.random`` so that the batched MJX env and the
single plain-MuJoCo env draw the SAME initial state from the same key, and (3) its stages and the
raw stage conditions, written once against ``xp`` (numpy or jax.numpy) on a :data:`View` of the
sim state, so that the same code serves both envs.

Layout (a dict pytree, every leaf an array):
  ``"base"``: [3] robot start pose in the world (x, y, yaw);
  ``"qpos"``: {joint name: [7] free-joint pose or [1] slide position};
  ``"mocap"``: {mocap body name: [3] position};
  ``"aux"``: {name: array} task data the predicates read (e.g. where the cloth started).

View (a dict pytree built by :class:`SceneIndex.view` from ``MjData`` or one env's ``mjx.Data``):
  ``"body_pos"`` / ``"body_quat"``: {tracked body: [3] / [4]} world pose;
  ``"joint"``: {tracked joint: scalar qpos};
  ``"tcp"``: {arm: [3]} tool-centre point of each gripper in the world;
  ``"grip"``: {arm: scalar} gripper command currently applied (0 open .. 1 closed);
  ``"base"``: [3] world base pose (x, y, yaw).

Stage semantics (the paper's): a stage's raw condition may flicker; the env latches it (once
complete, it stays complete) the first time it holds, independently of the other stages, so a
later stage can be credited while an earlier one is not (the paper's Wipe Table final-stage
completion exceeds its SR). SR = every stage complete; SCR = mean fraction of applicable stages.
Crediting in order (stage k only once stages 0..k-1 have) stays available, see
:func:`latch_stages`. Because stages latch on their own, a condition must not hold in a state
the task starts from (e.g. "the cloth rests at its start" holds at reset): such conditions
include the task memory of the event that makes them meaningful (the cloth was picked up).
"""

from __future__ import annotations

import abc
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from panovla_jax import embodiment
from sim import scene

View = dict
Layout = dict
Memory = dict


def latch_stages(prev, raw, xp=np, *, in_order: bool = False):
    """Latched stage flags. ``prev``, ``raw``: [k] bool -> [k] bool.

    Independent (default): ``out[j] = prev[j] or raw[j]``. In order:
    ``out[j] = prev[j] or (raw[j] and out[j-1])`` (with ``out[-1]`` = true).
    """
    if not in_order:
        return xp.stack([xp.logical_or(prev[j], raw[j]) for j in range(len(raw))])
    out = []
    ok = xp.asarray(True)
    for j in range(len(raw)):
        done = xp.logical_or(prev[j], xp.logical_and(raw[j], ok))
        out.append(done)
        ok = done
    return xp.stack(out)


def yaw_rotate(vec_xy, yaw, xp=np):
    """Rotate 2-D vectors [..., 2] by ``yaw`` (rad, counter-clockwise)."""
    c, s = xp.cos(yaw), xp.sin(yaw)
    x, y = vec_xy[..., 0], vec_xy[..., 1]
    return xp.stack([c * x - s * y, s * x + c * y], axis=-1)


def quat_yaw(quat, xp=np):
    """Yaw (rad) of a body's world quaternion (w, x, y, z)."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return xp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def near_tcp(view: View, pos, radius: float, xp=np):
    """True when either gripper's TCP is within ``radius`` (m) of ``pos`` [3]."""
    d = [xp.linalg.norm(view["tcp"][arm] - pos) for arm in embodiment.ARMS]
    return xp.logical_or(d[0] < radius, d[1] < radius)


def held_by(view: View, pos, radius: float, xp=np):
    """True when a CLOSED gripper's TCP is within ``radius`` (m) of ``pos`` [3]."""
    out = xp.asarray(False)
    for arm in embodiment.ARMS:
        close = xp.linalg.norm(view["tcp"][arm] - pos) < radius
        out = xp.logical_or(out, xp.logical_and(close, view["grip"][arm] > 0.5))
    return out


def uniform(key, lo, hi, shape=()):
    """jax.random.uniform on [lo, hi)."""
    return jax.random.uniform(key, shape, minval=lo, maxval=hi)


class Task(abc.ABC):
    """One task family of the paper's taxonomy."""

    name: str  # registry name, e.g. "move_pen"
    settings: tuple[str, ...]  # spatial settings of the task (paper's Table "Task taxonomy")
    stages: tuple[str, ...]  # stage names, in the task's natural order
    max_steps: int  # default episode length in 25 Hz control steps
    tracked_bodies: tuple[str, ...] = ()  # bodies whose world pose the predicates read
    tracked_joints: tuple[str, ...] = ()  # joints (1-DoF) whose qpos the predicates read

    @abc.abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's fixtures and objects to a spec that holds the robot at the origin."""

    @abc.abstractmethod
    def instruction(self, setting: str) -> str:
        """The language instruction of an episode in ``setting``."""

    @abc.abstractmethod
    def sample_layout(self, key: jax.Array, setting: jax.Array) -> Layout:
        """A random layout for the setting of index ``setting`` (int32 scalar); pure jnp."""

    @abc.abstractmethod
    def conditions(self, view: View, memory: Memory, layout: Layout, xp=np) -> list:
        """Raw stage conditions (one bool scalar per stage, in order) from the sim state."""

    def init_memory(self, layout: Layout, xp=np) -> Memory:
        """Task state the env carries between steps (fixed shapes), at reset."""
        del layout, xp
        return {}

    def update_memory(self, memory: Memory, view: View, layout: Layout, xp=np) -> Memory:
        """Advance the task state after a control step."""
        del view, layout, xp
        return memory

    def mocap_pos(self, memory: Memory, layout: Layout, xp=np) -> dict:
        """Positions {mocap body: [3]} to apply after a step (default: the layout's)."""
        del memory, xp
        return layout["mocap"]

    def setting_index(self, setting: str) -> int:
        """Index of a spatial setting; raises ValueError listing the known ones."""
        if setting not in self.settings:
            raise ValueError(
                f"task {self.name!r} has no spatial setting {setting!r}; "
                f"known: {', '.join(self.settings)}"
            )
        return self.settings.index(setting)

    def stage_flags(
        self, prev, view: View, memory: Memory, layout: Layout, xp=np, *, in_order: bool = False
    ):
        """Latched stage flags [k] after a step (see :func:`latch_stages`)."""
        raw = [xp.asarray(c) for c in self.conditions(view, memory, layout, xp)]
        if len(raw) != len(self.stages):
            raise ValueError(
                f"task {self.name!r}: conditions() gave {len(raw)} values for "
                f"{len(self.stages)} stages"
            )
        return latch_stages(prev, raw, xp, in_order=in_order)


def build_model(task: Task) -> mujoco.MjModel:
    """Compile the task's scene: materials, floor, robot, then the task's pieces."""
    spec = scene.new_scene(task.name)
    task.build(spec)
    return spec.compile()


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Name → index lookups of one compiled task model, shared by both envs."""

    body: dict[str, int]  # tracked body name -> body id
    joint_qpos: dict[str, int]  # tracked joint name -> qpos address
    tcp_site: dict[str, int]  # arm -> gripper site id
    grip_actuator: dict[str, int]  # arm -> gripper actuator id
    base_qpos: np.ndarray  # [3] qpos addresses of base_x, base_y, base_yaw
    base_dof: np.ndarray  # [3] dof addresses of the base joints
    arm_qpos: np.ndarray  # [12] qpos addresses of the arm joints (embodiment order)
    arm_actuator: np.ndarray  # [12] actuator ids of the arm servos
    gripper_actuator: np.ndarray  # [2] actuator ids (left, right)
    base_actuator: np.ndarray  # [3] actuator ids of the base velocity servos
    layout_qpos: dict[str, np.ndarray]  # layout joint -> qpos addresses ([7] free or [1] slide)
    layout_mocap: dict[str, int]  # layout mocap body -> mocap id

    @staticmethod
    def build(model: mujoco.MjModel, task: Task, layout: Layout) -> SceneIndex:
        """Look up every name the env and the task use (``layout`` gives the joint names)."""

        def jnt_qpos(name):
            j = model.joint(name)
            width = {0: 7, 1: 4, 2: 1, 3: 1}[int(model.jnt_type[j.id])]
            return np.arange(j.qposadr[0], j.qposadr[0] + width)

        mocap = {}
        for name in layout["mocap"]:
            mid = int(model.body_mocapid[model.body(name).id])
            if mid < 0:
                raise ValueError(f"task {task.name!r}: layout body {name!r} is not a mocap body")
            mocap[name] = mid
        return SceneIndex(
            body={b: model.body(b).id for b in task.tracked_bodies},
            joint_qpos={j: int(model.joint(j).qposadr[0]) for j in task.tracked_joints},
            tcp_site={
                arm: model.site(s).id for arm, s in zip(embodiment.ARMS, embodiment.GRIPPER_SITES)
            },
            grip_actuator={
                arm: model.actuator(a).id
                for arm, a in zip(embodiment.ARMS, embodiment.GRIPPER_ACTUATORS)
            },
            base_qpos=np.array([model.joint(j).qposadr[0] for j in embodiment.BASE_JOINTS]),
            base_dof=np.array([model.joint(j).dofadr[0] for j in embodiment.BASE_JOINTS]),
            arm_qpos=np.array([model.joint(j).qposadr[0] for j in embodiment.ARM_JOINTS]),
            arm_actuator=np.array([model.actuator(j).id for j in embodiment.ARM_JOINTS]),
            gripper_actuator=np.array([model.actuator(a).id for a in embodiment.GRIPPER_ACTUATORS]),
            base_actuator=np.array([model.actuator(a).id for a in embodiment.BASE_ACTUATORS]),
            layout_qpos={name: jnt_qpos(name) for name in layout["qpos"]},
            layout_mocap=mocap,
        )

    def view(self, data) -> View:
        """The predicates' view of one env's state (``MjData`` or unbatched ``mjx.Data``)."""
        return {
            "body_pos": {b: data.xpos[i] for b, i in self.body.items()},
            "body_quat": {b: data.xquat[i] for b, i in self.body.items()},
            "joint": {j: data.qpos[i] for j, i in self.joint_qpos.items()},
            "tcp": {arm: data.site_xpos[i] for arm, i in self.tcp_site.items()},
            "grip": {arm: data.ctrl[i] for arm, i in self.grip_actuator.items()},
            "base": data.qpos[self.base_qpos],
        }


def layout_structure(task: Task) -> Layout:
    """The layout pytree of ``task`` as shapes and dtypes (no sampling, no compilation), e.g. to
    learn its joint and mocap names."""
    return jax.eval_shape(task.sample_layout, jax.random.key(0), jnp.int32(0))
