"""The simulated tasks as environments: batched MJX (:class:`Env`) and single plain MuJoCo
(:class:`MujocoEnv`), with the same task logic, action semantics and reset distribution.
``MujocoEnv(None)`` is the robot alone on a floor with the same action and state semantics and
no task (teleoperation replay drives it).

Action (``embodiment.ACTION``, absolute, 25 Hz): 12 arm joint position targets, 2 binary gripper
commands (1 = closed), base velocity (v_x, v_y, ω) in the ROBOT frame. Actions are clipped into
the embodiment's limits and the grippers rounded to {0, 1}.

Base: the commanded twist goes through the real base's mode selection and mode kinematics
(``panovla_jax.teleop.base_modes.base_step`` with :data:`BASE_MODES`, the paper's rule: after
each 0.2 s dwell the lowest-cost of spin / dual Ackermann / crab), and the base moves by the
selected mode's executable twist (spin: v = 0; crab: ω = 0; Ackermann: v_y = 0, radius ≥ its
minimum). Idealised: wheel re-steering is instantaneous (a switch takes effect within the
control step) and the wheels do not slip; the planar base joints are driven by velocity servos
at the executed twist. The servos take world rates, so every physics substep rotates the
executed (v_x, v_y) by the current base yaw. The mode, the executed twist and whether the mode
switched are reported (:class:`EnvState` fields, ``MujocoEnv.info``); recorders store the
executed twist as the action, so data and policies only ever see executable commands.

State (``embodiment.STATE``): arm joint positions, the gripper commands currently applied
(1 = closed), and the base pose (x, y, θ) relative to the episode's start pose, expressed in the
start frame (θ wrapped to (-π, π]).

Reset distribution: :class:`Env` splits its rng into one key per env (:func:`env_keys`); env ``i``
draws its spatial setting (unless fixed) and its layout from ``keys[i]``. ``MujocoEnv.reset(key)``
does the same with one such key, so ``MujocoEnv.reset(env_keys(rng, n)[i])`` starts from exactly
env ``i``'s initial state.

Episodes: each stage flag is latched when its condition first holds, independently of the
others, as the paper credits stages (``sim.tasks.base.latch_stages``; ``in_order_stages=True``
keeps the stricter in-order crediting); ``success`` is "every stage complete", ``done`` is
success or ``t >= max_steps``. Done envs keep simulating
(their flags stay latched); callers that want fresh episodes call ``reset`` again.

Shapes: ``n`` envs, ``k`` stages.
"""

from __future__ import annotations

import functools
import sys
import types
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from panovla_jax import embodiment
from panovla_jax.robot import mjcf as robot_mjcf
from panovla_jax.robot import robot_model
from panovla_jax.teleop import base_modes
from sim import scene
from sim.render import (
    DEFAULT_FISHEYE_FOV_DEG,
    PANO_SOURCES,
    CameraSpec,
    FisheyePano,
    Renderer,
    fisheye_size_for,
)
from sim.tasks import get_task
from sim.tasks.base import SceneIndex, Task, build_model, layout_structure

# The simulated base's mode switching: the real base's rule and defaults (no cost filter, which
# needs state the pure step does not carry).
BASE_MODES = base_modes.ModeConfig()
INITIAL_MODE = base_modes.MODE_INDEX[BASE_MODES.initial_mode]


def base_mode_step(mode, since, t, command, xp=np):
    """Mode selection + execution of one control step of one env (or a batch, [...]).

    Args: mode [...] int (``base_modes.MODE_INDEX``), since [...] int control step at which it
      was selected (-1: not yet), t [...] int the step being taken, command [..., 3] robot-frame
      twist.
    Returns: (mode, since, twist [..., 3] executed, switched [...] bool).
    """
    since = xp.asarray(since)
    elapsed = xp.where(since < 0, base_modes.FRESH, (t - since) * embodiment.CONTROL_DT)
    mode, restart, twist, switched = base_modes.base_step(
        mode, elapsed, xp.asarray(command, xp.float32), BASE_MODES, xp
    )
    return mode, xp.where(restart, t, since).astype(xp.int32), twist, switched


def env_keys(rng: jax.Array, num_envs: int) -> jax.Array:
    """The per-env reset keys [n] that :meth:`Env.reset` derives from ``rng``."""
    return jax.random.split(rng, num_envs)


def _wrap(angle, xp):
    return xp.arctan2(xp.sin(angle), xp.cos(angle))


# What SceneIndex.build reads of a task, for the task-free robot: nothing tracked, no layout.
_NO_TASK = types.SimpleNamespace(name="robot", tracked_bodies=(), tracked_joints=())
_NO_LAYOUT = {"qpos": {}, "mocap": {}}


class TaskSim:
    """Everything both envs share about one task: model, name lookups, reset and action logic.

    ``task`` None is the robot alone on a floor (``panovla_jax.robot.robot_model``): the same
    action and state logic, no stages, no episode limit unless ``max_steps`` sets one.
    """

    def __init__(
        self,
        task: Task | None,
        *,
        setting: str | None,
        max_steps: int | None,
        in_order_stages: bool = False,
    ):
        self.task = task
        self.in_order_stages = bool(in_order_stages)  # credit stage k only after 0..k-1
        if task is None:
            if setting is not None:
                raise ValueError(f"setting {setting!r} needs a task")
            self.model = robot_model()
            self.index = SceneIndex.build(self.model, _NO_TASK, _NO_LAYOUT)
        else:
            self.model = _compiled_model(task.name)
            self.index = SceneIndex.build(self.model, task, layout_structure(task))
        self.fixed_setting = None if setting is None else task.setting_index(setting)
        if max_steps is None:
            max_steps = sys.maxsize if task is None else task.max_steps
        self.max_steps = int(max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        self.substeps = round(embodiment.CONTROL_DT / self.model.opt.timestep)
        if abs(self.substeps * self.model.opt.timestep - embodiment.CONTROL_DT) > 1e-9:
            raise ValueError(
                f"physics timestep {self.model.opt.timestep} does not divide the control period "
                f"{embodiment.CONTROL_DT}"
            )
        self.qpos0 = robot_mjcf.home_qpos(self.model)  # [nq]
        self.ctrl0 = robot_mjcf.home_ctrl(self.model)  # [nu]
        # Mocap bodies in mocap-id order (the order of data.mocap_pos rows).
        mocap_bodies = np.flatnonzero(self.model.body_mocapid >= 0)
        mocap_bodies = mocap_bodies[np.argsort(self.model.body_mocapid[mocap_bodies])]
        self.mocap_pos0 = np.array(self.model.body_pos[mocap_bodies]).reshape(-1, 3)
        self.mocap_quat0 = np.array(self.model.body_quat[mocap_bodies]).reshape(-1, 4)
        # [ngeom] uint8; the bare robot has no scene classes (the renderer's default applies).
        self.geom_class = None if task is None else scene.geom_classes(self.model)

    # ---- reset ---------------------------------------------------------------------------
    def draw(self, key: jax.Array, setting: jax.Array | int | None = None):
        """(setting index, layout) of one env from its key; pure jnp.

        ``setting``: the setting index to use (an int32 that may be traced; -1 means draw one
        uniformly); None means the env's fixed setting, or a drawn one when it has none.
        """
        if setting is None:
            setting = -1 if self.fixed_setting is None else self.fixed_setting
        k_setting, k_layout = jax.random.split(key)
        drawn = jax.random.randint(k_setting, (), 0, len(self.task.settings))
        setting = jnp.where(jnp.asarray(setting) >= 0, jnp.asarray(setting, jnp.int32), drawn)
        return setting, self.task.sample_layout(k_layout, setting)

    def initial(self, layout, xp=np):
        """(qpos [nq], ctrl [nu], mocap_pos [nmocap, 3]) of the layout."""
        qpos = xp.asarray(self.qpos0)
        mocap = xp.asarray(self.mocap_pos0)
        qpos = _set(qpos, self.index.base_qpos, layout["base"], xp)
        for name, adr in self.index.layout_qpos.items():
            qpos = _set(qpos, adr, layout["qpos"][name], xp)
        for name, mid in self.index.layout_mocap.items():
            mocap = _set(mocap, mid, layout["mocap"][name], xp)
        return qpos, xp.asarray(self.ctrl0), mocap

    # ---- step ----------------------------------------------------------------------------
    def action_ctrl(self, ctrl, action, xp=np):
        """ctrl [nu] with the arm targets and gripper commands of a clipped action [17]."""
        ctrl = _set(ctrl, self.index.arm_actuator, action[embodiment.ACTION.arm], xp)
        return _set(ctrl, self.index.gripper_actuator, action[embodiment.ACTION.gripper], xp)

    def base_ctrl(self, ctrl, qpos, twist, xp=np):
        """ctrl [nu] with the base servos set to the world rates of the robot-frame ``twist``
        [3] (the executed one, after mode selection)."""
        world = world_rates(qpos[self.index.base_qpos[2]], twist, xp)
        return _set(ctrl, self.index.base_actuator, xp.stack(world), xp)

    def state(self, qpos, ctrl, start_pose, xp=np):
        """The 17-D proprioceptive state (``embodiment.STATE``) of one env."""
        base = qpos[self.index.base_qpos]
        d = base[:2] - start_pose[:2]
        c, s = xp.cos(start_pose[2]), xp.sin(start_pose[2])
        rel = xp.stack(
            [c * d[0] + s * d[1], -s * d[0] + c * d[1], _wrap(base[2] - start_pose[2], xp)]
        )
        return xp.concatenate(
            [qpos[self.index.arm_qpos], ctrl[self.index.gripper_actuator], rel]
        ).astype(xp.float32)

    def privileged_state(self, data, xp=np):
        """The task's tracked bodies' positions in the robot's current base frame, metres:
        [3 * len(task.tracked_bodies)] float32 (x forward, y left, z up from the base joint).

        Not an observation a real robot has: the privileged input of the learning diagnostic
        that separates the learner from the vision (experiments/RESULTS.md).
        """
        base = data.qpos[self.index.base_qpos]
        c, s = xp.cos(base[2]), xp.sin(base[2])
        ids = np.array(list(self.index.body.values()), np.int64)
        d = xp.asarray(data.xpos)[ids]  # [k, 3] world
        dx, dy = d[:, 0] - base[0], d[:, 1] - base[1]
        rel = xp.stack([c * dx + s * dy, -s * dx + c * dy, d[:, 2]], axis=-1)
        return rel.reshape(-1).astype(xp.float32)

    def progress(self, data, stages, memory, layout, xp=np):
        """(stages [k], memory, mocap_pos [nmocap, 3]) after a step of one env."""
        if self.task is None:
            return stages, memory, data.mocap_pos
        view = self.index.view(data)
        memory = self.task.update_memory(memory, view, layout, xp)
        stages = self.task.stage_flags(
            stages, view, memory, layout, xp, in_order=self.in_order_stages
        )
        mocap = data.mocap_pos
        for name, pos in self.task.mocap_pos(memory, layout, xp).items():
            mocap = _set(mocap, self.index.layout_mocap[name], pos, xp)
        return stages, memory, mocap


def world_rates(yaw, v, xp=np):
    """World-frame base rates (ẋ, ẏ, ψ̇) of the robot-frame command ``v`` = (v_x, v_y, ω)."""
    c, s = xp.cos(yaw), xp.sin(yaw)
    return c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]


def _set(arr, idx, value, xp):
    if xp is np:
        arr = np.array(arr, copy=True)
        arr[idx] = value
        return arr
    return arr.at[idx].set(value)


@functools.cache
def _compiled_model(task_name: str) -> mujoco.MjModel:
    return build_model(get_task(task_name))


@functools.cache
def _jitted_draw(task_name: str):
    sim = TaskSim(get_task(task_name), setting=None, max_steps=None)
    return jax.jit(sim.draw)


@struct.dataclass
class EnvState:
    """Batched env state (a pytree; every leaf has a leading [n] env axis)."""

    data: mjx.Data  # MJX physics state
    obs: dict  # "state": [n, 17]; with rendering, "images": {camera: {"rgb", "depth", "seg"}}
    stages: jax.Array  # [n, k] bool latched stage flags (independent, or in order if so built)
    success: jax.Array  # [n] bool every stage complete
    done: jax.Array  # [n] bool success or t >= max_steps
    t: jax.Array  # [n] int32 control steps taken
    setting: jax.Array  # [n] int32 spatial setting index (task.settings)
    start_pose: jax.Array  # [n, 3] world base pose at reset (x, y, yaw)
    layout: dict  # the sampled layouts (Layout pytree)
    memory: dict  # task memory (e.g. which stains are wiped)
    base_mode: jax.Array  # [n] int32 base mode executing (base_modes.MODE_INDEX)
    mode_since: jax.Array  # [n] int32 control step the mode was selected at (-1: not yet)
    base_twist: jax.Array  # [n, 3] robot-frame twist the base executed in the last step
    mode_switched: jax.Array  # [n] bool the mode changed in the last step


class Env:
    """Batched MJX env of one task; ``reset`` and ``step`` are pure and jittable.

    Args:
      task_name: a registered task (``sim.tasks.TASKS``).
      num_envs: n, the number of envs stepped together (vmapped).
      setting: fix every env to this spatial setting; None draws one per env at reset.
      max_steps: episode length in control steps (default: the task's).
      render: add camera images to the observations (sim/render.py ray caster).
      image_size: side of the square local views (pixels).
      pano_height: ERP panorama height H (the panorama is [H, 2H]).
      local_cameras: which local cameras to render.
      in_order_stages: credit a stage only once all earlier ones are (default: independently).
      pano_source: "direct" (ray-cast ERP) or "fisheye" (the robot's dual-fisheye path, see
        :func:`make_renderer`).
    """

    def __init__(
        self,
        task_name: str,
        *,
        num_envs: int,
        setting: str | None = None,
        max_steps: int | None = None,
        render: bool = False,
        image_size: int = 224,
        pano_height: int = 128,
        local_cameras: Sequence[str] = embodiment.LOCAL_CAMERAS,
        in_order_stages: bool = False,
        pano_source: str = "direct",
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.sim = TaskSim(
            get_task(task_name),
            setting=setting,
            max_steps=max_steps,
            in_order_stages=in_order_stages,
        )
        self.task = self.sim.task
        self.mj_model = self.sim.model
        self.mjx_model = mjx.put_model(self.mj_model)
        self.renderer = None
        if render:
            self.renderer = make_renderer(
                self.mj_model,
                self.sim.geom_class,
                image_size,
                pano_height,
                local_cameras,
                pano_source=pano_source,
            )

    @property
    def num_stages(self) -> int:
        return len(self.task.stages)

    def instructions(self, state: EnvState) -> list[str]:
        """The language instruction of each env's episode (from its spatial setting)."""
        return [
            self.task.instruction(self.task.settings[int(i)]) for i in np.asarray(state.setting)
        ]

    def reset(self, rng: jax.Array) -> EnvState:
        """Fresh episodes for all n envs from one rng key."""
        return jax.vmap(self._reset_one)(env_keys(rng, self.num_envs))

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One 25 Hz control step of all envs; ``action`` [n, 17] absolute."""
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (self.num_envs, embodiment.ACTION_DIM):
            raise ValueError(
                f"action must be [{self.num_envs}, {embodiment.ACTION_DIM}], got {action.shape}"
            )
        return jax.vmap(self._step_one)(state, embodiment.clip_action(action, jnp))

    def _reset_one(self, key):
        sim = self.sim
        setting, layout = sim.draw(key)
        qpos, ctrl, mocap = sim.initial(layout, jnp)
        data = mjx.make_data(self.mjx_model)
        data = data.replace(
            qpos=qpos.astype(data.qpos.dtype),
            ctrl=ctrl.astype(data.ctrl.dtype),
            mocap_pos=mocap.astype(data.mocap_pos.dtype),
            mocap_quat=jnp.asarray(sim.mocap_quat0, data.mocap_quat.dtype),
        )
        # Positions only (bodies, sites, geoms, cameras): all the predicates and the cameras
        # read; the first step's mjx.step computes everything else (as mj_step does).
        data = mjx.camlight(self.mjx_model, mjx.kinematics(self.mjx_model, data))
        memory = self.task.init_memory(layout, jnp)
        stages0 = jnp.zeros(len(self.task.stages), bool)
        stages, memory, mocap = sim.progress(data, stages0, memory, layout, jnp)
        data = data.replace(mocap_pos=mocap)
        start = layout["base"].astype(jnp.float32)
        base = (jnp.int32(INITIAL_MODE), jnp.int32(-1), jnp.zeros(3, jnp.float32), jnp.bool_(False))
        return self._finish(data, stages, memory, layout, setting, start, jnp.int32(0), base)

    def _step_one(self, state: EnvState, action):
        sim = self.sim
        data = state.data.replace(ctrl=sim.action_ctrl(state.data.ctrl, action, jnp))
        base = base_mode_step(
            state.base_mode, state.mode_since, state.t, action[embodiment.ACTION.base], jnp
        )
        twist = base[2]

        def substep(_, d):
            d = d.replace(ctrl=sim.base_ctrl(d.ctrl, d.qpos, twist, jnp))
            return mjx.step(self.mjx_model, d)

        data = jax.lax.fori_loop(0, sim.substeps, substep, data)
        stages, memory, mocap = sim.progress(data, state.stages, state.memory, state.layout, jnp)
        data = data.replace(mocap_pos=mocap)
        return self._finish(
            data, stages, memory, state.layout, state.setting, state.start_pose, state.t + 1, base
        )

    def _finish(self, data, stages, memory, layout, setting, start, t, base):
        obs = {"state": self.sim.state(data.qpos, data.ctrl, start, jnp)}
        if self.renderer is not None:
            obs["images"] = self.renderer.render(data)
        success = jnp.all(stages)
        return EnvState(
            data=data,
            obs=obs,
            stages=stages,
            success=success,
            done=jnp.logical_or(success, t >= self.sim.max_steps),
            t=t,
            setting=setting,
            start_pose=start,
            layout=layout,
            memory=memory,
            base_mode=base[0],
            mode_since=base[1],
            base_twist=base[2],
            mode_switched=base[3],
        )


FISHEYE_CAMERA = f"{embodiment.PANO_CAMERA}_fisheye"  # output key of the raw fisheye pair


def make_renderer(
    mj_model,
    geom_class,
    image_size,
    pano_height,
    local_cameras,
    *,
    pano_source: str = "direct",
    fisheye_size: int | None = None,
    fisheye_fov_deg: float = DEFAULT_FISHEYE_FOV_DEG,
    keep_fisheye: bool = False,
):
    """The ray-cast renderer of the local views (pinhole) and the ERP panorama.

    ``pano_source``: "direct" ray-casts the ERP; "fisheye" renders the robot's dual-fisheye
    pair (lens side ``fisheye_size``, default ``render.fisheye_size_for(pano_height)``; each
    lens ``fisheye_fov_deg``) and stitches the ERP with ``spherical.dual_fisheye_to_erp``
    (:class:`sim.render.FisheyePano`); ``keep_fisheye`` also returns the raw pair under
    :data:`FISHEYE_CAMERA`. Either way the result has the same ERP entry.
    """
    if pano_source not in PANO_SOURCES:
        raise ValueError(f"pano_source must be one of {PANO_SOURCES}, got {pano_source!r}")
    cams = [
        CameraSpec(name, kind="pinhole", height=image_size, width=image_size)
        for name in local_cameras
    ]
    pano = embodiment.PANO_CAMERA
    if pano_source == "direct":
        cams.append(CameraSpec(pano, kind="erp", height=pano_height, width=2 * pano_height))
        return Renderer(mj_model, cams, geom_class=geom_class)
    size = fisheye_size or fisheye_size_for(pano_height, fisheye_fov_deg)
    cams.append(
        CameraSpec(
            FISHEYE_CAMERA,
            kind="dual_fisheye",
            height=size,
            width=size,
            fovy=fisheye_fov_deg,
            frame=pano,
        )  # fmt: skip
    )
    return FisheyePano(
        Renderer(mj_model, cams, geom_class=geom_class),
        pano_name=pano,
        fisheye_name=FISHEYE_CAMERA,
        pano_height=pano_height,
        fov_deg=fisheye_fov_deg,
        keep_fisheye=keep_fisheye,
    )


class MujocoEnv:
    """Single-env plain-MuJoCo twin of :class:`Env` (same task logic and reset distribution).

    Attributes after :meth:`reset`: ``model``, ``data`` (MjModel / MjData), ``layout`` (numpy
    Layout), ``memory``, ``stages`` [k] bool, ``stage_frames`` [k] int (first control step at
    which each stage was complete, -1 if not yet), ``t``, ``success``, ``done``, ``setting``
    (name), ``instruction``, ``start_pose`` [3], ``info`` (the base after the last step:
    ``"base_mode"`` name, ``"base_mode_index"``, ``"base_twist"`` [3] executed, robot frame,
    ``"mode_switched"``).

    ``task_name`` None: the robot alone on a floor, reset to its home pose at the origin (no
    stages: never ``success``; ``setting`` and ``instruction`` are None).
    """

    def __init__(
        self,
        task_name: str | None,
        *,
        setting: str | None = None,
        max_steps: int | None = None,
        in_order_stages: bool = False,
    ):
        task = None if task_name is None else get_task(task_name)
        self.sim = TaskSim(
            task, setting=setting, max_steps=max_steps, in_order_stages=in_order_stages
        )
        self.task = self.sim.task
        self.model = self.sim.model
        self.data = mujoco.MjData(self.model)
        self._draw = None if task is None else _jitted_draw(task_name)
        self.index = self.sim.index
        self.layout = None

    def reset(self, key: jax.Array | int = 0, setting: str | None = None) -> dict:
        """Start an episode from an env key (as :func:`env_keys` gives) or an int seed.

        An int seed stands for ``jax.random.key(seed)``. ``setting`` overrides the env's spatial
        setting for this episode. Returns the observation dict.
        """
        if self.task is None:
            return self._reset_robot()
        if isinstance(key, int | np.integer):
            key = jax.random.key(int(key))
        if setting is not None:
            fixed = self.task.setting_index(setting)
        else:
            fixed = -1 if self.sim.fixed_setting is None else self.sim.fixed_setting
        setting, layout = self._draw(key, jnp.int32(fixed))
        self.layout = jax.tree.map(lambda x: np.asarray(x, np.float64), layout)
        self.setting_index = int(setting)
        self.setting = self.task.settings[self.setting_index]
        self.instruction = self.task.instruction(self.setting)
        qpos, ctrl, mocap = self.sim.initial(self.layout, np)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = qpos
        self.data.ctrl[:] = ctrl
        self.data.mocap_pos[:] = mocap
        self.data.mocap_quat[:] = self.sim.mocap_quat0
        mujoco.mj_forward(self.model, self.data)
        self.start_pose = np.asarray(self.layout["base"], np.float32).astype(np.float64)
        self.memory = self.task.init_memory(self.layout, np)
        self.stages = np.zeros(len(self.task.stages), bool)
        self.stage_frames = np.full(len(self.task.stages), -1, np.int64)
        self.t = 0
        self._mode, self._mode_since = INITIAL_MODE, -1
        self._set_info(np.zeros(3), False)
        self._progress()
        return self.obs()

    def _reset_robot(self) -> dict:
        """The task-free reset: home pose at the origin, nothing drawn."""
        self.layout = {"base": np.zeros(3), **_NO_LAYOUT}
        self.setting_index, self.setting, self.instruction = -1, None, None
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self.sim.qpos0
        self.data.ctrl[:] = self.sim.ctrl0
        mujoco.mj_forward(self.model, self.data)
        self.start_pose = np.zeros(3)
        self.memory = {}
        self.stages = np.zeros(0, bool)
        self.stage_frames = np.zeros(0, np.int64)
        self.t = 0
        self._mode, self._mode_since = INITIAL_MODE, -1
        self._set_info(np.zeros(3), False)
        return self.obs()

    def step(self, action) -> dict:
        """One 25 Hz control step; ``action`` [17] absolute. Returns the observation dict."""
        if self.layout is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, np.float64)
        if action.shape != (embodiment.ACTION_DIM,):
            raise ValueError(f"action must be [{embodiment.ACTION_DIM}], got {action.shape}")
        action = embodiment.clip_action(action, np)
        self.data.ctrl[:] = self.sim.action_ctrl(self.data.ctrl, action, np)
        mode, self._mode_since, v, switched = base_mode_step(
            self._mode, self._mode_since, self.t, action[embodiment.ACTION.base], np
        )
        self._mode = int(mode)
        v = np.asarray(v, np.float64)
        self._set_info(v, bool(switched))
        # The same rates as TaskSim.base_ctrl, written into ctrl in place (this loop is hot).
        yaw_adr, act = self.index.base_qpos[2], self.index.base_actuator
        for _ in range(self.sim.substeps):
            self.data.ctrl[act] = world_rates(self.data.qpos[yaw_adr], v, np)
            mujoco.mj_step(self.model, self.data)
        self.t += 1
        self._progress()
        return self.obs()

    def preview_base(self, command) -> np.ndarray:
        """The robot-frame twist [3] the next :meth:`step` would execute for the base command
        ``command`` [3] (mode selection included; nothing changes)."""
        command = np.clip(
            np.asarray(command, np.float64),
            embodiment.ACTION_LOWER[embodiment.ACTION.base],
            embodiment.ACTION_UPPER[embodiment.ACTION.base],
        )
        _, _, twist, _ = base_mode_step(self._mode, self._mode_since, self.t, command, np)
        return np.asarray(twist, np.float64)

    def _set_info(self, twist, switched: bool):
        self.info = {
            "base_mode": base_modes.MODE_ORDER[self._mode].value,
            "base_mode_index": self._mode,
            "base_twist": np.array(twist, np.float64),
            "mode_switched": switched,
        }

    def _progress(self):
        stages, self.memory, mocap = self.sim.progress(
            self.data, self.stages, self.memory, self.layout, np
        )
        newly = stages & ~self.stages
        self.stage_frames[newly] = self.t
        self.stages = np.asarray(stages, bool)
        self.data.mocap_pos[:] = mocap

    def obs(self) -> dict:
        """{"state": [17] float32}."""
        return {"state": self.sim.state(self.data.qpos, self.data.ctrl, self.start_pose, np)}

    def privileged_state(self) -> np.ndarray:
        """:meth:`TaskSim.privileged_state` of the current state."""
        return self.sim.privileged_state(self.data, np)

    def view(self) -> dict:
        """The predicates' view of the current state (numpy), e.g. for experts."""
        return self.sim.index.view(self.data)

    @property
    def success(self) -> bool:
        return self.task is not None and bool(self.stages.all())

    @property
    def done(self) -> bool:
        return self.success or self.t >= self.sim.max_steps
