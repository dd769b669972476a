"""Move Pen: place the pen in its holder (spatial settings front / left / right).

The arena has three tables (ahead, left, right of the robot's start; ``sim.scene.add_arena``).
The spatial setting names the table that holds the pen and its holder — a square open tray —
so in ``left`` and ``right`` both lie about 90° to the side of the robot, outside the front
camera's view, and the robot must turn (and drive) to them. The pen is a 13 cm box marker lying
flat at a random place and yaw; the tray sits at another place on the same table.

Stages:
  ``approach_pen``: a gripper's TCP comes within 5 cm of the pen;
  ``grasp_pen``: the pen is lifted at least 3 cm above where it rests on the table;
  ``place_pen``: the pen rests inside the tray (centre within the tray's inner square, no higher
  than 3 cm above the tray floor) and no closed gripper holds it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sim import scene
from sim.tasks.base import Task, held_by, near_tcp, quat_yaw, uniform

PEN_HALF = (0.065, 0.009, 0.009)  # half extents of the pen (m)
PEN_MASS = 0.02  # kg
TRAY_INNER_HALF = 0.07  # half side of the tray's inner square (m)
TRAY_WALL_HEIGHT = 0.03  # m above the tray floor
TRAY_FLOOR = 0.01  # tray floor thickness (m); the body origin is the tray's underside
TRAY_MASS = 0.3  # kg
LIFT_HEIGHT = 0.03  # m above rest for "grasped"
APPROACH_RADIUS = 0.05  # m
HOLD_RADIUS = 0.05  # m: a closed gripper this close to the pen holds it
START_XY_JITTER = 0.1  # m, robot start position noise about the origin
START_YAW_JITTER = 0.35  # rad, robot start yaw noise about facing +x


class MovePen(Task):
    name = "move_pen"
    settings = ("front", "left", "right")
    stages = ("approach_pen", "grasp_pen", "place_pen")
    max_steps = 500
    tracked_bodies = ("pen", "pen_holder")

    def build(self, spec: mujoco.MjSpec) -> None:
        scene.add_arena(spec)
        scene.add_free_box(spec, "pen", "pen", PEN_HALF, PEN_MASS, "pen")
        scene.add_tray(spec, "pen_holder", TRAY_INNER_HALF, TRAY_WALL_HEIGHT, TRAY_MASS)
        scene.restrict_contacts(spec, graspable=("pen",), passive=("pen_holder",))

    def instruction(self, setting: str) -> str:
        self.setting_index(setting)
        return "put the pen into the pen holder"

    def sample_layout(self, key: jax.Array, setting: jax.Array) -> dict:
        k = jax.random.split(key, 9)
        # Setting i ("front", "left", "right") is arena table i.
        table_yaw = jnp.asarray(scene.ARENA_YAW)[setting]
        u_pen = uniform(k[0], -0.3, 0.3)
        gap = uniform(k[1], 0.2, 0.34) * jnp.where(jax.random.bernoulli(k[2]), 1.0, -1.0)
        u_tray = u_pen + gap
        u_tray = jnp.where(jnp.abs(u_tray) > 0.4, u_pen - gap, u_tray)
        pen_xy = scene.table_point(setting, u_pen, uniform(k[3], 0.08, 0.17), xp=jnp)
        tray_xy = scene.table_point(setting, u_tray, uniform(k[4], 0.11, 0.15), xp=jnp)
        top = scene.TABLE_HEIGHT
        pen = scene.free_qpos(
            jnp.array([pen_xy[0], pen_xy[1], top + PEN_HALF[2]]), uniform(k[5], -jnp.pi, jnp.pi),
            xp=jnp,
        )  # fmt: skip
        tray = scene.free_qpos(
            jnp.array([tray_xy[0], tray_xy[1], top]), table_yaw + uniform(k[6], -0.3, 0.3), xp=jnp
        )
        base = jnp.concatenate(
            [
                uniform(k[7], -START_XY_JITTER, START_XY_JITTER, (2,)),
                uniform(k[8], -START_YAW_JITTER, START_YAW_JITTER, (1,)),
            ]
        )
        return {
            "base": base,
            "qpos": {"pen_free": pen, "pen_holder_free": tray},
            "mocap": {},
            "aux": {"pen_rest_z": jnp.asarray(top + PEN_HALF[2])},
        }

    def conditions(self, view, memory, layout, xp=np) -> list:
        pen = view["body_pos"]["pen"]
        tray = view["body_pos"]["pen_holder"]
        approach = near_tcp(view, pen, APPROACH_RADIUS, xp)
        lifted = pen[2] > layout["aux"]["pen_rest_z"] + LIFT_HEIGHT
        # Pen centre in the tray frame.
        yaw = quat_yaw(view["body_quat"]["pen_holder"], xp)
        d = pen[:2] - tray[:2]
        c, s = xp.cos(yaw), xp.sin(yaw)
        lx, ly = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        inside = xp.logical_and(xp.abs(lx) < TRAY_INNER_HALF, xp.abs(ly) < TRAY_INNER_HALF)
        low = pen[2] < tray[2] + TRAY_FLOOR + PEN_HALF[2] + 0.03
        released = xp.logical_not(held_by(view, pen, HOLD_RADIUS, xp))
        placed = xp.logical_and(xp.logical_and(inside, low), released)
        return [approach, lifted, placed]
