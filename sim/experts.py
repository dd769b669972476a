"""Scripted experts: solve each task from privileged state in the plain-MuJoCo env.

An expert reads object poses straight from ``MujocoEnv`` (the privileged state) and emits the
env's 17-D absolute action at 25 Hz. Each is a script of motion primitives, written as Python
generators that yield one action per control step:

- ``drive``: takes the base to a world pose (x, y, yaw) in motions one base mode executes
  exactly (the simulated base, like the real one, runs one of spin / dual Ackermann / crab at a
  time): spin in place to the goal yaw, then translate with the yaw held (ω = 0: crab, or
  Ackermann when the offset is straight ahead), re-spinning only if the yaw drifts out of a
  band; each phase is a P-controller on the remaining error. The arm targets stay put, so a
  held object (or a grasped curtain handle, or a cloth pressed on a table) travels with the
  base;
- ``move_tcp``: a straight-line Cartesian motion of one gripper's tool-centre point (position
  interpolated, orientation slerped) at a capped speed, with joint targets from mink
  differential IK on the robot's own model (base and the other arm frozen, joint limits on);
- ``grip`` / ``hold``: change a gripper command and wait;
- ``crab``: sideways at a fixed v_y (ω = 0) until a condition holds.

:func:`run_episode` records the twist the env's base executed (after mode selection) as the
action's base part, so demonstrations only hold commands the base can execute.

Targets come from the scene at the moment a primitive starts, so the scripts adapt to the
randomised layouts. Shapes: actions are [17] float32 in ``embodiment.ACTION`` layout.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Iterator

import mink
import numpy as np

from panovla_jax import embodiment
from panovla_jax.robot import mjcf as robot_mjcf
from sim.env import MujocoEnv
from sim.tasks import move_block, move_pen, open_curtain, wipe_table
from sim.tasks.base import quat_yaw

DT = embodiment.CONTROL_DT
ARM_MOUNT_Y = {arm: robot_mjcf.ARM_MOUNT_POS[arm][1] for arm in embodiment.ARMS}
# Where (base frame) the experts like to grasp from above: in front of the arm's mount.
REACH_X = 0.52
# The largest standoff offset (m): the arm's comfortable reach around REACH_X.
MAX_STANDOFF = 0.08
# The largest detour offset (m): a few times the 2-5 cm stop errors of cloned policies.
MAX_DETOUR = 0.1
# What a detour's drive records (Expert.drive): "goal", the command toward the real goal from
# each state reached (DART's split), or "executed", the detour itself (a recovery the
# demonstration really makes).
DETOUR_LABELS = ("goal", "executed")
# Control steps a top-down pick holds at the grasp pose before the gripper closes: the default,
# and the most an expert may be given (2 s).
GRASP_DWELL = 3
MAX_GRASP_DWELL = 50
# The largest inset (m): the target may sit this far inside its arm's mount line, toward the
# robot's centreline (0.15 m: halfway between the arms).
MAX_INSET = min(abs(y) for y in ARM_MOUNT_Y.values())
# Per-step cap of an arm joint target change: the embodiment's joint speed limit.
MAX_JOINT_STEP = embodiment.PIPER_JOINT_VELOCITY_LIMIT * DT


@dataclasses.dataclass(frozen=True)
class ActionNoise:
    """Gaussian noise added to the expert's commands before the env executes them (DART,
    Laskey et al. 2017): the recorded action stays the expert's own, so the data show the
    expert's corrections from the states its perturbed execution reaches, the states a learned
    policy's small errors lead to. Grippers are never perturbed.

    White noise (``tau`` = 0) of a few cm/s averages out within a few steps: the base strays by
    millimetres, while a cloned policy's base errors are biases held over whole chunks that
    add up to centimetres (experiments/RESULTS.md). ``tau`` > 0 makes every component an
    Ornstein-Uhlenbeck process of the same stationary std, and ``base_relative`` adds a
    perturbation of the linear twist proportional to its speed (in both directions, so a
    straight drive drifts sideways too), which vanishes as the expert settles on its goal and
    so never keeps it from reaching its tolerance.
    """

    arm: float = 0.0  # rad, per-step std of each arm joint target
    base_linear: float = 0.0  # m/s, per-step std of v_x and v_y
    base_angular: float = 0.0  # rad/s, per-step std of ω
    base_relative: float = 0.0  # std of the linear twist's perturbation per unit of its speed
    tau: float = 0.0  # s, correlation time of every component (0 = independent per step)

    # The short names of the keyed form of ``parse``, one per field.
    KEYS = {"arm": "arm", "linear": "base_linear", "angular": "base_angular",
            "relative": "base_relative", "tau": "tau"}  # fmt: skip

    def __post_init__(self):
        for name in self.KEYS.values():
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"action noise {name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def parse(cls, text: str) -> ActionNoise:
        """``"ARM,LINEAR,ANGULAR"`` (e.g. ``"0.02,0.02,0.1"``) or the keyed form
        ``"linear=0.02,relative=0.3,tau=0.5"`` (keys arm, linear, angular, relative, tau;
        missing ones are 0) → ActionNoise."""
        parts = [p.strip() for p in text.split(",")]
        if any("=" in p for p in parts):
            values = {}
            for part in parts:
                key, _, value = part.partition("=")
                if key not in cls.KEYS:
                    raise ValueError(
                        f"action noise key must be one of {', '.join(cls.KEYS)}, got {key!r} "
                        f"in {text!r}"
                    )
                try:
                    values[cls.KEYS[key]] = float(value)
                except ValueError:
                    raise ValueError(
                        f"action noise {key} must be a number, got {value!r} in {text!r}"
                    ) from None
            return cls(**values)
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if len(values) != 3:
            raise ValueError(
                f"action noise must be three numbers ARM,LINEAR,ANGULAR (rad, m/s, rad/s) or "
                f"KEY=VALUE pairs (keys {', '.join(cls.KEYS)}), got {text!r}"
            )
        return cls(*values)

    @property
    def active(self) -> bool:
        return any(getattr(self, n) > 0 for n in self.KEYS.values() if n != "tau")

    def sigma(self) -> np.ndarray:
        """Per-dimension std [17] in the action layout (the additive part)."""
        out = np.zeros(embodiment.ACTION_DIM)
        out[embodiment.ACTION.arm] = self.arm
        base = embodiment.ACTION.base
        out[base] = (self.base_linear, self.base_linear, self.base_angular)
        return out

    def sampler(self, rng: np.random.Generator):
        """A fresh episode's perturbation: ``perturb(action [17]) -> command [17]`` float32,
        stateful when ``tau`` > 0 (call once per control step, in order)."""
        sigma = self.sigma()
        lin = embodiment.ACTION.base.start + np.arange(2)
        # Per-step decay of the OU processes; a = 0 is independent noise.
        a = float(np.exp(-DT / self.tau)) if self.tau > 0 else 0.0
        b = float(np.sqrt(1.0 - a * a))
        state = {"add": None, "rel": None}

        def step(name, shape):
            fresh = rng.normal(size=shape)
            state[name] = fresh if state[name] is None else a * state[name] + b * fresh
            return state[name]

        def perturb(action):
            action = np.asarray(action, np.float32)
            command = action + step("add", action.shape) * sigma
            if self.base_relative > 0:
                speed = float(np.linalg.norm(action[lin]))
                command[lin] += speed * self.base_relative * step("rel", (2,))
            return command.astype(np.float32)

        return perturb


def wrap(angle):
    """Angle wrapped into [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def topdown_rotation(finger_dir_xy) -> np.ndarray:
    """Site rotation [3, 3] approaching straight down with the fingers opening along a
    horizontal direction (site z = -world z, site y = the finger direction)."""
    y = np.array([finger_dir_xy[0], finger_dir_xy[1], 0.0])
    y /= np.linalg.norm(y)
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([np.cross(y, z), y, z], axis=1)


def forward_rotation(yaw: float) -> np.ndarray:
    """Site rotation approaching horizontally along ``yaw``, fingers opening horizontally."""
    z = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    y = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    return np.stack([np.cross(y, z), y, z], axis=1)


def yaw_of_rotation(rot: np.ndarray) -> float:
    """Angle of the site y axis (finger direction) in the world xy plane."""
    return float(np.arctan2(rot[1, 1], rot[0, 1]))


class ArmIK:
    """Differential IK (mink) of one arm's TCP site on the robot-only model."""

    def __init__(self):
        self.model = robot_mjcf.robot_model()
        self.configuration = mink.Configuration(self.model)
        self._q = robot_mjcf.home_qpos(self.model)
        self._base_qpos = np.array([self.model.joint(j).qposadr[0] for j in embodiment.BASE_JOINTS])
        self._arm_qpos = np.array([self.model.joint(j).qposadr[0] for j in embodiment.ARM_JOINTS])
        self._tasks, self._freeze = {}, {}
        for arm in embodiment.ARMS:
            frame = mink.FrameTask(
                f"{arm}_gripper_site", "site", position_cost=1.0, orientation_cost=0.3
            )
            posture = mink.PostureTask(self.model, cost=1e-3)
            posture.set_target(self._q)
            self._tasks[arm] = (frame, posture)
            moving = {self.model.joint(j).dofadr[0] for j in embodiment.arm_joint_names(arm)}
            frozen = [i for i in range(self.model.nv) if i not in moving]
            self._freeze[arm] = mink.DofFreezingTask(self.model, dof_indices=frozen)
        self._limits = [mink.ConfigurationLimit(self.model)]

    def _load(self, base_pose, arm_q):
        q = self._q.copy()
        q[self._base_qpos] = base_pose
        q[self._arm_qpos] = arm_q
        self.configuration.update(q)

    def tcp(self, arm: str, base_pose, arm_q) -> tuple[np.ndarray, np.ndarray]:
        """World (position [3], rotation [3, 3]) of the TCP for the given base and arm joints."""
        self._load(base_pose, arm_q)
        pose = self.configuration.get_transform_frame_to_world(f"{arm}_gripper_site", "site")
        return pose.translation(), pose.rotation().as_matrix()

    def solve(self, arm, base_pose, arm_q, pos, rot, iterations: int = 4) -> np.ndarray:
        """Arm joint targets [12] moving ``arm``'s TCP toward (pos, rot), from ``arm_q`` [12]."""
        self._load(base_pose, arm_q)
        frame, posture = self._tasks[arm]
        frame.set_target(
            mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), np.asarray(pos))
        )
        for _ in range(iterations):
            v = mink.solve_ik(
                self.configuration, [frame, posture], 1.0, solver="daqp", damping=1e-3,
                limits=self._limits, constraints=[self._freeze[arm]],
            )  # fmt: skip
            self.configuration.integrate_inplace(v, 1.0)
        return self.configuration.q[self._arm_qpos].copy()


class Expert(abc.ABC):
    """Base class: the motion primitives and the action bookkeeping of a scripted expert."""

    def __init__(
        self, env: MujocoEnv, ik: ArmIK | None = None, standoff: float = 0.0,
        detour: float = 0.0, detour_labels: str = "goal", grasp_dwell: int = GRASP_DWELL,
        inset: float = 0.0,
    ):  # fmt: skip
        if not 0.0 <= standoff <= MAX_STANDOFF:
            raise ValueError(f"standoff must be in [0, {MAX_STANDOFF}] m, got {standoff}")
        if not 0.0 <= detour <= MAX_DETOUR:
            raise ValueError(f"detour must be in [0, {MAX_DETOUR}] m, got {detour}")
        if detour_labels not in DETOUR_LABELS:
            raise ValueError(
                f"detour_labels must be one of {', '.join(DETOUR_LABELS)}, got {detour_labels!r}"
            )
        if not (isinstance(grasp_dwell, int) and 0 <= grasp_dwell <= MAX_GRASP_DWELL):
            raise ValueError(
                f"grasp_dwell must be an int in [0, {MAX_GRASP_DWELL}] steps, got {grasp_dwell!r}"
            )
        if not 0.0 <= inset <= MAX_INSET:
            raise ValueError(f"inset must be in [0, {MAX_INSET:g}] m, got {inset}")
        self.env = env
        self.ik = ik or ArmIK()
        # Steps at the grasp pose before the close. A cloned policy whose descent lags its
        # gripper by more than this closes above the object (experiments/RESULTS.md, P26).
        self.grasp_dwell = grasp_dwell
        # m: each pick/place drive goal is moved by up to this, forward and sideways in the
        # base frame (uniform), so that the arm reaches from varied base poses (see stop_for).
        self.standoff = float(standoff)
        # m: each stop puts the target this far inside its arm's mount line (see stop_for).
        self.inset = float(inset)
        # m: each drive first settles on a decoy goal up to this far from its goal (see drive).
        self.detour = float(detour)
        self.detour_labels = detour_labels
        # The base command to record instead of the executed one, while a detour is executed.
        self.base_label: np.ndarray | None = None
        self._plan: Iterator[np.ndarray] | None = None
        self._rng: np.random.Generator | None = None

    # ---- public --------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator | None = None) -> None:
        """Start a new script; call after ``env.reset``. ``rng`` draws the standoff and detour
        offsets (required when either is > 0)."""
        if (self.standoff > 0 or self.detour > 0) and rng is None:
            raise ValueError("an expert with a standoff or a detour needs an rng at reset")
        self._rng = rng
        d, idx = self.env.data, self.env.index
        self.q = np.array(d.qpos[idx.arm_qpos], dtype=np.float64)  # arm joint targets [12]
        self.grip = np.zeros(2)  # gripper commands (left, right)
        self.base_cmd = np.zeros(3)
        self.base_label = None
        self._plan = self.script()
        self.finished = False

    def act(self) -> np.ndarray:
        """The next action [17]; holds still once the script has run out."""
        if self._plan is None:
            raise RuntimeError("call reset() before act()")
        try:
            return next(self._plan)
        except StopIteration:
            self.finished = True
            self.base_cmd = np.zeros(3)
            self.base_label = None
            return self._action()

    def label(self, action) -> np.ndarray:
        """What to record for ``action`` (the last :meth:`act`): the action itself, except
        during a detour, where its base part is the command toward the drive's real goal."""
        if self.base_label is None:
            return np.asarray(action, np.float32)
        out = np.array(action, np.float32)
        out[embodiment.ACTION.base] = self.base_label
        return out

    @abc.abstractmethod
    def script(self) -> Iterator[np.ndarray]:
        """The task's script: a generator of actions [17], one per control step."""

    # ---- state -----------------------------------------------------------------------------
    def base_pose(self) -> np.ndarray:
        return np.array(self.env.data.qpos[self.env.index.base_qpos])

    def body_pos(self, name: str) -> np.ndarray:
        return np.array(self.env.data.body(name).xpos)

    def body_yaw(self, name: str) -> float:
        return float(quat_yaw(self.env.data.body(name).xquat))

    def tcp_world(self, arm: str) -> np.ndarray:
        return np.array(self.env.data.site(f"{arm}_gripper_site").xpos)

    def _action(self) -> np.ndarray:
        a = np.zeros(embodiment.ACTION_DIM, np.float32)
        a[embodiment.ACTION.arm] = self.q
        a[embodiment.ACTION.gripper] = self.grip
        a[embodiment.ACTION.base] = self.base_cmd
        return a

    # ---- primitives ------------------------------------------------------------------------
    def hold(self, steps: int) -> Iterator[np.ndarray]:
        self.base_cmd = np.zeros(3)
        for _ in range(steps):
            yield self._action()

    def grip_cmd(self, arm: str, closed: bool, steps: int = 12) -> Iterator[np.ndarray]:
        self.grip[embodiment.ARMS.index(arm)] = 1.0 if closed else 0.0
        yield from self.hold(steps)

    def drive(
        self,
        goal,
        *,
        v_max: float = 0.6,
        w_max: float = 2.0,
        tol_xy: float = 0.008,
        tol_yaw: float = 0.015,
        max_steps: int = 250,
    ) -> Iterator[np.ndarray]:
        """Take the base to the world pose ``goal`` (x, y, yaw): spin, then translate.

        With a ``detour``, the base first settles on a decoy goal, offset from ``goal`` by a
        uniform draw of up to ``detour`` in x and y, then drives on to ``goal``: the
        demonstrations show the correction from where a cloned policy's base stops, which the
        clean expert never visits (experiments/RESULTS.md). With ``detour_labels`` "goal" every
        command recorded on the way to the decoy is the one toward ``goal`` from the state
        reached (DART's split of executed and recorded actions); with "executed" the detour is
        recorded as driven. A chunk of split labels holds commands from states its own first
        commands do not lead to, which a chunking policy cannot fit (the figures).
        """
        goal = np.asarray(goal, dtype=np.float64)
        law = dict(v_max=v_max, w_max=w_max, tol_xy=tol_xy, tol_yaw=tol_yaw)
        legs = [goal]
        if self.detour > 0:
            decoy = goal.copy()
            decoy[:2] += self._rng.uniform(-self.detour, self.detour, 2)
            legs.insert(0, decoy)
        for target in legs:
            # The goal's law, stepped along the executed path (its spin flag follows it).
            split = target is not goal and self.detour_labels == "goal"
            toward_goal = self._twist_law(goal, **law) if split else None
            for steps, cmd in enumerate(self._twist_law(target, **law), 1):
                if cmd is None or steps > max_steps:
                    break
                self.base_cmd = cmd
                if toward_goal is not None:
                    label = next(toward_goal)
                    self.base_label = np.zeros(3) if label is None else label
                yield self._action()
            self.base_label = None
        self.base_cmd = np.zeros(3)

    def _twist_law(self, goal, *, v_max, w_max, tol_xy, tol_yaw) -> Iterator[np.ndarray | None]:
        """The drive's feedback law toward ``goal``: one base command [3] per step, from the
        pose at each ``next``; None once settled there (and ever after)."""
        gain, w_gain = 3.0, 4.0
        # Translating with ω = 0 leaves the yaw where the spin put it; a fresh spin is needed
        # only if it drifts out of this band (the final check still asks for tol_yaw).
        band = 3.0 * tol_yaw
        spinning = True
        while True:
            pose = self.base_pose()
            err = goal[:2] - pose[:2]
            err_yaw = wrap(goal[2] - pose[2])
            qvel = self.env.data.qvel[self.env.index.base_dof]
            if (
                np.linalg.norm(err) < tol_xy
                and abs(err_yaw) < tol_yaw
                and np.linalg.norm(qvel[:2]) < 0.05
                and abs(qvel[2]) < 0.1
            ):
                while True:
                    yield None
            xy_done = np.linalg.norm(err) < tol_xy
            if spinning:
                spinning = abs(err_yaw) >= (tol_yaw if xy_done else 0.5 * tol_yaw)
            else:
                spinning = abs(err_yaw) > (tol_yaw if xy_done else band)
            if spinning:
                w = float(np.clip(w_gain * err_yaw, -w_max, w_max))
                yield np.array([0.0, 0.0, w])
            else:
                v = gain * err
                speed = np.linalg.norm(v)
                if speed > v_max:
                    v *= v_max / speed
                c, s = np.cos(pose[2]), np.sin(pose[2])
                yield np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], 0.0])

    def move_tcp(
        self,
        arm: str,
        pos,
        rot,
        *,
        speed: float = 0.3,
        settle_tol: float = 0.006,
        max_settle: int = 12,
    ) -> Iterator[np.ndarray]:
        """Straight-line motion of ``arm``'s TCP to the world pose (pos [3], rot [3, 3])."""
        self.base_cmd = np.zeros(3)
        pos = np.asarray(pos, dtype=np.float64)
        base = self.base_pose()
        start_pos, start_rot = self.ik.tcp(arm, base, self.q)
        rel = start_rot.T @ rot
        angle = np.arccos(np.clip((np.trace(rel) - 1) / 2, -1.0, 1.0))
        dist = np.linalg.norm(pos - start_pos)
        n = max(1, int(np.ceil(max(dist / speed, angle / 2.0) / DT)))
        r0 = mink.SO3.from_matrix(start_rot)
        delta = (r0.inverse() @ mink.SO3.from_matrix(rot)).log()
        for i in range(1, n + 1):
            s = i / n
            p = start_pos + s * (pos - start_pos)
            r = (r0 @ mink.SO3.exp(s * delta)).as_matrix()
            q = self.ik.solve(arm, self.base_pose(), self.q, p, r, iterations=2)
            self.q = self.q + np.clip(q - self.q, -MAX_JOINT_STEP, MAX_JOINT_STEP)
            yield self._action()
        for _ in range(max_settle):
            if np.linalg.norm(self.tcp_world(arm) - pos) < settle_tol:
                break
            q = self.ik.solve(arm, self.base_pose(), self.q, pos, rot)
            self.q = self.q + np.clip(q - self.q, -MAX_JOINT_STEP, MAX_JOINT_STEP)
            yield self._action()

    def arm_to(self, arm: str, q_arm, steps: int = 20) -> Iterator[np.ndarray]:
        """Joint-space move of one arm's targets to ``q_arm`` [6] over ``steps`` steps."""
        self.base_cmd = np.zeros(3)
        sl = _arm_slice(arm)
        start = self.q[sl].copy()
        for i in range(1, steps + 1):
            self.q[sl] = start + (np.asarray(q_arm) - start) * (i / steps)
            yield self._action()

    def home_arm(self, arm: str, steps: int = 20) -> Iterator[np.ndarray]:
        """Joint-space move of one arm back to the home pose."""
        yield from self.arm_to(arm, embodiment.ARM_HOME[_arm_slice(arm)], steps)

    def crab(self, v_y: float, until, max_steps: int = 150) -> Iterator[np.ndarray]:
        """Drive sideways (robot-frame v_y) with the arms held until ``until()`` is true."""
        for _ in range(max_steps):
            if until():
                break
            self.base_cmd = np.array([0.0, v_y, 0.0])
            yield self._action()
        self.base_cmd = np.zeros(3)

    # ---- helpers ---------------------------------------------------------------------------
    @staticmethod
    def base_goal_for(
        target_xy, yaw: float, arm: str, reach_x: float = REACH_X, inset: float = 0.0
    ) -> np.ndarray:
        """Base pose (x, y, yaw) that puts ``target_xy`` at (reach_x, arm mount y) in the base
        frame, i.e. straight in front of ``arm``, or ``inset`` m from there toward the
        robot's centreline."""
        c, s = np.cos(yaw), np.sin(yaw)
        mount_y = ARM_MOUNT_Y[arm]
        off = np.array([reach_x, mount_y - np.sign(mount_y) * inset])
        return np.array(
            [
                target_xy[0] - (c * off[0] - s * off[1]),
                target_xy[1] - (s * off[0] + c * off[1]),
                yaw,
            ]
        )

    def stop_for(self, target_xy, yaw: float, arm: str) -> np.ndarray:
        """The drive goal for working on ``target_xy`` with ``arm``: :meth:`base_goal_for`,
        moved by a uniform offset of up to ``standoff`` forward and sideways.

        Without it the base stops at the same pose relative to every target and the arm's reach
        is one motion in every episode (the right arm's joints 1-5 at the grasp vary by
        0.002-0.011 rad over 60 Move Pen episodes), so a cloned policy whose base stops 2-5 cm
        off has never seen the arm make up for it. The arm's IK aims at the target from
        wherever the base stopped, so the offset shows that correction.

        With an ``inset`` the target sits between the arms rather than in front of the arm's
        mount, where the front camera looks at it past the arms: straight in front of the
        mount the arm's own upright link hides Move Pen's pen in about 3% of the front views
        within 0.8 m at 112^2, none with an inset of 0.12 (experiments/RESULTS.md).
        """
        goal = self.base_goal_for(target_xy, yaw, arm, inset=self.inset)
        if self.standoff > 0:
            forward, side = self._rng.uniform(-self.standoff, self.standoff, 2)
            c, s = np.cos(yaw), np.sin(yaw)
            goal[:2] += [c * forward - s * side, s * forward + c * side]
        return goal

    def finger_dir(self, arm: str, axis_yaw: float, symmetric: int = 2) -> np.ndarray:
        """Finger direction (world xy) among ``axis_yaw + k * 2pi / symmetric`` (the grasp's
        ``symmetric``-fold rotational symmetry) closest to the current one, so that the wrist
        roll turns the least."""
        _, rot = self.ik.tcp(arm, self.base_pose(), self.q)
        current = yaw_of_rotation(rot)
        # A top-down site frame's y axis is its finger direction; prefer the closest option.
        options = [axis_yaw + k * 2 * np.pi / symmetric for k in range(symmetric)]
        best = min(options, key=lambda a: abs(wrap(a - current)))
        return np.array([np.cos(best), np.sin(best)])

    def pick_topdown(
        self, arm: str, obj_pos, finger_yaw: float, grasp_z: float, symmetric: int = 2,
        lift: float = 0.07,
    ) -> Iterator[np.ndarray]:  # fmt: skip
        """Open, go above the object, descend, close, lift ``lift`` m."""
        rot = topdown_rotation(self.finger_dir(arm, finger_yaw, symmetric))
        above = np.array([obj_pos[0], obj_pos[1], grasp_z + 0.07])
        yield from self.grip_cmd(arm, False, steps=1)
        yield from self.move_tcp(arm, above, rot)
        yield from self.move_tcp(arm, [obj_pos[0], obj_pos[1], grasp_z], rot, speed=0.15)
        yield from self.hold(self.grasp_dwell)
        yield from self.grip_cmd(arm, True, steps=12)
        yield from self.move_tcp(arm, [obj_pos[0], obj_pos[1], grasp_z + lift], rot, speed=0.15)

    def place_topdown(
        self, arm: str, xy, finger_yaw: float, release_z: float, symmetric: int = 2
    ) -> Iterator[np.ndarray]:
        """Carry the held object above ``xy``, lower to ``release_z``, open, rise."""
        rot = topdown_rotation(self.finger_dir(arm, finger_yaw, symmetric))
        yield from self.move_tcp(arm, [xy[0], xy[1], release_z + 0.07], rot)
        yield from self.move_tcp(arm, [xy[0], xy[1], release_z], rot, speed=0.15)
        yield from self.grip_cmd(arm, False, steps=10)
        yield from self.move_tcp(arm, [xy[0], xy[1], release_z + 0.08], rot, speed=0.2)


# Top-down grasp heights: the pads reach 2.5 cm past the TCP, so the TCP stays ~2.8 cm above the
# table to keep the pad tips just clear of it.
PAD_REACH = robot_mjcf.PAD_CENTER_Z + robot_mjcf.PAD_HALF[2] - robot_mjcf.TCP_OFFSET
TABLE_CLEARANCE = 0.004


class MovePenExpert(Expert):
    """Turn to the pen's table, pick the pen from above, crab to the holder, drop it in."""

    arm = "right"

    def script(self):
        arm = self.arm
        pen = self.body_pos("pen")
        table_yaw = _facing_yaw(pen[:2])
        yield from self.drive(self.stop_for(pen[:2], table_yaw, arm))
        pen = self.body_pos("pen")
        top = pen[2] - move_pen.PEN_HALF[2]
        grasp_z = top + PAD_REACH + TABLE_CLEARANCE
        # Fingers close across the pen: along its local y axis.
        yield from self.pick_topdown(arm, pen, self.body_yaw("pen") + np.pi / 2, grasp_z)
        tray = self.body_pos("pen_holder")
        yield from self.drive(self.stop_for(tray[:2], table_yaw, arm))
        tray = self.body_pos("pen_holder")
        release_z = tray[2] + move_pen.TRAY_FLOOR + 2 * move_pen.PEN_HALF[2] + PAD_REACH + 0.01
        yield from self.place_topdown(arm, tray[:2], self.body_yaw("pen_holder"), release_z)
        yield from self.home_arm(arm)
        yield from self.hold(5)


class MoveBlockExpert(Expert):
    """For each block: turn to its table, pick it with the arm on that side, turn to the front
    table, and set it down in the area (first block on the area's left half)."""

    def script(self):
        area = self.body_pos("target_area")
        slots = [area[:2] + [0.0, 0.07], area[:2] - [0.0, 0.07]]
        for block, slot in zip(move_block.BLOCKS, slots):
            pos = self.body_pos(block)
            yaw = _facing_yaw(pos[:2])
            arm = "left" if yaw > 0 else "right"
            yield from self.drive(self.stop_for(pos[:2], yaw, arm))
            pos = self.body_pos(block)
            grasp_z = pos[2] - move_block.BLOCK_HALF + PAD_REACH + TABLE_CLEARANCE
            grasp_z = max(grasp_z, pos[2] + 0.005)
            yield from self.pick_topdown(arm, pos, self.body_yaw(block), grasp_z, symmetric=4)
            yield from self.drive(self.stop_for(slot, 0.0, arm))
            release_z = grasp_z + 0.008
            yield from self.place_topdown(arm, slot, 0.0, release_z, symmetric=4)
            yield from self.home_arm(arm)


class OpenCurtainExpert(Expert):
    """Tuck the arms, face the window, grasp the left handle with the left gripper, crab left
    until the panel is open, let go; then the same with the right handle and right gripper."""

    reach_x = 0.62  # base-frame x of a handle while grasping it
    tuck = (0.42, 0.75)  # base-frame (x, z) of a tucked TCP, clear of the panels

    def script(self):
        standoff = 0.1
        rot0 = forward_rotation(0.0)
        base0 = np.array([0.0, 0.0, 0.0])
        tucked = {}
        for arm in embodiment.ARMS:
            target = [self.tuck[0], ARM_MOUNT_Y[arm], self.tuck[1]]
            q = embodiment.ARM_HOME.astype(np.float64).copy()
            for _ in range(6):
                q = self.ik.solve(arm, base0, q, target, rot0)
            tucked[arm] = q[_arm_slice(arm)]
        for arm in embodiment.ARMS:
            yield from self.arm_to(arm, tucked[arm], steps=12)
        for side, (handle, sign) in enumerate(zip(open_curtain.HANDLES, (1.0, -1.0))):
            arm = embodiment.ARMS[side]
            joint = open_curtain.JOINTS[side]
            h = self.body_pos(handle)
            goal = self.base_goal_for(h[:2], 0.0, arm, reach_x=self.reach_x)
            yield from self.drive(goal)
            h = self.body_pos(handle)
            yaw = self.base_pose()[2]
            rot = forward_rotation(yaw)
            yield from self.grip_cmd(arm, False, steps=1)
            yield from self.move_tcp(arm, h - [standoff, 0, 0], rot)
            yield from self.move_tcp(arm, h, rot, speed=0.15)
            yield from self.grip_cmd(arm, True, steps=10)
            target = sign * (open_curtain.PANEL_TRAVEL - 0.04)

            def opened(joint=joint, target=target, sign=sign):
                return sign * self.env.data.joint(joint).qpos[0] >= sign * target

            yield from self.crab(sign * 0.25, opened)
            yield from self.grip_cmd(arm, False, steps=8)
            tcp = self.tcp_world(arm)
            yield from self.move_tcp(arm, tcp - [standoff, 0, 0], rot, speed=0.2)
            yield from self.arm_to(arm, tucked[arm], steps=12)


class WipeTableExpert(Expert):
    """Face the long table, pick the cloth, drag it over each stain in turn (the base drives
    along the table while the arm holds the cloth on the top), carry it back and let go."""

    arm = "right"

    def script(self):
        arm = self.arm
        cloth = self.body_pos("cloth")
        yaw = wipe_table.TABLE_YAW
        grasp_goal = self.base_goal_for(cloth[:2], yaw, arm)
        yield from self.drive(grasp_goal)
        cloth = self.body_pos("cloth")
        top = cloth[2] - wipe_table.CLOTH_HALF[2]
        grasp_z = max(top + PAD_REACH + TABLE_CLEARANCE, cloth[2] + 0.004)
        # Fingers close across the cloth's short side (its local y axis).
        yield from self.pick_topdown(
            arm, cloth, self.body_yaw("cloth") + np.pi / 2, grasp_z, lift=0.04
        )
        _, rot = self.ik.tcp(arm, self.base_pose(), self.q)
        tcp = self.tcp_world(arm)
        # Press the cloth back onto the table and keep that arm pose while the base drives.
        yield from self.move_tcp(arm, [tcp[0], tcp[1], grasp_z + 0.002], rot, speed=0.1)
        for stain in wipe_table.STAINS:
            s = np.array(self.env.layout["mocap"][stain])
            yield from self.drive(self.base_goal_for(s[:2], yaw, arm), v_max=0.35)
            yield from self.hold(3)
        tcp = self.tcp_world(arm)
        yield from self.move_tcp(arm, [tcp[0], tcp[1], grasp_z + 0.04], rot, speed=0.15)
        yield from self.drive(grasp_goal, v_max=0.45)
        start = np.asarray(self.env.layout["aux"]["cloth_start"])
        yield from self.place_topdown(arm, start[:2], self.body_yaw("cloth") + np.pi / 2,
                                      grasp_z + 0.004)  # fmt: skip
        yield from self.home_arm(arm)
        yield from self.hold(3)


def _arm_slice(arm: str) -> slice:
    """The slice of one arm's 6 joints within the 12 arm dims."""
    i = embodiment.ARMS.index(arm) * embodiment.JOINTS_PER_ARM
    return slice(i, i + embodiment.JOINTS_PER_ARM)


def _facing_yaw(xy) -> float:
    """The arena yaw (0, +pi/2, -pi/2) whose table holds the point ``xy``."""
    return float(np.round(np.arctan2(xy[1], xy[0]) / (np.pi / 2)) * (np.pi / 2))


EXPERTS: dict[str, type[Expert]] = {
    "move_pen": MovePenExpert,
    "move_block": MoveBlockExpert,
    "open_curtain": OpenCurtainExpert,
    "wipe_table": WipeTableExpert,
}


def make_expert(
    env: MujocoEnv, ik: ArmIK | None = None, standoff: float = 0.0, detour: float = 0.0,
    detour_labels: str = "goal", grasp_dwell: int = GRASP_DWELL, inset: float = 0.0,
) -> Expert:  # fmt: skip
    """The scripted expert of the env's task (``standoff``, ``inset``: see
    :meth:`Expert.stop_for`; ``detour``, ``detour_labels``: see :meth:`Expert.drive`;
    ``grasp_dwell``: control steps a top-down pick holds at the grasp pose before closing)."""
    try:
        cls = EXPERTS[env.task.name]
    except KeyError:
        raise KeyError(
            f"no expert for task {env.task.name!r}; experts exist for: {', '.join(EXPERTS)}"
        ) from None
    return cls(env, ik, standoff, detour, detour_labels, grasp_dwell, inset)


def run_episode(
    env: MujocoEnv,
    expert: Expert,
    key,
    *,
    setting: str | None = None,
    record: bool = False,
    frame_hook=None,
    noise: ActionNoise | None = None,
    noise_rng: np.random.Generator | None = None,
    expert_rng: np.random.Generator | None = None,
) -> dict:
    """Reset ``env`` from ``key`` (in ``setting``, if given), roll the expert out until success
    or ``max_steps``.

    Returns {"success", "steps", "stages" [k] bool, "stage_frames" [k] int, "setting",
    "modes" [steps] int8 (the base mode of each step, ``base_modes.MODE_INDEX``), "moving"
    [steps] bool (the base executed a non-zero twist)} and, with ``record``, per frame "states"
    [t, 17] and "actions" [t, 17] (t = steps + 1 frames: the observation before each action,
    then the final observation, whose action is the expert's next (hold) command), and
    "frames": ``frame_hook(env)`` of each frame (e.g. the poses a renderer needs) when a hook is
    given. A recorded action's base part is the twist the base executes for it (the selected
    mode's executable twist), not the expert's raw command; with noise, the expert's command
    clipped to the base limits (the mode was chosen for the noisy command, not the expert's).

    ``expert_rng`` draws an expert's standoff and detour offsets (:meth:`Expert.stop_for`,
    :meth:`Expert.drive`). With ``noise`` (drawn from ``noise_rng``), the env executes the
    expert's command plus noise; "actions" stay the expert's command (during a detour, its
    command toward the real goal: :meth:`Expert.label`) and, with ``record``, "executed" [t, 17]
    holds the command the env was given (raw: the base part before mode selection, which a
    replay must repeat to select the same modes).
    """
    obs = env.reset(key, setting)
    expert.reset(expert_rng)
    states, actions, executed, frames, modes, moving = [], [], [], [], [], []
    noisy = noise is not None and noise.active
    if noisy and noise_rng is None:
        raise ValueError("run_episode with action noise needs noise_rng")
    perturb = noise.sampler(noise_rng) if noisy else None
    # Recorded actions differ from the executed ones: keep both.
    split = noisy or (expert.detour > 0 and expert.detour_labels == "goal")

    def as_recorded(action):
        out = np.array(action, np.float32)
        base = embodiment.ACTION.base
        if not split:
            out[base] = env.preview_base(action[base])
        else:
            # The mode the perturbation made the base select is no part of the expert's intent
            # (its clean spin previewed in a noise-chosen crab would record ω = 0): the label is
            # the expert's own twist, clipped to the base's limits as the env clips it.
            out[base] = np.clip(
                action[base], embodiment.ACTION_LOWER[base], embodiment.ACTION_UPPER[base]
            )
        return out

    def keep(action, command):
        states.append(obs["state"])
        actions.append(as_recorded(action))
        executed.append(np.array(command, np.float32))
        if frame_hook is not None:
            frames.append(frame_hook(env))

    while not env.done:
        action = expert.act()
        command = action
        if noisy:  # float32, as recorded, so that a replay gives the env the same
            command = perturb(action)
        if record:
            keep(expert.label(action), command)
        obs = env.step(command)
        modes.append(env.info["base_mode_index"])
        moving.append(bool(np.any(env.info["base_twist"] != 0.0)))
        if expert.finished and not env.success:
            break
    if record:
        last = expert.act()
        keep(last, last)
    out = {
        "success": env.success,
        "steps": env.t,
        "stages": env.stages.copy(),
        "stage_frames": env.stage_frames.copy(),
        "setting": env.setting,
        "modes": np.asarray(modes, np.int8),
        "moving": np.asarray(moving, bool),
    }
    if record:
        out.update(
            states=np.asarray(states, np.float32),
            actions=np.asarray(actions, np.float32),
            frames=frames,
        )
        if split:
            out["executed"] = np.asarray(executed, np.float32)
    return out


def expert_sweep(task: str, episodes_per_setting: int, *, seed: int = 50_000, ik=None) -> dict:
    """Roll the task's expert out ``episodes_per_setting`` times in each spatial setting.

    Episode i of setting s starts from ``fold_in(key(seed + 100·task index + s), i)`` (task
    index in ``sim.tasks.TASKS``), so figures are reproducible. Returns {setting: {"success"
    int, "episodes" int, "steps" [e] int, "switches" [e] int, "stage_rate" [k] float,
    "mode_steps" [3] int (moving steps per mode, ``base_modes.MODE_ORDER``)}}.
    """
    import jax

    from sim.tasks import TASKS

    if episodes_per_setting < 1:
        raise ValueError(f"episodes_per_setting must be >= 1, got {episodes_per_setting}")
    env = MujocoEnv(task)
    expert = make_expert(env, ik)
    out = {}
    for si, setting in enumerate(env.task.settings):
        base = jax.random.key(seed + 100 * list(TASKS).index(task) + si)
        rows = [
            run_episode(env, expert, jax.random.fold_in(base, i), setting=setting)
            for i in range(episodes_per_setting)
        ]
        out[setting] = {
            "success": sum(int(r["success"]) for r in rows),
            "episodes": len(rows),
            "steps": np.array([r["steps"] for r in rows]),
            "switches": np.array([int(np.sum(r["modes"][1:] != r["modes"][:-1])) for r in rows]),
            "stage_rate": np.mean([r["stages"] for r in rows], axis=0),
            "mode_steps": sum(np.bincount(r["modes"][r["moving"]], minlength=3) for r in rows),
        }
    return out
