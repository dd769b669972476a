"""The cameras of a plain-MuJoCo state: poses of an ``MjData`` → one jitted ``sim.render`` pass.

Collect, teleoperation replay and the simulated robot adapter render single ``MjData`` frames
(the batched MJX rollouts render ``mjx.Data`` through ``sim.env.make_renderer`` directly). Only
the poses the ray caster reads leave the ``MjData``, as a small float32 pytree, so frames can be
recorded during a rollout and rendered later (collect) or rendered on the spot (replay, robot).

Shapes: h/w local-view size, P panorama rows.
"""

from __future__ import annotations

import typing

import jax
import mujoco
import numpy as np

from panovla_jax import embodiment
from sim.env import make_renderer


class FramePoses(typing.NamedTuple):
    """The poses the renderer reads from one frame's state (a pytree of arrays)."""

    geom_xpos: np.ndarray  # [ngeom, 3]
    geom_xmat: np.ndarray  # [ngeom, 9]
    cam_xpos: np.ndarray  # [ncam, 3]
    cam_xmat: np.ndarray  # [ncam, 9]
    site_xpos: np.ndarray  # [nsite, 3]
    site_xmat: np.ndarray  # [nsite, 9]


def frame_poses(data: mujoco.MjData) -> FramePoses:
    """Copy of the render-relevant poses of an ``MjData`` (float32)."""
    return FramePoses(*(np.array(getattr(data, f), np.float32) for f in FramePoses._fields))


class Cameras:
    """The local views and the ERP panorama of one MuJoCo model, rendered from single frames.

    ``geom_class`` is the scene's per-geom segmentation class (``TaskSim.geom_class``; None for
    a scene without one). The render is compiled once per model and sizes.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        geom_class,
        image_size: int,
        pano_height: int,
        local_cameras: typing.Sequence[str] = embodiment.LOCAL_CAMERAS,
        pano_source: str = "direct",
        keep_fisheye: bool = False,
    ):
        self.local_cameras = tuple(local_cameras)
        # "fisheye": the ERP stitched from the robot's dual-fisheye pair, as on the robot;
        # keep_fisheye also returns the raw pair (under sim.env.FISHEYE_CAMERA).
        self.renderer = make_renderer(
            model, geom_class, image_size, pano_height, local_cameras, pano_source=pano_source,
            keep_fisheye=keep_fisheye,
        )  # fmt: skip
        self._render = jax.jit(self.renderer.render)

    def render(self, poses: FramePoses) -> dict:
        """Every camera's outputs as numpy: {cam: {"rgb": uint8 [h, w, 3], ...}}; the panorama
        also carries "depth" [P, 2P] and "seg" [P, 2P]."""
        return jax.device_get(self._render(poses))

    def capture(self, data: mujoco.MjData) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The current state's camera inputs of a policy: ({cam: uint8 [h, w, 3]} of the local
        views, the panorama uint8 [P, 2P, 3])."""
        out = self.render(frame_poses(data))
        images = {c: np.asarray(out[c]["rgb"]) for c in self.local_cameras}
        return images, np.asarray(out[embodiment.PANO_CAMERA]["rgb"])
