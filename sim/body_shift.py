"""A task's target shown elsewhere: the scene with one free body moved, for a look only.

A views estimator trained on an expert's frames can learn where the robot stands at the table
in place of where the target lies, because the expert drives at the target
(experiments/RESULTS.md, "The views estimate reads the robot's pose, not the pen"). Two tools
break that tie by moving only the target between the physics and the cameras: ``collect
--shift-target`` records such frames for training, and ``experiments.shift_gain`` asks a
trained estimator how far its reading follows the moved target.

:meth:`FreeBodyShift.moved` translates the poses that cameras and ``TaskSim.privileged_state``
read (the body's and its subtree's body, inertial-frame, geom and site positions) by a world
offset and puts them back on exit. The physics state (``qpos``, ``qvel``, contacts) is never
touched, so an episode with looks is the episode without them bit for bit. Recomputing the
kinematics from a moved ``qpos`` would not do: after ``mj_step`` the poses in ``MjData`` are
those of the substep before the last integration, and a recomputation would draw the robot one
substep on while its cameras (set by ``mj_camlight``) stayed behind — a few-millimetre offset
that changes dozens of wrist-view pixels at 28², more than the target does.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import mujoco
import numpy as np

# Per task: the free body an estimator must locate, and the stage (its grasp) from which the
# body moves with the gripper, so that showing it elsewhere would show the gripper empty.
TARGETS = {"move_pen": ("pen", "grasp_pen")}
MAX_SHIFT = 0.2  # m: a pen moved this far still lies on its table


class FreeBodyShift:
    """Shows one free body (and what it carries) elsewhere for a look; physics untouched."""

    def __init__(self, model: mujoco.MjModel, body: str):
        try:
            root = int(model.body(body).id)
        except KeyError:
            raise ValueError(f"the scene has no body {body!r}") from None
        joint = int(model.body_jntadr[root])
        if joint < 0 or model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"body {body!r} has no free joint to move")
        self.body = body
        parents = model.body_parentid
        subtree = [b for b in range(model.nbody) if _descends(parents, b, root)]
        self._bodies = np.array(subtree, np.int64)
        self._geoms = np.flatnonzero(np.isin(model.geom_bodyid, subtree))
        self._sites = np.flatnonzero(np.isin(model.site_bodyid, subtree))

    @contextlib.contextmanager
    def moved(self, data: mujoco.MjData, offset_xy: np.ndarray) -> Iterator[None]:
        """Inside the block, the body's poses lie ``offset_xy`` [2] (world metres) from where
        they are; on exit they are put back exactly."""
        offset = np.zeros(3)
        offset[:2] = np.asarray(offset_xy, np.float64)
        fields = (
            (data.xpos, self._bodies),
            (data.xipos, self._bodies),
            (data.geom_xpos, self._geoms),
            (data.site_xpos, self._sites),
        )
        saved = [array[rows].copy() for array, rows in fields]
        for array, rows in fields:
            array[rows] += offset
        try:
            yield
        finally:
            for (array, rows), old in zip(fields, saved):
                array[rows] = old


def _descends(parents: np.ndarray, body: int, root: int) -> bool:
    """Whether ``body`` is ``root`` or lies below it in the body tree (the world is body 0)."""
    while body != root and body != 0:
        body = int(parents[body])
    return body == root


def base_to_world(yaw: float, offset_base_xy: np.ndarray) -> np.ndarray:
    """An offset [2] in the robot's base frame (x forward, y left) → world frame [2]."""
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = offset_base_xy
    return np.array([c * x - s * y, s * x + c * y])
