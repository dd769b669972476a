"""The wheeled bimanual robot as an MJCF built with ``mujoco.MjSpec``, from primitives only.

A RANGER MINI 3 chassis on a planar virtual base (slide x, slide y, hinge yaw — the wheels are
drawn but frictionless and collision-free, so the planar joints carry the motion), a mast with
the panorama camera on top and the front camera below it, and two PIPER arms side by side on the
front of the chassis deck, facing forward. The arms reproduce the public PIPER MuJoCo model's
body frames (positions and orientations of link1..link6, every joint about its local z), so
forward kinematics match that model; their meshes are replaced by capsules, spheres and boxes.

Frames and conventions (all MuJoCo names come from :mod:`panovla_jax.embodiment`):

- ``base_x``, ``base_y`` slide along the WORLD x and y axes (they come before the yaw hinge in the
  body), ``base_yaw`` turns the chassis about world z. The base velocity actuators are velocity
  servos on these three joints, so their controls are WORLD-frame rates; whoever holds a
  robot-frame command (v_x, v_y) rotates it by the current yaw first.
- Body ``base`` frame: x forward, y left, z up, origin on the floor below the chassis centre.
- Arm mounting frames ``{arm}_base_link`` sit on the deck at ``ARM_MOUNT_POS`` (x forward, z up);
  at joint1 = 0 the arm reaches along +x.
- Tool centre point sites ``{arm}_gripper_site`` sit on the link6 axis ``TCP_OFFSET`` beyond
  joint6, midway between the finger pads. Site frame = link6 frame: z is the approach direction
  (out of the palm), y is the direction in which the fingers open (joint7 slides along +y,
  joint8 along -y), x = y × z.
- Fingers ``{arm}_joint7`` / ``{arm}_joint8`` are prismatic, 0 (closed, pads touching) ..
  0.05 m (open) each, held equal by a joint equality.
- Gripper actuators ``left_gripper`` / ``right_gripper`` take ctrl in [0, 1]: 0 = open (fingers
  at 0.05), 1 = closed (fingers at 0). They act on a fixed tendon equal to the mean finger
  opening, with a position servo whose target is ``0.05 * (1 - ctrl)`` (affine gain/bias).
- Cameras ``front``, ``left_wrist``, ``right_wrist`` are ordinary MuJoCo cameras (looking along
  their frame's -z, +y up). Camera ``pano`` (top of the mast) is a rig frame rather than a view:
  its frame is aligned with the base (x forward, y left, z up), so a unit ray ``r`` expressed in
  the rig frame points along ``cam_xmat @ r`` in the world, starting at ``cam_xpos``. (MuJoCo's
  own renderer would show it looking straight down; the ray renderer uses the rig convention.)

Collision: every robot collision geom has contype 2, conaffinity 1. Two robot geoms never touch
(2 & 1 == 0 both ways), while any geom with the default contype = conaffinity = 1 (floor, tables,
objects) collides with the robot. Purely visual geoms have contype = conaffinity = 0.

Physics (:func:`apply_sim_options`): ``TIMESTEP`` = 0.004 s, so one 25 Hz control step is
``CONTROL_SUBSTEPS`` = 10 physics steps; the implicitfast integrator (the servos' velocity
gains are integrated implicitly) and a small solver budget (6 iterations, 8 line-search) for
MJX. Arm links are gravity-compensated (``gravcomp`` = 1, like the real arm's controller), so
the position servos hold targets without a steady-state sag; a held payload still loads them.
The arm servos' forcerange (40 N m shoulder/elbow, 15 N m wrist) caps their speed on big steps.
"""

from __future__ import annotations

import mujoco
import numpy as np

from panovla_jax import embodiment
from panovla_jax.robot.wheels import WHEEL_NAMES, WHEEL_POSITIONS

TIMESTEP = 0.004  # s; 10 substeps per 25 Hz control step
CONTROL_SUBSTEPS = round(embodiment.CONTROL_DT / TIMESTEP)

# Chassis: a 0.6 x 0.45 box whose underside clears the wheel tops only partly (wheel wells).
CHASSIS_HALF = (0.30, 0.225, 0.10)  # half extents (m)
CHASSIS_CENTER_Z = 0.24  # chassis spans z 0.14 .. 0.34
DECK_Z = CHASSIS_CENTER_Z + CHASSIS_HALF[2]  # top of the chassis
CHASSIS_MASS = 60.0  # kg; the real base weighs ~60-75 kg
WHEEL_HALF_WIDTH = 0.04

# Arms on 2 cm mounting plates at the front of the deck, 0.3 m apart (left = +y).
PLATE_HALF = (0.05, 0.05, 0.01)
ARM_MOUNT_POS = {
    "left": (0.18, 0.15, DECK_Z + 2 * PLATE_HALF[2]),
    "right": (0.18, -0.15, DECK_Z + 2 * PLATE_HALF[2]),
}

# Mast behind the arms; the panorama rig sits 9 cm above its top, so the mast hides only the
# nadir (latitudes below about -72 deg), as the pole under a real 360 camera does.
MAST_XY = (-0.15, 0.0)
MAST_HALF_SIDE = 0.03
MAST_TOP_Z = 1.36
PANO_POS = (MAST_XY[0], MAST_XY[1], 1.45)
FRONT_CAMERA_POS = (MAST_XY[0] + 0.05, 0.0, 1.05)
FRONT_CAMERA_PITCH = 0.56  # rad below horizontal (~32 deg): optical axis meets z=0.7 at x~0.5
FRONT_CAMERA_FOVY = 70.0  # degrees (MuJoCo convention)
WRIST_CAMERA_FOVY = 70.0  # degrees
# Wrist cameras ride above the gripper (link6 -x is "up" at the home pose), tilted toward the TCP.
WRIST_CAMERA_POS = (-0.065, 0.0, 0.04)  # in the link6 frame
WRIST_CAMERA_TILT = 0.25  # rad toward the link6 axis

# PIPER chain (public MuJoCo model): (body, pos in parent, quat (w, x, y, z) in parent).
# Every joint i rotates about the local z of link i.
PIPER_CHAIN = (
    ("link1", (0.0, 0.0, 0.123), (0.707105, 0.0, 0.0, -0.707108)),
    ("link2", (0.0, 0.0, 0.0), (0.499998, 0.5, -0.500002, -0.5)),
    ("link3", (0.28358, 0.028726, 0.0), (0.998726, 0.0, 0.0, 0.0504536)),
    ("link4", (-0.24221, 0.068514, 0.0), (0.544767, -0.544769, -0.450809, 0.450808)),
    ("link5", (0.0, 0.0, 0.0), (0.707105, 0.707108, 0.0, 0.0)),
    ("link6", (0.0, 0.091, 0.0014165), (0.0, 0.0, -0.707105, -0.707108)),
)
TCP_OFFSET = 0.135  # m beyond joint6 along the link6 z axis

# Link masses (kg): public model values; the wrist body carries the gripper (~1.2 kg total).
LINK_MASS = {"link1": 0.1, "link2": 0.29, "link3": 0.29, "link4": 0.13, "link5": 0.14}
WRIST_MASS = 1.1
FINGER_MASS = 0.05

# Servo gains. Inertia seen by joints 1-3 is ~0.2-0.5 kg m^2 (armature 0.1 included), by 4-6
# ~0.1; kp and kv give damping ratios of ~1-1.3 (no overshoot) and ~50 ms time
# constants, well inside one 40 ms control period's worth of tracking.
ARM_KP = (800.0, 800.0, 800.0, 300.0, 300.0, 300.0)  # N m / rad
ARM_KV = (40.0, 40.0, 40.0, 15.0, 15.0, 15.0)  # N m s / rad, servo damping (implicit)
ARM_DAMPING = 0.5  # N m s / rad, passive joint friction
ARM_ARMATURE = 0.1  # kg m^2 (public model)
# Torque limits: shoulder/elbow must hold a 1.5 kg payload at ~0.6 m plus the wrist (~17 N m).
ARM_FORCE_LIMIT = (40.0, 40.0, 40.0, 15.0, 15.0, 15.0)  # N m
FINGER_KP = 1000.0  # N / m of mean opening: ~20 N squeeze at 2 cm of interference
FINGER_DAMPING = 10.0  # N s / m per finger (public model: 10.1)
FINGER_FORCE_LIMIT = 40.0  # N on the opening tendon
FINGER_FRICTION = (2.0, 0.05, 0.001)  # sliding, torsional, rolling; pads grip thin objects
# Stiffer pad contacts (timeconst 2.5 timesteps; default 0.02) so light fingers squeezing a
# light object sink ~1 mm into it rather than ~4 mm.
PAD_SOLREF_TIMECONST = 0.01
# Base velocity servos: robot ~65 kg, yaw inertia ~3 kg m^2 -> ~20 ms time constants.
BASE_KV = (3000.0, 3000.0, 150.0)  # N s/m, N s/m, N m s/rad
BASE_FORCE_LIMIT = (1500.0, 1500.0, 300.0)  # N, N, N m

# Finger pads: boxes whose inner faces meet on the link6 axis when the fingers are closed.
PAD_HALF = (0.012, 0.006, 0.0325)  # x (width), y (thickness), z (length along approach)
PAD_CENTER_Z = 0.1275  # pads span z 0.095 .. 0.16 around the TCP at 0.135
PALM_HALF = (0.022, 0.07, 0.02)
PALM_CENTER_Z = 0.075

HOME_QPOS: dict[str, float] = {
    **{name: 0.0 for name in embodiment.BASE_JOINTS},
    **{
        name: value
        for arm in embodiment.ARMS
        for name, value in zip(embodiment.arm_joint_names(arm), embodiment.PIPER_HOME)
    },
    **{
        name: embodiment.FINGER_RANGE[1]
        for arm in embodiment.ARMS
        for name in embodiment.finger_joint_names(arm)
    },
}

_COLLIDE = {"contype": 2, "conaffinity": 1}
_VISUAL = {"contype": 0, "conaffinity": 0, "density": 0.0}

_MATERIALS = {
    "robot_dark": (0.12, 0.12, 0.13, 1.0),
    "robot_gray": (0.6, 0.6, 0.62, 1.0),
    "robot_light": (0.9, 0.9, 0.9, 1.0),
    "robot_red": (0.8, 0.15, 0.15, 1.0),
    "robot_rubber": (0.05, 0.05, 0.05, 1.0),
}


def _quat_from_axes(x_axis, y_axis) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the frame whose x and y axes are given (z = x × y)."""
    x = np.asarray(x_axis, dtype=np.float64)
    x = x / np.linalg.norm(x)
    y = np.asarray(y_axis, dtype=np.float64)
    y = y - x * (x @ y)
    y = y / np.linalg.norm(y)
    mat = np.stack([x, y, np.cross(x, y)], axis=1)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.reshape(-1))
    return quat


def _looking_quat(forward, up) -> np.ndarray:
    """Quaternion of a MuJoCo camera frame (looks along -z, +y up) looking along ``forward``."""
    f = np.asarray(forward, dtype=np.float64)
    u = np.asarray(up, dtype=np.float64)
    return _quat_from_axes(np.cross(f, u), u)


def apply_sim_options(spec: mujoco.MjSpec) -> None:
    """Physics options the robot is tuned for (timestep, solver budget suited to MJX)."""
    spec.option.timestep = TIMESTEP
    # Implicit in velocity, so the servos' kv terms stay stable at this timestep.
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.iterations = 6
    spec.option.ls_iterations = 8


def _geom(body, name, gtype, *, size, material, pos=None, quat=None, fromto=None, mass=None, **kw):
    g = body.add_geom(name=name, type=gtype, size=list(size) + [0.0] * (3 - len(size)))
    g.material = material
    if fromto is not None:
        g.fromto = list(fromto)
    if pos is not None:
        g.pos = list(pos)
    if quat is not None:
        g.quat = list(quat)
    if mass is not None:
        g.mass = mass
    for key, value in kw.items():
        setattr(g, key, value)
    return g


def _add_arm(spec: mujoco.MjSpec, base: mujoco.MjsBody, arm: str, prefix: str) -> None:
    P = prefix
    BOX, CAP, SPH, CYL = (
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
    )
    mount = base.add_body(name=f"{P}{arm}_base_link", pos=list(ARM_MOUNT_POS[arm]))
    _geom(
        mount,
        f"{P}{arm}_plate",
        BOX,
        size=PLATE_HALF,
        pos=(0, 0, -PLATE_HALF[2]),
        material=P + "robot_dark",
        **_VISUAL,
    )
    _geom(
        mount,
        f"{P}{arm}_base_column",
        CYL,
        size=(0.04, 0.05),
        pos=(0, 0, 0.05),
        material=P + "robot_gray",
        **_VISUAL,
    )

    # Hinge ranges are given in radians; the spec converts them if it is in degree mode.
    angle_unit = 180.0 / np.pi if spec.compiler.degree else 1.0
    parent = mount
    links = {}
    joint_names = embodiment.arm_joint_names(arm)
    for (link, pos, quat), joint_name, (lo, hi) in zip(
        PIPER_CHAIN, joint_names, embodiment.PIPER_JOINT_RANGES
    ):
        body = parent.add_body(name=f"{P}{arm}_{link}", pos=list(pos), quat=list(quat))
        body.gravcomp = 1.0
        body.add_joint(
            name=P + joint_name,
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0, 0, 1],
            range=[lo * angle_unit, hi * angle_unit],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=ARM_DAMPING,
            armature=ARM_ARMATURE,
        )
        links[link] = body
        parent = body

    red, gray, dark = P + "robot_red", P + "robot_gray", P + "robot_dark"
    # link1: the shoulder housing around the joint2 axis (link1 local x is that axis at q1 = 0).
    _geom(
        links["link1"],
        f"{P}{arm}_link1_geom",
        CAP,
        size=(0.04,),
        fromto=(-0.035, 0, 0, 0.035, 0, 0),
        material=gray,
        mass=LINK_MASS["link1"],
        **_COLLIDE,
    )
    # link2: upper arm from joint2 to joint3.
    _geom(
        links["link2"],
        f"{P}{arm}_link2_geom",
        CAP,
        size=(0.035,),
        fromto=(0, 0, 0) + PIPER_CHAIN[2][1],
        material=red,
        mass=LINK_MASS["link2"],
        **_COLLIDE,
    )
    # link3: forearm from joint3 to the wrist (joint4/joint5 centre).
    _geom(
        links["link3"],
        f"{P}{arm}_link3_geom",
        CAP,
        size=(0.03,),
        fromto=(0, 0, 0) + PIPER_CHAIN[3][1],
        material=gray,
        mass=LINK_MASS["link3"],
        **_COLLIDE,
    )
    _geom(
        links["link4"],
        f"{P}{arm}_link4_geom",
        SPH,
        size=(0.034,),
        material=dark,
        mass=LINK_MASS["link4"],
        **_COLLIDE,
    )
    # link5: wrist pitch housing out to joint6.
    _geom(
        links["link5"],
        f"{P}{arm}_link5_geom",
        CAP,
        size=(0.03,),
        fromto=(0, 0, 0, 0, 0.07, 0),
        material=gray,
        mass=LINK_MASS["link5"],
        **_COLLIDE,
    )
    # link6: wrist flange + gripper palm; carries most of the 1.2 kg end effector.
    wrist = links["link6"]
    _geom(
        wrist,
        f"{P}{arm}_flange_geom",
        CAP,
        size=(0.03,),
        fromto=(0, 0, 0.0, 0, 0, 0.045),
        material=dark,
        mass=0.4 * WRIST_MASS,
        **_COLLIDE,
    )
    _geom(
        wrist,
        f"{P}{arm}_palm_geom",
        BOX,
        size=PALM_HALF,
        pos=(0, 0, PALM_CENTER_Z),
        material=gray,
        mass=0.6 * WRIST_MASS,
        **_COLLIDE,
    )
    site = wrist.add_site(name=f"{P}{arm}_gripper_site", pos=[0, 0, TCP_OFFSET])
    site.size = [0.006, 0, 0]
    site.rgba = [1, 0.8, 0, 0.0]

    # Fingers: joint7 opens toward +y, joint8 toward -y. At q = 0 the pads meet on the axis.
    for joint_name, sign in zip(embodiment.finger_joint_names(arm), (1.0, -1.0)):
        finger = wrist.add_body(name=f"{P}{joint_name.replace('joint', 'finger')}")
        finger.gravcomp = 1.0
        finger.add_joint(
            name=P + joint_name,
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, sign, 0],
            range=list(embodiment.FINGER_RANGE),
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=FINGER_DAMPING,
            armature=0.01,
        )
        _geom(
            finger,
            f"{P}{joint_name}_pad",
            BOX,
            size=PAD_HALF,
            pos=(0, sign * PAD_HALF[1], PAD_CENTER_Z),
            material=P + "robot_rubber",
            mass=FINGER_MASS,
            friction=list(FINGER_FRICTION),
            condim=4,
            solref=[PAD_SOLREF_TIMECONST, 1.0],
            **_COLLIDE,
        )

    j7, j8 = (P + n for n in embodiment.finger_joint_names(arm))
    eq = spec.add_equality(name=f"{P}{arm}_finger_coupling", type=mujoco.mjtEq.mjEQ_JOINT)
    eq.name1, eq.name2 = j8, j7
    eq.data = [0, 1, 0, 0, 0] + [0.0] * (len(eq.data) - 5)
    tendon = spec.add_tendon(name=f"{P}{arm}_finger_opening")
    tendon.wrap_joint(j7, 0.5)
    tendon.wrap_joint(j8, 0.5)

    # Wrist camera: above the palm, looking along the approach axis, tilted toward the TCP.
    c, s = np.cos(WRIST_CAMERA_TILT), np.sin(WRIST_CAMERA_TILT)
    wrist.add_camera(
        name=f"{P}{arm}_wrist",
        pos=list(WRIST_CAMERA_POS),
        quat=list(_looking_quat((s, 0.0, c), (-c, 0.0, s))),
        fovy=WRIST_CAMERA_FOVY,
    )


def _add_actuators(spec: mujoco.MjSpec, prefix: str) -> None:
    P = prefix
    fixed, affine = mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_AFFINE
    true = mujoco.mjtLimited.mjLIMITED_TRUE

    def servo(name, target, trntype, gain, bias, ctrlrange, force):
        a = spec.add_actuator(name=name, target=target, trntype=trntype)
        a.gaintype, a.biastype = fixed, affine
        a.gainprm = [gain] + [0.0] * (len(a.gainprm) - 1)
        a.biasprm = list(bias) + [0.0] * (len(a.biasprm) - 3)
        a.ctrllimited, a.ctrlrange = true, list(ctrlrange)
        a.forcelimited, a.forcerange = true, [-force, force]

    joint = mujoco.mjtTrn.mjTRN_JOINT
    for arm in embodiment.ARMS:
        for name, (lo, hi), kp, kv, force in zip(
            embodiment.arm_joint_names(arm),
            embodiment.PIPER_JOINT_RANGES,
            ARM_KP,
            ARM_KV,
            ARM_FORCE_LIMIT,
        ):
            servo(P + name, P + name, joint, kp, (0.0, -kp, -kv), (lo, hi), force)
    # Gripper: force = kp * (open * (1 - ctrl) - opening) = -kp*open*ctrl + kp*open - kp*opening.
    opened = embodiment.FINGER_RANGE[1]
    for arm, name in zip(embodiment.ARMS, embodiment.GRIPPER_ACTUATORS):
        servo(
            P + name,
            f"{P}{arm}_finger_opening",
            mujoco.mjtTrn.mjTRN_TENDON,
            -FINGER_KP * opened,
            (FINGER_KP * opened, -FINGER_KP, 0.0),
            (0.0, 1.0),
            FINGER_FORCE_LIMIT,
        )
    # Base: velocity servos force = kv * (ctrl - qvel), world-frame rates.
    limits = (embodiment.BASE_MAX_LINEAR, embodiment.BASE_MAX_LINEAR, embodiment.BASE_MAX_ANGULAR)
    for act, jnt, kv, limit, force in zip(
        embodiment.BASE_ACTUATORS, embodiment.BASE_JOINTS, BASE_KV, limits, BASE_FORCE_LIMIT
    ):
        servo(P + act, P + jnt, joint, kv, (0.0, 0.0, -kv), (-limit, limit), force)


def add_robot(spec: mujoco.MjSpec, *, prefix: str = "", sim_options: bool = True) -> None:
    """Add the whole robot (materials, bodies, tendons, equalities, actuators) to ``spec``.

    The robot stands at the world origin facing +x. Every name gets ``prefix`` in front (the
    embodiment's names hold for ``prefix=""``). With ``sim_options`` the spec's physics options
    are set to what the robot is tuned for (:func:`apply_sim_options`).
    """
    P = prefix
    for name, rgba in _MATERIALS.items():
        spec.add_material(name=P + name, rgba=list(rgba))
    if sim_options:
        apply_sim_options(spec)

    BOX, CYL = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER
    base = spec.worldbody.add_body(name=P + embodiment.BASE_BODY)
    slide, hinge = mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE
    for name, jtype, axis in zip(
        embodiment.BASE_JOINTS, (slide, slide, hinge), ((1, 0, 0), (0, 1, 0), (0, 0, 1))
    ):
        base.add_joint(name=P + name, type=jtype, axis=list(axis), armature=1.0)

    _geom(
        base,
        P + "chassis",
        BOX,
        size=CHASSIS_HALF,
        pos=(0, 0, CHASSIS_CENTER_Z),
        material=P + "robot_dark",
        mass=CHASSIS_MASS,
        **_COLLIDE,
    )
    # Wheels: drawn only; the planar joints move the base.
    r = embodiment.BASE_WHEEL_RADIUS
    axle = [np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0]  # cylinder axis along the base y
    for wname, (x, y) in zip(WHEEL_NAMES, WHEEL_POSITIONS):
        _geom(
            base,
            f"{P}wheel_{wname}",
            CYL,
            size=(r, WHEEL_HALF_WIDTH),
            pos=(x, y, r),
            quat=axle,
            material=P + "robot_rubber",
            friction=[0.0, 0.0, 0.0],
            **_VISUAL,
        )
    # Mast: it ends below the rig so no ray starts inside a geom.
    mast_half_h = (MAST_TOP_Z - DECK_Z) / 2
    _geom(
        base,
        P + "mast",
        BOX,
        size=(MAST_HALF_SIDE, MAST_HALF_SIDE, mast_half_h),
        pos=(*MAST_XY, DECK_Z + mast_half_h),
        material=P + "robot_gray",
        mass=3.0,
        **_COLLIDE,
    )

    pitch = FRONT_CAMERA_PITCH
    forward = (np.cos(pitch), 0.0, -np.sin(pitch))
    up = (np.sin(pitch), 0.0, np.cos(pitch))
    base.add_camera(
        name=P + "front",
        pos=list(FRONT_CAMERA_POS),
        quat=list(_looking_quat(forward, up)),
        fovy=FRONT_CAMERA_FOVY,
    )
    # Rig frame, not a view: x forward, y left, z up (identity in the base frame).
    base.add_camera(name=P + embodiment.PANO_CAMERA, pos=list(PANO_POS), quat=[1, 0, 0, 0])

    for arm in embodiment.ARMS:
        _add_arm(spec, base, arm, prefix)
    _add_actuators(spec, prefix)


def robot_spec() -> mujoco.MjSpec:
    """Floor, light and the robot alone, with a ``home`` keyframe."""
    spec = mujoco.MjSpec()
    spec.modelname = "panovla_robot"
    spec.add_material(name="floor", rgba=[0.55, 0.55, 0.5, 1.0])
    floor = spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], material="floor"
    )
    floor.size = [5.0, 5.0, 0.05]
    spec.worldbody.add_light(
        name="sun", pos=[0, 0, 4], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    )
    add_robot(spec)
    model = spec.compile()
    spec.add_key(name="home", qpos=list(home_qpos(model)), ctrl=list(home_ctrl(model)))
    return spec


def robot_model() -> mujoco.MjModel:
    """Compiled :func:`robot_spec`."""
    return robot_spec().compile()


def home_qpos(model: mujoco.MjModel, *, prefix: str = "") -> np.ndarray:
    """``model.qpos0`` with the robot's joints set to :data:`HOME_QPOS` (looked up by name)."""
    qpos = np.array(model.qpos0, dtype=np.float64)
    for name, value in HOME_QPOS.items():
        qpos[model.joint(prefix + name).qposadr[0]] = value
    return qpos


def home_ctrl(model: mujoco.MjModel, *, prefix: str = "") -> np.ndarray:
    """Controls that hold the home pose: arm targets at home, grippers open, base still."""
    ctrl = np.zeros(model.nu, dtype=np.float64)
    for name in embodiment.ARM_JOINTS:
        ctrl[model.actuator(prefix + name).id] = HOME_QPOS[name]
    return ctrl
