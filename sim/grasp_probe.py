"""Where a grasp succeeds or fails: one gripper's approach to one tracked body, step by step.

A :class:`GraspProbe` is a ``TwinClosedLoop.run_from`` ``on_step`` hook. After every control
step of env i it records the tool-centre point's distance to the body and, the first time the
gripper closes, where the body lay in the robot's base frame and how far the TCP was from it.
The expert's recorded actions replayed from the same reset keys give the reference for each
trial. The closed-loop failures of the privileged Move Pen policies were found this way
(experiments/RESULTS.md): a base that stopped centimetres off the expert's pose, not an arm
that missed.

Units: metres. Shapes: n envs.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from panovla_jax import embodiment


@dataclasses.dataclass
class TrialProbe:
    """One trial's measurements (NaN / -1 where the gripper never closed)."""

    min_dist: float = np.inf  # closest 3-D TCP-body distance over the trial
    min_dist_xy: float = np.nan  # the horizontal part of it, at that step
    min_dist_step: int = -1  # control step of the closest approach
    close_step: int = -1  # first control step with the gripper closed
    close_dist: float = np.nan  # 3-D TCP-body distance then
    close_dz: float = np.nan  # TCP height above the body's origin then
    close_body_in_base: tuple[float, float] = (np.nan, np.nan)  # body (x fwd, y left) then

    def to_dict(self) -> dict:
        return {
            f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
            for f in dataclasses.fields(self)
        }


class GraspProbe:
    """``on_step`` hook measuring ``arm``'s approach to ``body`` in each of n envs."""

    def __init__(self, num_envs: int, body: str, arm: str = "right"):
        if arm not in embodiment.ARMS:
            raise ValueError(f"arm must be one of {embodiment.ARMS}, got {arm!r}")
        self.body, self.arm = body, arm
        self.trials = [TrialProbe() for _ in range(num_envs)]

    def __call__(self, i: int, env) -> None:
        view = env.view()
        if self.body not in view["body_pos"]:
            raise ValueError(
                f"body {self.body!r} is not tracked by task {env.task.name!r}; "
                f"tracked: {sorted(view['body_pos'])}"
            )
        body = np.asarray(view["body_pos"][self.body], np.float64)
        tcp = np.asarray(view["tcp"][self.arm], np.float64)
        d = tcp - body
        dist = float(np.linalg.norm(d))
        p = self.trials[i]
        if dist < p.min_dist:
            p.min_dist, p.min_dist_xy = dist, float(np.linalg.norm(d[:2]))
            p.min_dist_step = env.t
        if p.close_step < 0 and float(view["grip"][self.arm]) > 0.5:
            base = np.asarray(view["base"], np.float64)
            c, s = np.cos(base[2]), np.sin(base[2])
            rel = body[:2] - base[:2]
            p.close_step, p.close_dist, p.close_dz = env.t, dist, float(d[2])
            p.close_body_in_base = (float(c * rel[0] + s * rel[1]), float(-s * rel[0] + c * rel[1]))
