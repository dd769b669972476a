"""Open Curtain: open the curtains on both sides of a window (spatial settings left / right).

A window in the room's +x wall is covered by two curtain panels on slide joints along the wall:
the LEFT panel (as seen facing the window) opens toward +y, the RIGHT panel toward -y. Each
panel has a vertical handle bar at its inner edge. The curtains must be opened left first, then
right (the issue's "left then right").

Spatial setting = on which side of the robot the window is at the start: ``left`` — the robot
starts facing about -y, so the window is on its left; ``right`` — it starts facing about +y, the
window on its right. Either way the window is outside the front camera's view and the robot
must turn toward it; the stage order (left panel, then right panel) is the same in both.

Stages:
  ``reach_left``: a gripper's TCP comes within 4 cm of the left handle;
  ``open_left``: the left panel is slid open by at least 0.3 m;
  ``reach_right``: a gripper's TCP comes within 4 cm of the right handle;
  ``open_right``: the right panel is slid open by at least 0.3 m.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sim import scene
from sim.tasks.base import Task, near_tcp, uniform

WALL_X = 1.3  # the window wall's inner face (m)
PANEL_HALF = (0.01, 0.25, 0.4)  # half extents: thickness, width, height (m)
PANEL_GAP = 0.05  # clearance between a panel and the wall (m)
PANEL_Z = 0.75  # panel centre height (m)
PANEL_TRAVEL = 0.45  # how far a panel slides open (m)
HANDLE_INSET = 0.05  # handle bar distance from the window centre line when closed (m)
OPEN_DISTANCE = 0.3  # m slid open for "open"
REACH_RADIUS = 0.04  # m
PANELS = ("curtain_left", "curtain_right")
HANDLES = tuple(f"{p}_handle" for p in PANELS)
JOINTS = tuple(f"{p}_slide" for p in PANELS)
# Start yaw (about which the robot's start yaw is drawn) per setting: window on the left/right.
_START_YAW = jnp.array([-np.pi / 2, np.pi / 2])


def panel_x() -> float:
    """World x of the panels' centre plane."""
    return WALL_X - PANEL_GAP - PANEL_HALF[0]


class OpenCurtain(Task):
    name = "open_curtain"
    settings = ("left", "right")
    stages = ("reach_left", "open_left", "reach_right", "open_right")
    max_steps = 900
    tracked_bodies = HANDLES
    tracked_joints = JOINTS

    def build(self, spec: mujoco.MjSpec) -> None:
        scene.add_room(spec, WALL_X, 2.0)
        x = panel_x()
        w = PANEL_HALF[1]
        scene.add_static_patch(
            spec, "pane", "window", (WALL_X - 0.002, 0.0, PANEL_Z + 0.05), (0.002, 0.5, 0.4),
            "window",
        )  # fmt: skip
        scene.add_static_patch(
            spec, "rail", "curtain", (x, 0.0, PANEL_Z + PANEL_HALF[2] + 0.03), (0.01, 1.0, 0.01),
            "rail",
        )  # fmt: skip
        # Left panel covers y in [0, 2w] when closed and opens toward +y; the right mirrors it.
        scene.add_curtain_panel(
            spec, PANELS[0], (x, w, PANEL_Z), PANEL_HALF, (0.0, PANEL_TRAVEL), -w + HANDLE_INSET
        )
        scene.add_curtain_panel(
            spec, PANELS[1], (x, -w, PANEL_Z), PANEL_HALF, (-PANEL_TRAVEL, 0.0), w - HANDLE_INSET
        )
        scene.restrict_contacts(spec, handles=HANDLES, inert=PANELS)

    def instruction(self, setting: str) -> str:
        self.setting_index(setting)
        return "open the curtains, first the left one, then the right one"

    def sample_layout(self, key: jax.Array, setting: jax.Array) -> dict:
        k = jax.random.split(key, 5)
        base = jnp.stack(
            [
                uniform(k[0], -0.15, 0.15),
                uniform(k[1], -0.3, 0.3),
                _START_YAW[setting] + uniform(k[2], -0.4, 0.4),
            ]
        )
        return {
            "base": base,
            "qpos": {
                JOINTS[0]: uniform(k[3], 0.0, 0.04, (1,)),
                JOINTS[1]: -uniform(k[4], 0.0, 0.04, (1,)),
            },
            "mocap": {},
            "aux": {},
        }

    def conditions(self, view, memory, layout, xp=np) -> list:
        return [
            near_tcp(view, view["body_pos"][HANDLES[0]], REACH_RADIUS, xp),
            view["joint"][JOINTS[0]] >= OPEN_DISTANCE,
            near_tcp(view, view["body_pos"][HANDLES[1]], REACH_RADIUS, xp),
            view["joint"][JOINTS[1]] <= -OPEN_DISTANCE,
        ]
