"""Shared scene pieces for the tasks: floor, room walls, tables, objects, materials, segmentation.

Every task scene is an ``MjSpec`` holding the robot (``panovla_jax.robot.add_robot``) and the
task's fixtures and objects built from primitives with the helpers here. Geometry is fixed per
task (MJX batches one model over all envs); layouts are randomised at reset through the qpos of
free and slide joints and through mocap bodies.

Naming: every geom added here is named ``"<class>.<object>[.<part>]"`` where ``<class>`` is one
of :data:`SEG_CLASSES`; :func:`geom_classes` reads the segmentation class of every geom back
from the compiled model by that prefix. Geoms without such a prefix belong to the robot.

Collision: the robot's geoms have contype 2 / conaffinity 1 (see ``panovla_jax.robot.mjcf``).
Fixtures and objects here keep MuJoCo's default contype = conaffinity = 1, so they may touch each
other and the robot; purely visual pieces (stains, target marks, rails) have both 0, and
:func:`restrict_contacts` excludes the body pairs no task needs (MJX cost grows with pairs).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from panovla_jax import embodiment
from panovla_jax.robot import mjcf as robot_mjcf

# Semantic classes of the ground-truth segmentation; the index is the class id.
SEG_CLASSES = (
    "background",  # rays that hit nothing
    "floor",
    "wall",
    "ceiling",
    "table",
    "robot",
    "pen",
    "holder",
    "block",
    "target_area",
    "curtain",
    "window",
    "cloth",
    "stain",
)
SEG_ID = {name: i for i, name in enumerate(SEG_CLASSES)}

# Materials of the scene pieces (rgba); the robot brings its own.
MATERIALS = {
    "floor": (0.55, 0.53, 0.48, 1.0),
    "wall": (0.86, 0.85, 0.8, 1.0),
    "ceiling": (0.95, 0.95, 0.93, 1.0),
    "table": (0.62, 0.45, 0.3, 1.0),
    "table_long": (0.7, 0.7, 0.72, 1.0),
    "pen": (0.1, 0.25, 0.85, 1.0),
    "holder": (0.2, 0.6, 0.3, 1.0),
    "block_a": (0.9, 0.55, 0.1, 1.0),
    "block_b": (0.6, 0.2, 0.7, 1.0),
    "target_area": (0.95, 0.95, 0.2, 1.0),
    "curtain": (0.75, 0.2, 0.25, 1.0),
    "curtain_handle": (0.25, 0.25, 0.25, 1.0),
    "window": (0.55, 0.75, 0.95, 1.0),
    "rail": (0.3, 0.3, 0.3, 1.0),
    "cloth": (0.2, 0.7, 0.85, 1.0),
    "stain": (0.35, 0.22, 0.1, 1.0),
}

BOX = mujoco.mjtGeom.mjGEOM_BOX
PLANE = mujoco.mjtGeom.mjGEOM_PLANE
_VISUAL = {"contype": 0, "conaffinity": 0}

# Friction of everything the grippers pick up: high enough that the pads hold under load.
OBJECT_FRICTION = (1.5, 0.02, 0.001)


@dataclasses.dataclass(frozen=True)
class Table:
    """A solid table (one box from the floor up), axis-aligned in the world."""

    name: str  # object name used in geom names
    center_xy: tuple[float, float]  # world centre of the top (m)
    half_xy: tuple[float, float]  # half extents of the top along world x and y (m)
    height: float  # top surface height (m)
    material: str = "table"  # one of MATERIALS


def new_scene(name: str) -> mujoco.MjSpec:
    """A spec holding the scene materials, floor, lights and the robot at the origin."""
    spec = mujoco.MjSpec()
    spec.modelname = name
    for mat, rgba in MATERIALS.items():
        spec.add_material(name=mat, rgba=list(rgba))
    floor = spec.worldbody.add_geom(name="floor.main", type=PLANE, material="floor")
    floor.size = [6.0, 6.0, 0.05]
    spec.worldbody.add_light(
        name="sun", pos=[0, 0, 4], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    )
    robot_mjcf.add_robot(spec)
    return spec


def add_room(spec: mujoco.MjSpec, half_x: float, half_y: float, height: float = 2.0) -> None:
    """Four walls enclosing [-half_x, half_x] x [-half_y, half_y], as inward-facing planes,
    and a ceiling at ``height``.

    Planes (seen and touched from the room side only) collide with boxes cheaply in MJX.
    """
    r = np.sqrt(0.5)
    walls = {
        # name: (centre xy, quat turning the plane normal inward, plane half sizes)
        "north": ((half_x, 0.0), (r, 0.0, -r, 0.0), (height / 2, half_y)),
        "south": ((-half_x, 0.0), (r, 0.0, r, 0.0), (height / 2, half_y)),
        "west": ((0.0, half_y), (r, r, 0.0, 0.0), (half_x, height / 2)),
        "east": ((0.0, -half_y), (r, -r, 0.0, 0.0), (half_x, height / 2)),
    }
    for side, ((x, y), quat, (sx, sy)) in walls.items():
        spec.worldbody.add_geom(
            name=f"wall.{side}",
            type=PLANE,
            size=[sx, sy, 0.1],
            pos=[x, y, height / 2],
            quat=list(quat),
            material="wall",
        )
    # Drawn only, so that upward panorama rays see a ceiling rather than the void.
    spec.worldbody.add_geom(
        name="ceiling.main",
        type=PLANE,
        size=[half_x, half_y, 0.1],
        pos=[0.0, 0.0, height],
        quat=[0.0, 1.0, 0.0, 0.0],
        material="ceiling",
        **_VISUAL,
    )


def add_table(spec: mujoco.MjSpec, table: Table) -> None:
    """A static solid table (robot chassis cannot drive under it)."""
    h = table.height / 2
    spec.worldbody.add_geom(
        name=f"table.{table.name}",
        type=BOX,
        size=[table.half_xy[0], table.half_xy[1], h],
        pos=[table.center_xy[0], table.center_xy[1], h],
        material=table.material,
    )


def add_free_box(
    spec: mujoco.MjSpec,
    name: str,
    seg_class: str,
    half: tuple[float, float, float],
    mass: float,
    material: str,
) -> str:
    """A free-floating box body named ``name``; returns its free joint's name.

    Its pose is set at reset through the joint's qpos, so it is created at the origin.
    """
    body = spec.worldbody.add_body(name=name)
    joint = f"{name}_free"
    body.add_freejoint(name=joint)
    g = body.add_geom(name=f"{seg_class}.{name}", type=BOX, size=list(half), material=material)
    g.mass = mass
    g.friction = list(OBJECT_FRICTION)
    g.condim = 4
    return joint


def add_tray(
    spec: mujoco.MjSpec,
    name: str,
    inner_half: float,
    wall_height: float,
    mass: float,
    material: str = "holder",
) -> str:
    """A square open-top tray (pen holder) as one free body; returns its free joint's name.

    The body origin is the centre of the tray's underside; the floor plate is 1 cm thick and the
    four walls 1 cm thick rise ``wall_height`` above the plate. Only the plate collides (what is
    put in the tray rests on it); the walls are drawn but keep MJX's contact set small.
    """
    body = spec.worldbody.add_body(name=name)
    joint = f"{name}_free"
    body.add_freejoint(name=joint)
    plate_h, wall_t = 0.005, 0.005
    outer = inner_half + 2 * wall_t
    body.add_geom(
        name=f"holder.{name}.plate",
        type=BOX,
        size=[outer, outer, plate_h],
        pos=[0, 0, plate_h],
        material=material,
        mass=0.4 * mass,
    )
    wz = 2 * plate_h + wall_height / 2
    off = inner_half + wall_t
    for side, (x, y, hx, hy) in {
        "px": (off, 0.0, wall_t, outer),
        "nx": (-off, 0.0, wall_t, outer),
        "py": (0.0, off, inner_half, wall_t),
        "ny": (0.0, -off, inner_half, wall_t),
    }.items():
        body.add_geom(
            name=f"holder.{name}.{side}",
            type=BOX,
            size=[hx, hy, wall_height / 2],
            pos=[x, y, wz],
            material=material,
            mass=0.15 * mass,
            **_VISUAL,
        )
    return joint


def add_visual_patch(
    spec: mujoco.MjSpec, name: str, seg_class: str, half_xy: tuple[float, float], material: str
) -> str:
    """A flat (2 mm) visual-only square on a mocap body named ``name``; returns the body name.

    Its position comes from ``data.mocap_pos`` (set at reset, and moved by the task, e.g. a
    wiped stain sinks out of sight into the table).
    """
    body = spec.worldbody.add_body(name=name, mocap=True)
    body.add_geom(
        name=f"{seg_class}.{name}",
        type=BOX,
        size=[half_xy[0], half_xy[1], 0.001],
        material=material,
        **_VISUAL,
    )
    return name


def add_static_patch(
    spec: mujoco.MjSpec,
    name: str,
    seg_class: str,
    center: tuple[float, float, float],
    half: tuple[float, float, float],
    material: str,
) -> None:
    """A static visual-only box in the world (marks, window pane, rails)."""
    spec.worldbody.add_geom(
        name=f"{seg_class}.{name}", type=BOX, size=list(half), pos=list(center), material=material,
        **_VISUAL,
    )  # fmt: skip


def add_curtain_panel(
    spec: mujoco.MjSpec,
    name: str,
    closed_center: tuple[float, float, float],
    half: tuple[float, float, float],
    travel: tuple[float, float],
    handle_offset_y: float,
) -> tuple[str, str]:
    """A curtain panel on a slide joint along world y; returns (joint name, handle body name).

    ``closed_center`` is the panel's centre when the joint is at 0; ``travel`` the joint range
    (m, along +y). The handle is a vertical bar standing out 5 cm toward -x from the panel's
    face, ``handle_offset_y`` from the panel centre; the grippers close around it. Damping and
    dry friction make the panel stay where it is left.
    """
    body = spec.worldbody.add_body(name=name, pos=list(closed_center))
    joint = f"{name}_slide"
    body.add_joint(
        name=joint,
        type=mujoco.mjtJoint.mjJNT_SLIDE,
        axis=[0, 1, 0],
        range=list(travel),
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        damping=30.0,
        frictionloss=3.0,
        armature=0.5,
    )
    panel = body.add_geom(
        name=f"curtain.{name}.panel", type=BOX, size=list(half), material="curtain"
    )
    panel.mass = 1.0
    handle = body.add_body(name=f"{name}_handle", pos=[-half[0] - 0.035, handle_offset_y, 0.0])
    # A vertical bar (1.6 cm square, 24 cm tall) on a short standoff.
    hg = handle.add_geom(
        name=f"curtain.{name}.handle", type=BOX, size=[0.008, 0.008, 0.12],
        material="curtain_handle",
    )  # fmt: skip
    hg.mass = 0.1
    hg.friction = list(OBJECT_FRICTION)
    hg.condim = 4
    handle.add_geom(
        name=f"curtain.{name}.standoff", type=BOX, size=[0.02, 0.006, 0.006],
        pos=[0.025, 0.0, 0.1], material="curtain_handle", mass=0.02,
        **_VISUAL,
    )  # fmt: skip
    return joint, f"{name}_handle"


def geom_classes(model: mujoco.MjModel) -> np.ndarray:
    """Segmentation class id of every geom, ``[ngeom]`` uint8, from the name prefixes.

    Geoms whose name has no ``"<class>."`` prefix of a known class are the robot's.
    """
    out = np.full(model.ngeom, SEG_ID["robot"], dtype=np.uint8)
    for i in range(model.ngeom):
        name = model.geom(i).name
        prefix = name.split(".", 1)[0] if "." in name else ""
        if prefix in SEG_ID:
            out[i] = SEG_ID[prefix]
    return out


def free_qpos(pos, yaw, xp=np):
    """Free-joint qpos [7] (position, then quaternion w, x, y, z) of a body turned by ``yaw``."""
    half = 0.5 * yaw
    return xp.concatenate(
        [xp.asarray(pos), xp.stack([xp.cos(half), 0.0 * half, 0.0 * half, xp.sin(half)])]
    )


# The arena of Move Pen and Move Block: three solid tables around the robot's start, one ahead
# (+x), one to the left (+y) and one to the right (-y). The front table stands further out
# (0.95 m) than the side ones (0.70 m), so that the chassis, working at a side table near its
# front end, stays clear of the front table. Table tops are low enough (0.36 m) for the PIPER to
# grasp from straight above.
TABLE_HEIGHT = 0.36
ARENA_SIDES = ("front", "left", "right")
# Yaw the robot faces when it looks straight at each arena table, in ARENA_SIDES order.
ARENA_YAW = (0.0, np.pi / 2, -np.pi / 2)
# Distance of each arena table's near edge from the origin (m), in ARENA_SIDES order.
ARENA_EDGE = (0.95, 0.70, 0.70)
ARENA_TABLES = (
    Table("front", (ARENA_EDGE[0] + 0.25, 0.0), (0.25, 0.55), TABLE_HEIGHT),
    Table("left", (0.0, ARENA_EDGE[1] + 0.25), (0.55, 0.25), TABLE_HEIGHT),
    Table("right", (0.0, -ARENA_EDGE[2] - 0.25), (0.55, 0.25), TABLE_HEIGHT),
)
ARENA_ROOM_HALF = (2.0, 2.0)


def add_arena(spec: mujoco.MjSpec) -> None:
    """The room and the three arena tables."""
    add_room(spec, *ARENA_ROOM_HALF)
    for table in ARENA_TABLES:
        add_table(spec, table)


def table_point(side, u, depth, xp=np):
    """World xy [.., 2] of a point on the arena table of index ``side`` (ARENA_SIDES order).

    ``u`` runs along the table's near edge (positive to the left of a robot facing the table),
    ``depth`` from the near edge into the table. ``side`` may be a traced int.
    """
    yaw = xp.asarray(ARENA_YAW)[side]
    edge = xp.asarray(ARENA_EDGE)[side]
    c, s = xp.cos(yaw), xp.sin(yaw)
    r = edge + depth
    return xp.stack([r * c - u * s, r * s + u * c], axis=-1)


def _robot_bodies(spec: mujoco.MjSpec) -> tuple[list[str], list[str]]:
    """(every robot body, the gripper bodies: each arm's link6 and fingers)."""
    base = spec.body(embodiment.BASE_BODY)
    robot = [base.name] + [b.name for b in base.find_all(mujoco.mjtObj.mjOBJ_BODY)]
    gripper = []
    for arm in embodiment.ARMS:
        wrist = spec.body(f"{arm}_link6")
        gripper += [wrist.name] + [b.name for b in wrist.find_all(mujoco.mjtObj.mjOBJ_BODY)]
    return robot, gripper


def restrict_contacts(
    spec: mujoco.MjSpec,
    *,
    graspable: tuple[str, ...] = (),
    passive: tuple[str, ...] = (),
    handles: tuple[str, ...] = (),
    inert: tuple[str, ...] = (),
) -> None:
    """Exclude the contacts the tasks never need, so that MJX's fixed contact set stays small.

    MJX evaluates every geom pair that may collide at every step, so the scene keeps only: the
    chassis (body ``base``) against the fixtures (floor, walls, tables); ``graspable`` bodies
    against the fixtures, the other objects and the GRIPPERS (each arm's link6 and fingers);
    ``passive`` bodies (e.g. the pen tray) against the fixtures and objects; ``handles`` against
    the grippers only; ``inert`` bodies (e.g. curtain panels, which move on their joint) against
    nothing. The arm links up to the wrist touch nothing (the experts keep them clear).
    """
    robot, gripper = _robot_bodies(spec)
    not_gripper = [b for b in robot if b not in gripper]
    for body in robot:
        if body != embodiment.BASE_BODY:
            spec.add_exclude(bodyname1="world", bodyname2=body)
    for obj in graspable:
        for body in not_gripper:
            spec.add_exclude(bodyname1=obj, bodyname2=body)
    for obj in passive:
        for body in robot:
            spec.add_exclude(bodyname1=obj, bodyname2=body)
    loners = handles + inert
    for i, obj in enumerate(loners):
        spec.add_exclude(bodyname1="world", bodyname2=obj)
        for body in not_gripper if obj in handles else robot:
            spec.add_exclude(bodyname1=obj, bodyname2=body)
        for other in graspable + passive + loners[i + 1 :]:
            spec.add_exclude(bodyname1=obj, bodyname2=other)
