"""GMR-style whole-body retargeting with mink on the robot model (paper Section III-A).

Configuration q = (x_b, y_b, θ_b, q_L, q_R): the base is the model's planar virtual floating base
(slide x, slide y, hinge yaw, world frame) and q_L, q_R are the two arms' six joints; every other
dof of the model (fingers) is frozen. Each control cycle solves, by differential IK (one or a few
QP steps with daqp), the paper's weighted objective

    λ_pos·L_pos + λ_rot·L_rot + λ_base·L_base + λ_reg·L_reg

- L_pos, L_rot: :class:`mink.FrameTask` on both gripper sites (``position_cost`` = λ_pos,
  ``orientation_cost`` = λ_rot);
- L_base: a FrameTask on the base body tying its planar position and yaw to the operator's
  pelvis displacement and facing (λ_base, λ_base_yaw);
- L_reg: a posture task (arms towards their ready posture), a damping task on every dof, a
  soft joint-limit task (:class:`JointLimitZoneTask`: a quadratic cost on entering a zone next
  to each arm joint limit), and hard limits — a :class:`mink.ConfigurationLimit` (with a margin
  from the joint limits) and a :class:`mink.VelocityLimit` (arm joint speeds, base rates),
  passed by keyword (``limits=[...]``) to :func:`mink.solve_ik`.

The soft zone is what makes the base, not the arm, take up a reach beyond the workspace: the
PIPER elbow's limit is the straight arm, so without it the cheapest way to approach an
out-of-reach target is to stretch the elbow against its limit before the base moves.

Teleoperation frame. When the operator is engaged (after calibration, after every re-acquisition)
an *anchor* pairs the operator's planar pose (pelvis x, y, facing) with the robot's base pose.
The operator's pelvis displacement since the anchor, scaled by ``base_scale`` and rotated by the
yaw difference, gives the base target; each hand, taken relative to its pelvis-fixed shoulder in
the operator's heading frame, scaled by ``arm_scale`` (robot reach / operator arm length) and
shifted by ``hand_offset``, is placed at the robot's arm shoulder in the *target* base frame. So
the hand targets are world targets: when one lies outside the arm's workspace (the operator
leans and stretches), reducing the hand error through the base dofs is cheaper than through the
arm (whose posture cost and limit margin resist), and the optimiser moves the base.

The base motion of a cycle, Δ(x_b, y_b, θ_b) over dt, becomes the robot-frame velocity command
(v_x, v_y, ω) = (R(−θ_mid)·Δxy / dt, Δθ / dt), θ_mid the yaw halfway through the step.
"""

from __future__ import annotations

import copy
import dataclasses

import mink
import mujoco
import numpy as np

from panovla_jax import embodiment
from panovla_jax.robot import home_qpos
from panovla_jax.teleop import rotations as fr
from panovla_jax.teleop.body import BodyState, Calibration

_DOF_WIDTH = {
    mujoco.mjtJoint.mjJNT_FREE: 6,
    mujoco.mjtJoint.mjJNT_BALL: 3,
    mujoco.mjtJoint.mjJNT_SLIDE: 1,
    mujoco.mjtJoint.mjJNT_HINGE: 1,
}


@dataclasses.dataclass(frozen=True)
class RetargetConfig:
    """Weights, limits and human→robot mapping of the retargeting."""

    position_cost: float = 1.0  # λ_pos, per metre of gripper-site position error
    orientation_cost: float = 0.25  # λ_rot, per radian of gripper-site orientation error
    base_position_cost: float = 0.3  # λ_base, per metre of base position error
    base_yaw_cost: float = 0.3  # λ_base for the facing, per radian of base yaw error
    posture_cost: float = 0.01  # λ_reg share: arm joints towards the ready posture, per rad
    arm_damping: float = 0.02  # λ_reg share: damping of arm joint motion, per radian per step
    base_damping: float = 0.05  # λ_reg share: damping of base motion, per m (rad) per step
    lm_damping: float = 1e-6  # Levenberg–Marquardt damping added to the QP diagonal
    limit_margin: float = 0.05  # rad kept between arm joints and their limits (hard)
    limit_zone: float = 0.35  # rad, width of the soft zone inside the hard margin
    limit_zone_cost: float = 1.0  # per radian of penetration into the soft zone
    limit_gain: float = 0.9  # ConfigurationLimit gain (fraction of the gap closed per step)
    joint_velocity: float = embodiment.PIPER_JOINT_VELOCITY_LIMIT  # rad/s, every arm joint
    base_linear_velocity: float = 1.0  # m/s per world axis (robot-frame |v| ≤ √2 × this)
    base_angular_velocity: float = 2.0  # rad/s
    iterations: int = 2  # QP steps per control cycle (each over dt / iterations)
    solver: str = "daqp"  # qpsolvers backend
    dt: float = embodiment.CONTROL_DT  # s, control period
    base_scale: float = 1.0  # operator pelvis displacement → robot base displacement
    arm_scale: float | None = None  # hand-from-shoulder scale; None = robot reach / arm length
    hand_offset: tuple[tuple[float, float, float], ...] | None = None  # per arm, base frame (m);
    # None = chosen so that the operator's ready pose lands on the robot's ready point below
    ready_pose: tuple[float, float, float] = (0.20, 0.0, -0.17)  # hand from shoulder / stature
    # (forward, outward, up) of an operator holding the controllers in front, elbows bent
    robot_ready: tuple[float, float, float] = (0.42, 0.0, 0.12)  # m, gripper site from its
    # arm's shoulder (joint2 axis), (forward, outward, up): mid-workspace at about table height,
    # so that the operator's comfortable range around the ready pose stays within the arm's reach
    blend_time: float = 1.0  # s over which re-anchoring offsets fade out after (re)engagement
    ramp_time: float = 0.5  # s over which velocity limits ramp up after (re)engagement
    ramp_start: float = 0.25  # fraction of the velocity limits right at (re)engagement
    locomotion_tau: float = 0.1  # s, low-pass of the pelvis/stance point driving the base

    def __post_init__(self):
        if self.iterations < 1:
            raise ValueError(f"RetargetConfig.iterations must be ≥ 1, got {self.iterations}")
        if self.dt <= 0:
            raise ValueError(f"RetargetConfig.dt must be > 0, got {self.dt}")
        if self.hand_offset is not None and np.shape(self.hand_offset) != (2, 3):
            raise ValueError(
                f"RetargetConfig.hand_offset must be two (x, y, z) triples, got {self.hand_offset}"
            )


class ScaledVelocityLimit(mink.VelocityLimit):
    """A :class:`mink.VelocityLimit` whose bounds can be scaled down at run time (0 < s ≤ 1)."""

    scale: float = 1.0

    def compute_qp_inequalities(self, configuration, dt):
        c = super().compute_qp_inequalities(configuration, dt)
        if c.h is None:
            return c
        return mink.Constraint(G=c.G, h=c.h * self.scale)


class JointLimitZoneTask(mink.Task):
    """Quadratic cost on the arm joints entering a zone of width ``zone`` before their limits.

    Error per joint: the penetration into the zone (negative below ``lower + zone``, positive
    above ``upper − zone``, zero in between); its Jacobian is 1 on that joint's dof inside the
    zone and 0 outside, so the task is inert away from the limits.
    """

    def __init__(self, model, joint_names, lower, upper, zone: float, cost: float):
        super().__init__(cost=np.full(len(joint_names), cost), gain=1.0)
        self._qadr = np.array([model.joint(n).qposadr[0] for n in joint_names])
        self._vadr = np.array([model.joint(n).dofadr[0] for n in joint_names])
        self._low = np.asarray(lower) + zone
        self._high = np.asarray(upper) - zone
        self._nv = model.nv

    def compute_error(self, configuration):
        q = configuration.q[self._qadr]
        return np.minimum(q - self._low, 0.0) + np.maximum(q - self._high, 0.0)

    def compute_jacobian(self, configuration):
        q = configuration.q[self._qadr]
        inside = (q < self._low) | (q > self._high)
        jac = np.zeros((len(self._qadr), self._nv))
        jac[np.arange(len(self._qadr)), self._vadr] = inside
        return jac


@dataclasses.dataclass(frozen=True)
class Anchor:
    """Pairs an operator planar pose with a robot base pose (the teleoperation frame)."""

    human_xy: np.ndarray  # [2] operator locomotion point at anchoring (tracking frame)
    human_yaw: float  # operator facing at anchoring
    robot_xy: np.ndarray  # [2] robot base position at anchoring (episode frame)
    robot_yaw: float  # robot base yaw at anchoring
    time: float  # s, when the anchor was set
    hand_pos_offset: np.ndarray  # [2, 3] base-frame offsets fading out over blend_time
    hand_rot_offset: np.ndarray  # [2, 3] rotation vectors fading out over blend_time


@dataclasses.dataclass(frozen=True)
class RetargetResult:
    """One cycle of retargeting."""

    arm_q: np.ndarray  # [12] arm joint targets, embodiment.ARM_JOINTS order
    base_velocity: np.ndarray  # [3] (v_x, v_y, ω), robot frame: the optimised base motion
    base_target: np.ndarray  # [3] (x, y, θ) base target, episode frame
    base_pose: np.ndarray  # [3] (x, y, θ) the optimised base pose at the end of the cycle
    hand_target_pos: np.ndarray  # [2, 3] gripper-site targets (left, right), world
    hand_target_rot: np.ndarray  # [2, 3, 3]
    site_pos: np.ndarray  # [2, 3] gripper sites after the cycle's IK
    position_error: np.ndarray  # [2] m, |site − target|
    orientation_error: np.ndarray  # [2] rad


def robot_reach(model: mujoco.MjModel, arm: str, samples: int = 4000, seed: int = 0) -> float:
    """Largest shoulder (joint2 axis) → gripper-site distance over sampled joint configurations."""
    data = mujoco.MjData(model)
    data.qpos[:] = home_qpos(model)
    rng = np.random.default_rng(seed)
    names = embodiment.arm_joint_names(arm)
    adr = np.array([model.joint(n).qposadr[0] for n in names])
    lo = np.array([model.joint(n).range[0] for n in names])
    hi = np.array([model.joint(n).range[1] for n in names])
    site = model.site(f"{arm}_gripper_site").id
    shoulder = model.body(f"{arm}_link2").id
    best = 0.0
    for q in rng.uniform(lo, hi, size=(samples, len(names))):
        data.qpos[adr] = q
        mujoco.mj_kinematics(model, data)
        best = max(best, float(np.linalg.norm(data.site_xpos[site] - data.xpos[shoulder])))
    return best


class Retargeter:
    """Maps body states to robot configurations, one control cycle at a time.

    ``model``: the robot model (``panovla_jax.robot.robot_model()``, or a scene containing it
    with the embodiment's names). The model is copied; the copy's non-arm, non-base joints are
    frozen (equality rows in the QP) and left out of the configuration limits.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        calibration: Calibration,
        config: RetargetConfig = RetargetConfig(),
    ):
        self.config = config
        self.calibration = calibration
        m = copy.deepcopy(model)
        # The IK needs kinematics only: no constraint rows in Configuration.update().
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        self.model = m
        base_ids = [m.joint(n).id for n in embodiment.BASE_JOINTS]
        arm_ids = [m.joint(n).id for n in embodiment.ARM_JOINTS]
        active = set(base_ids) | set(arm_ids)
        frozen_dofs = []
        for j in range(m.njnt):
            if j in active:
                continue
            m.jnt_limited[j] = 0
            width = _DOF_WIDTH[mujoco.mjtJoint(int(m.jnt_type[j]))]
            frozen_dofs.extend(range(m.jnt_dofadr[j], m.jnt_dofadr[j] + width))
        self._base_qadr = np.array([m.jnt_qposadr[j] for j in base_ids])
        self._base_vadr = np.array([m.jnt_dofadr[j] for j in base_ids])
        self._arm_qadr = np.array([m.jnt_qposadr[j] for j in arm_ids])
        self._arm_vadr = np.array([m.jnt_dofadr[j] for j in arm_ids])
        self._arm_lower = m.jnt_range[arm_ids, 0] + config.limit_margin
        self._arm_upper = m.jnt_range[arm_ids, 1] - config.limit_margin

        self.q_home = home_qpos(model)
        self.configuration = mink.Configuration(m, self.q_home.copy())

        # Robot-side geometry at home, in the base frame (base at the origin, yaw 0). An arm's
        # "shoulder" is the origin of its link2 body, on the joint2 (shoulder pitch) axis.
        self._sites = embodiment.GRIPPER_SITES
        shoulder = np.stack(
            [self.configuration.data.body(f"{a}_link2").xpos for a in embodiment.ARMS]
        )
        home_site = np.stack([self.configuration.data.site(s).xpos for s in self._sites])
        self.robot_shoulder = shoulder.copy()  # [2, 3]
        self.home_site_pos = home_site.copy()  # [2, 3]
        self.home_site_rot = np.stack(
            [self.configuration.data.site(s).xmat.reshape(3, 3) for s in self._sites]
        )  # [2, 3, 3]
        self.base_height = float(self.configuration.data.body(embodiment.BASE_BODY).xpos[2])
        if config.arm_scale is None:
            reach = np.array([robot_reach(model, a) for a in embodiment.ARMS])
            self.arm_scale = reach / calibration.arm_length  # [2]
        else:
            self.arm_scale = np.full(2, float(config.arm_scale))
        if config.hand_offset is None:
            outward = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, 1.0]])  # +y left arm, −y right arm
            ready = calibration.height * np.array([config.ready_pose] * 2) * outward
            robot_ready = np.array([config.robot_ready] * 2) * outward
            self.hand_offset = robot_ready - self.arm_scale[:, None] * ready
        else:
            self.hand_offset = np.asarray(config.hand_offset, dtype=np.float64)

        self.hand_tasks = [
            mink.FrameTask(s, "site", config.position_cost, config.orientation_cost)
            for s in self._sites
        ]
        self.base_task = mink.FrameTask(
            embodiment.BASE_BODY,
            "body",
            position_cost=[config.base_position_cost, config.base_position_cost, 0.0],
            orientation_cost=[0.0, 0.0, config.base_yaw_cost],
        )
        posture_cost = np.zeros(m.nv)
        posture_cost[self._arm_vadr] = config.posture_cost
        self.posture_task = mink.PostureTask(m, posture_cost)
        damping_cost = np.zeros(m.nv)
        damping_cost[self._arm_vadr] = config.arm_damping
        damping_cost[self._base_vadr] = config.base_damping
        self.damping_task = mink.DampingTask(m, damping_cost)
        self.limit_zone_task = JointLimitZoneTask(
            m,
            embodiment.ARM_JOINTS,
            self._arm_lower,
            self._arm_upper,
            config.limit_zone,
            config.limit_zone_cost,
        )
        self.tasks = [
            *self.hand_tasks,
            self.base_task,
            self.posture_task,
            self.damping_task,
            self.limit_zone_task,
        ]
        self.constraints = [mink.DofFreezingTask(m, frozen_dofs)] if frozen_dofs else []

        velocities = {n: config.joint_velocity for n in embodiment.ARM_JOINTS}
        base_x, base_y, base_yaw = embodiment.BASE_JOINTS
        velocities[base_x] = velocities[base_y] = config.base_linear_velocity
        velocities[base_yaw] = config.base_angular_velocity
        self.velocity_limit = ScaledVelocityLimit(m, velocities)
        self.limits = [
            mink.ConfigurationLimit(
                m, gain=config.limit_gain, min_distance_from_limits=config.limit_margin
            ),
            self.velocity_limit,
        ]
        self.frozen_dofs = frozen_dofs
        # The posture the arms settle into with the operator in the ready pose: the posture
        # task pulls there (not to home), so holding the ready pose costs no base motion.
        self.ready_q = self._solve_ready_posture()
        self.posture_task.set_target(self.ready_q)
        self.anchor_state: Anchor | None = None
        self._loco_xy: np.ndarray | None = None
        self._loco_t: float | None = None

    def _solve_ready_posture(self, steps: int = 200) -> np.ndarray:
        """Full configuration [nq] with the sites at the robot ready point, base at the origin."""
        cfg = self.config
        outward = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, 1.0]])
        targets = self.robot_shoulder + np.array([cfg.robot_ready] * 2) * outward
        for task, p, r in zip(self.hand_tasks, targets, self.home_site_rot):
            task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(r), p))
        frozen = sorted(set(self.frozen_dofs) | set(self._base_vadr.tolist()))
        damping = mink.DampingTask(self.model, 1e-3)
        for _ in range(steps):
            v = mink.solve_ik(
                self.configuration,
                [*self.hand_tasks, damping],
                cfg.dt,
                cfg.solver,
                damping=cfg.lm_damping,
                limits=[self.limits[0]],
                constraints=[mink.DofFreezingTask(self.model, frozen)],
            )
            self.configuration.integrate_inplace(v, cfg.dt)
        q = self.configuration.data.qpos.copy()
        self.configuration.update(self.q_home.copy())
        return q

    # --- state -------------------------------------------------------------------------------

    @property
    def arm_q(self) -> np.ndarray:
        """[12] current arm joints of the IK configuration."""
        return self.configuration.data.qpos[self._arm_qadr].copy()

    @property
    def ready_arm_q(self) -> np.ndarray:
        """[12] the arm posture of the robot ready point (the posture task's target)."""
        return self.ready_q[self._arm_qadr].copy()

    @property
    def base_pose(self) -> np.ndarray:
        """[3] current (x, y, θ) of the IK configuration."""
        return self.configuration.data.qpos[self._base_qadr].copy()

    def reset(self, arm_q: np.ndarray | None = None, base_pose=(0.0, 0.0, 0.0)) -> None:
        """Put the IK configuration at ``arm_q`` [12] (default home) and ``base_pose`` [3]."""
        q = self.q_home.copy()
        if arm_q is not None:
            q[self._arm_qadr] = np.clip(arm_q, self._arm_lower, self._arm_upper)
        q[self._base_qadr] = base_pose
        self.configuration.update(q)
        self.anchor_state = None
        self._loco_xy = None
        self._loco_t = None

    def set_base_pose(self, base_pose: np.ndarray) -> None:
        """Overwrite the base dofs with the robot's actual pose (x, y, θ) (episode frame)."""
        q = self.configuration.data.qpos.copy()
        q[self._base_qadr] = base_pose
        self.configuration.update(q)

    def set_arm_q(self, arm_q: np.ndarray) -> None:
        """Overwrite the arm joints [12] of the IK configuration (e.g. with clamped targets)."""
        q = self.configuration.data.qpos.copy()
        q[self._arm_qadr] = arm_q
        self.configuration.update(q)

    def site_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Gripper sites of the IK configuration: positions [2, 3], rotations [2, 3, 3]."""
        d = self.configuration.data
        pos = np.stack([d.site(s).xpos for s in self._sites])
        rot = np.stack([d.site(s).xmat.reshape(3, 3) for s in self._sites])
        return pos, rot

    # --- teleoperation frame -----------------------------------------------------------------

    def _locomotion_point(self, body: BodyState) -> np.ndarray:
        """Where the operator stands: the pelvis while stepping, the planted feet otherwise.

        Using the planted feet while standing keeps a lean (reaching with the upper body) from
        dragging the base target along; it is low-passed so switching between the two is smooth.
        """
        raw = body.pelvis_pos[:2] if body.stepping else body.stance_xy
        if self._loco_xy is None or self._loco_t is None:
            self._loco_xy = raw.copy()
        else:
            dt = max(body.timestamp - self._loco_t, 0.0)
            alpha = dt / (self.config.locomotion_tau + dt) if dt > 0 else 0.0
            self._loco_xy = self._loco_xy + alpha * (raw - self._loco_xy)
        self._loco_t = body.timestamp
        return self._loco_xy

    def anchor(self, body: BodyState, now: float) -> None:
        """(Re-)engage: tie the operator's current pose to the robot's current base pose.

        The hand targets computed right now are offset so that they coincide with where the
        grippers are, and the offsets fade out over ``blend_time`` — the arms then drift to the
        operator's hands at a bounded rate instead of jumping; velocity limits ramp up too.
        """
        self._loco_xy = None
        loco = self._locomotion_point(body)
        base = self.base_pose
        self.anchor_state = Anchor(
            human_xy=loco.copy(),
            human_yaw=body.facing,
            robot_xy=base[:2].copy(),
            robot_yaw=float(base[2]),
            time=now,
            hand_pos_offset=np.zeros((2, 3)),
            hand_rot_offset=np.zeros((2, 3)),
        )
        target_pos, target_rot, _ = self._targets(body, now, loco)
        site_pos, site_rot = self.site_poses()
        heading = fr.rot_z(base[2])
        pos_off = (site_pos - target_pos) @ heading  # into the base frame
        rot_off = np.stack(
            [
                fr.mat_to_rotvec(heading.T @ site_rot[a] @ target_rot[a].T @ heading)
                for a in range(2)
            ]
        )
        self.anchor_state = dataclasses.replace(
            self.anchor_state, hand_pos_offset=pos_off, hand_rot_offset=rot_off
        )

    def _targets(self, body: BodyState, now: float, loco: np.ndarray):
        """Hand targets (pos [2, 3], rot [2, 3, 3], world) and base target (x, y, θ)."""
        a = self.anchor_state
        assert a is not None
        cfg = self.config
        turn = a.robot_yaw - a.human_yaw
        xy = a.robot_xy + cfg.base_scale * fr.rot_2d(turn) @ (loco - a.human_xy)
        theta = a.robot_yaw + (body.facing - a.human_yaw)
        heading = fr.rot_z(theta)
        fade = max(0.0, 1.0 - (now - a.time) / cfg.blend_time) if cfg.blend_time > 0 else 0.0
        local = (
            self.robot_shoulder
            + self.arm_scale[:, None] * body.hand_from_shoulder
            + self.hand_offset
            + fade * a.hand_pos_offset
        )  # [2, 3] base frame
        origin = np.array([xy[0], xy[1], 0.0])
        pos = origin + local @ heading.T
        rot = np.stack(
            [
                heading
                @ fr.rotvec_to_mat(fade * a.hand_rot_offset[i])
                @ body.hand_rot_delta[i]
                @ self.home_site_rot[i]
                for i in range(2)
            ]
        )
        return pos, rot, np.array([xy[0], xy[1], theta])

    # --- one cycle ---------------------------------------------------------------------------

    def step(self, body: BodyState, now: float) -> RetargetResult:
        """Retarget one body state; the IK configuration advances by one control period.

        Call :meth:`anchor` first (and after every disengagement), and :meth:`set_base_pose`
        before each step when the robot's executed base motion differs from the optimised one.
        Raises :class:`mink.NoSolutionFound` if the QP fails (the caller holds the robot).
        """
        if self.anchor_state is None:
            raise RuntimeError("Retargeter.step before anchor(): engage the operator first")
        cfg = self.config
        loco = self._locomotion_point(body)
        target_pos, target_rot, base_target = self._targets(body, now, loco)
        for task, p, r in zip(self.hand_tasks, target_pos, target_rot):
            task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(r), p))
        self.base_task.set_target(
            mink.SE3.from_rotation_and_translation(
                mink.SO3.from_z_radians(base_target[2]),
                np.array([base_target[0], base_target[1], self.base_height]),
            )
        )
        since = now - self.anchor_state.time
        ramp = 1.0 if cfg.ramp_time <= 0 else min(1.0, since / cfg.ramp_time)
        self.velocity_limit.scale = cfg.ramp_start + (1.0 - cfg.ramp_start) * ramp

        start = self.base_pose
        sub_dt = cfg.dt / cfg.iterations
        for _ in range(cfg.iterations):
            v = mink.solve_ik(
                self.configuration,
                self.tasks,
                sub_dt,
                cfg.solver,
                damping=cfg.lm_damping,
                limits=self.limits,
                constraints=self.constraints,
            )
            self.configuration.integrate_inplace(v, sub_dt)
        end = self.base_pose
        delta = end - start
        mid_yaw = start[2] + 0.5 * delta[2]
        v_robot = fr.rot_2d(-mid_yaw) @ (delta[:2] / cfg.dt)
        site_pos, site_rot = self.site_poses()
        rot_err = np.array(
            [np.linalg.norm(fr.mat_to_rotvec(site_rot[i].T @ target_rot[i])) for i in range(2)]
        )
        return RetargetResult(
            arm_q=self.arm_q,
            base_velocity=np.array([v_robot[0], v_robot[1], delta[2] / cfg.dt]),
            base_target=base_target,
            base_pose=end,
            hand_target_pos=target_pos,
            hand_target_rot=target_rot,
            site_pos=site_pos,
            position_error=np.linalg.norm(site_pos - target_pos, axis=1),
            orientation_error=rot_err,
        )
