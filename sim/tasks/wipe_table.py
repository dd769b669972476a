"""Wipe Table: wipe the stains along a long table, then return the cloth (setting long_table).

A 2.4 m table runs along world x in front of the +y wall. A folded cloth lies near one end
(which end is random) and three stains lie along the table between it and the far end. The
robot starts next to the table facing a random direction, so the table, cloth and stains are
usually outside the front camera's view at first.

Stains are flat visual patches on mocap bodies. A stain is wiped when the cloth, held by a
closed gripper and touching the table, passes with its centre within 5 cm of the stain's centre;
the env keeps the wiped flags in its task memory and sinks wiped stains out of sight into the
table. Stains are numbered by their distance from the cloth's start.

Stages (six, as the paper's Wipe Table SCRs over 15 trials, multiples of 1/90, imply; each is
credited on its own, so the task memory records the cloth's trip away from its start):
  ``grasp_cloth``: the cloth is lifted at least 2 cm above its resting height;
  ``wipe_stain_1`` .. ``wipe_stain_3``: that stain is wiped;
  ``bring_back_cloth``: the cloth, held by a closed gripper, is back within 6 cm (in the plane)
  of where it started, after having been carried at least 20 cm away from there;
  ``release_cloth``: after that trip the cloth rests within 6 cm of where it started, released.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sim import scene
from sim.tasks.base import Task, held_by, uniform

TABLE = scene.Table("long", (0.0, 0.95), (1.2, 0.25), scene.TABLE_HEIGHT, "table_long")
TABLE_EDGE_Y = TABLE.center_xy[1] - TABLE.half_xy[1]  # near edge (m)
TABLE_YAW = np.pi / 2  # yaw of a robot facing the table
CLOTH_HALF = (0.06, 0.03, 0.015)  # folded cloth (m): long side, short side, half thickness
CLOTH_MASS = 0.05  # kg
NUM_STAINS = 3
STAIN_HALF = 0.035  # half side of a stain patch (m)
STAINS = tuple(f"stain_{i + 1}" for i in range(NUM_STAINS))
WIPE_RADIUS = 0.05  # m, cloth centre to stain centre
LIFT_HEIGHT = 0.02  # m above rest for "grasped"
ON_TABLE_TOL = 0.012  # m above rest that still counts as touching the table
RETURN_RADIUS = 0.06  # m
HOLD_RADIUS = 0.05  # m
HIDDEN_DEPTH = 0.01  # m below the table top where wiped stains go
AWAY_DISTANCE = 0.2  # m from its start (held) that counts as the cloth's trip away


class WipeTable(Task):
    name = "wipe_table"
    settings = ("long_table",)
    stages = (
        ("grasp_cloth",)
        + tuple(f"wipe_stain_{i + 1}" for i in range(NUM_STAINS))
        + ("bring_back_cloth", "release_cloth")
    )
    max_steps = 1500
    tracked_bodies = ("cloth",) + STAINS

    def build(self, spec: mujoco.MjSpec) -> None:
        scene.add_room(spec, 2.0, 2.0)
        scene.add_table(spec, TABLE)
        scene.add_free_box(spec, "cloth", "cloth", CLOTH_HALF, CLOTH_MASS, "cloth")
        for stain in STAINS:
            scene.add_visual_patch(spec, stain, "stain", (STAIN_HALF, STAIN_HALF), "stain")
        scene.restrict_contacts(spec, graspable=("cloth",))

    def instruction(self, setting: str) -> str:
        self.setting_index(setting)
        return "wipe the stains off the table with the cloth, then put the cloth back"

    def sample_layout(self, key: jax.Array, setting: jax.Array) -> dict:
        del setting  # one setting
        k = jax.random.split(key, 9)
        side = jnp.where(jax.random.bernoulli(k[0]), 1.0, -1.0)
        top = TABLE.height
        cloth_x = side * uniform(k[1], 0.8, 0.95)
        cloth_y = TABLE_EDGE_Y + uniform(k[2], 0.1, 0.16)
        cloth_z = top + CLOTH_HALF[2]
        # The cloth's short side (its local y) runs along the table, within +-0.3 rad.
        cloth = scene.free_qpos(
            jnp.array([cloth_x, cloth_y, cloth_z]), TABLE_YAW + uniform(k[3], -0.3, 0.3), xp=jnp
        )
        along = 0.3 + 0.45 * jnp.arange(NUM_STAINS) + uniform(k[4], 0.0, 0.15, (NUM_STAINS,))
        stain_x = cloth_x - side * along
        stain_y = TABLE_EDGE_Y + uniform(k[5], 0.1, 0.18, (NUM_STAINS,))
        mocap = {s: jnp.array([stain_x[i], stain_y[i], top + 0.001]) for i, s in enumerate(STAINS)}
        base = jnp.stack(
            [uniform(k[6], -0.3, 0.3), uniform(k[7], -0.15, 0.05), uniform(k[8], -jnp.pi, jnp.pi)]
        )
        return {
            "base": base,
            "qpos": {"cloth_free": cloth},
            "mocap": mocap,
            "aux": {"cloth_start": jnp.array([cloth_x, cloth_y, cloth_z])},
        }

    def init_memory(self, layout, xp=np) -> dict:
        return {"wiped": xp.zeros(NUM_STAINS, dtype=bool), "away": xp.asarray(False)}

    def update_memory(self, memory, view, layout, xp=np) -> dict:
        cloth = view["body_pos"]["cloth"]
        start = layout["aux"]["cloth_start"]
        held = held_by(view, cloth, HOLD_RADIUS, xp)
        wiping = xp.logical_and(held, cloth[2] < start[2] + ON_TABLE_TOL)
        over = xp.stack(
            [xp.linalg.norm(cloth[:2] - layout["mocap"][s][:2]) < WIPE_RADIUS for s in STAINS]
        )
        away = xp.logical_and(held, xp.linalg.norm(cloth[:2] - start[:2]) > AWAY_DISTANCE)
        return {
            "wiped": xp.logical_or(memory["wiped"], xp.logical_and(over, wiping)),
            "away": xp.logical_or(memory["away"], away),
        }

    def mocap_pos(self, memory, layout, xp=np) -> dict:
        out = {}
        for i, s in enumerate(STAINS):
            p = layout["mocap"][s]
            z = xp.where(memory["wiped"][i], TABLE.height - HIDDEN_DEPTH, p[2])
            out[s] = xp.stack([p[0], p[1], z])
        return out

    def conditions(self, view, memory, layout, xp=np) -> list:
        cloth = view["body_pos"]["cloth"]
        start = layout["aux"]["cloth_start"]
        lifted = cloth[2] > start[2] + LIFT_HEIGHT
        home = xp.linalg.norm(cloth[:2] - start[:2]) < RETURN_RADIUS
        resting = cloth[2] < start[2] + ON_TABLE_TOL
        held = held_by(view, cloth, HOLD_RADIUS, xp)
        back = xp.logical_and(xp.logical_and(memory["away"], home), held)
        released = xp.logical_and(xp.logical_and(home, resting), xp.logical_not(held))
        released = xp.logical_and(memory["away"], released)
        wiped = [memory["wiped"][i] for i in range(NUM_STAINS)]
        return [lifted] + wiped + [back, released]
