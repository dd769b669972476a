"""Move Block: transfer the blocks to the front area (spatial settings left / right / both).

The arena of Move Pen (three tables). Two blocks start on the side tables — both on the left
table (``left``), both on the right table (``right``) or one on each (``both``) — about 90° to
the side of the robot, outside the front camera's view. The front area is a marked rectangle on
the table ahead, at a random place along its edge.

Stages (counted over the blocks, so either block may go first):
  ``first_grasped``: a block is lifted at least 3 cm above its resting height;
  ``first_placed``: one block rests inside the front area, released;
  ``second_grasped``: the other block is lifted while the first rests in the area;
  ``second_placed``: both blocks rest inside the area, released.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sim import scene
from sim.tasks.base import Task, held_by, uniform

BLOCK_HALF = 0.022  # half side of the cube blocks (m)
BLOCK_MASS = 0.05  # kg
BLOCKS = ("block_a", "block_b")
AREA_HALF = (0.11, 0.16)  # half extents of the front area along world x (depth) and y (edge)
AREA_DEPTH = 0.15  # depth of the area's centre from the front table's near edge (m)
LIFT_HEIGHT = 0.03  # m above rest for "grasped"
REST_TOL = 0.012  # m above rest that still counts as resting
HOLD_RADIUS = 0.05  # m
START_XY_JITTER = 0.1
START_YAW_JITTER = 0.35

# Arena table (scene.ARENA_SIDES index: 1 left, 2 right) of each block per setting
# (left, right, both).
_BLOCK_TABLE = jnp.array([[1, 1], [2, 2], [1, 2]])


class MoveBlock(Task):
    name = "move_block"
    settings = ("left", "right", "both")
    stages = ("first_grasped", "first_placed", "second_grasped", "second_placed")
    max_steps = 900
    tracked_bodies = BLOCKS + ("target_area",)

    def build(self, spec: mujoco.MjSpec) -> None:
        scene.add_arena(spec)
        for block, mat in zip(BLOCKS, ("block_a", "block_b")):
            scene.add_free_box(spec, block, "block", (BLOCK_HALF,) * 3, BLOCK_MASS, mat)
        scene.add_visual_patch(spec, "target_area", "target_area", AREA_HALF, "target_area")
        scene.restrict_contacts(spec, graspable=BLOCKS)

    def instruction(self, setting: str) -> str:
        self.setting_index(setting)
        return "move the blocks to the front area"

    def sample_layout(self, key: jax.Array, setting: jax.Array) -> dict:
        k = jax.random.split(key, 10)
        table = _BLOCK_TABLE[setting]  # [2]
        same_table = table[0] == table[1]
        u_a = uniform(k[0], -0.3, 0.3)
        # On a shared table the two blocks keep >= 15 cm apart along the edge.
        gap = uniform(k[1], 0.15, 0.3) * jnp.where(jax.random.bernoulli(k[2]), 1.0, -1.0)
        u_b_shared = jnp.where(jnp.abs(u_a + gap) > 0.35, u_a - gap, u_a + gap)
        u_b = jnp.where(same_table, u_b_shared, uniform(k[3], -0.3, 0.3))
        depth = uniform(k[4], 0.08, 0.17, (2,))
        yaw = uniform(k[5], -jnp.pi, jnp.pi, (2,))
        z = scene.TABLE_HEIGHT + BLOCK_HALF
        qpos = {}
        for i, (block, u) in enumerate(zip(BLOCKS, (u_a, u_b))):
            xy = scene.table_point(table[i], u, depth[i], xp=jnp)
            qpos[f"{block}_free"] = scene.free_qpos(jnp.array([xy[0], xy[1], z]), yaw[i], xp=jnp)
        area_xy = scene.table_point(0, uniform(k[6], -0.2, 0.2), AREA_DEPTH, xp=jnp)
        area = jnp.array([area_xy[0], area_xy[1], scene.TABLE_HEIGHT + 0.001])
        base = jnp.concatenate(
            [
                uniform(k[7], -START_XY_JITTER, START_XY_JITTER, (2,)),
                uniform(k[8], -START_YAW_JITTER, START_YAW_JITTER, (1,)),
            ]
        )
        return {
            "base": base,
            "qpos": qpos,
            "mocap": {"target_area": area},
            "aux": {"block_rest_z": jnp.asarray(z)},
        }

    def conditions(self, view, memory, layout, xp=np) -> list:
        rest = layout["aux"]["block_rest_z"]
        area = view["body_pos"]["target_area"]
        lifted, placed = [], []
        for block in BLOCKS:
            p = view["body_pos"][block]
            lifted.append(p[2] > rest + LIFT_HEIGHT)
            inside = xp.logical_and(
                xp.abs(p[0] - area[0]) < AREA_HALF[0], xp.abs(p[1] - area[1]) < AREA_HALF[1]
            )
            resting = p[2] < rest + REST_TOL
            free = xp.logical_not(held_by(view, p, HOLD_RADIUS, xp))
            placed.append(xp.logical_and(xp.logical_and(inside, resting), free))
        n_placed = placed[0].astype(xp.int32) + placed[1].astype(xp.int32)
        second_lift = xp.logical_or(
            xp.logical_and(lifted[0], placed[1]), xp.logical_and(lifted[1], placed[0])
        )
        return [xp.logical_or(lifted[0], lifted[1]), n_placed >= 1, second_lift, n_placed >= 2]
