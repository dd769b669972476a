"""Closed-loop rollouts of a chunking policy in the batched MJX env.

The policy sees the cameras and the state of every env, predicts an action chunk, and the env
executes the first `steps_per_chunk` actions of it at 25 Hz before the policy is asked again
(as openpi's action-chunk broker does on a robot). Cameras are rendered only when the policy is
queried: physics runs every substep, rendering is the expensive part.

Shapes: n envs, k stages, H chunk length, h/w local-view size, P panorama rows.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from panovla_jax import embodiment
from sim.env import Env, make_renderer

# policy_fn(observation) -> absolute actions [n, H, 17], where observation is
# {"images": {cam: uint8 [n, h, w, 3]}, "pano": uint8 [n, P, 2P, 3], "state": float32 [n, 17],
#  "prompt": list[str] of n}: the keys of panovla_jax.policy's raw observation, batched.
PolicyFn = Callable[[dict], np.ndarray]


@dataclasses.dataclass
class RolloutResult:
    stages: np.ndarray  # [n, k] bool: stage complete at the end of the episode
    stage_steps: np.ndarray  # [n, k] int: first control step with the stage complete, -1 never
    success: np.ndarray  # [n] bool
    settings: list[str]  # [n] spatial setting of each env
    steps: int  # control steps executed
    policy_s: float  # wall time inside policy_fn
    sim_s: float  # wall time stepping physics
    render_s: float  # wall time rendering cameras
    frames: list[np.ndarray]  # video frames (uint8 [rows, cols, 3]) of the first envs


class ClosedLoop:
    """Jitted reset / step / render of one env batch; reuse it across checkpoints."""

    def __init__(self, env: Env, *, image_size: int, pano_height: int, pano_source: str = "direct"):
        self.env = env
        self.renderer = make_renderer(
            env.mj_model, env.sim.geom_class, image_size, pano_height, embodiment.LOCAL_CAMERAS,
            pano_source=pano_source,
        )  # fmt: skip
        self._reset = jax.jit(env.reset)
        self._step = jax.jit(env.step)
        self._render = jax.jit(jax.vmap(self.renderer.render))

    @property
    def num_envs(self) -> int:
        return self.env.num_envs

    def observe(self, state) -> dict:
        images = jax.device_get(self._render(state.data))
        return policy_observation(images, state.obs["state"], self.env.instructions(state))

    def run(
        self,
        policy_fn: PolicyFn,
        rng: jax.Array,
        *,
        steps_per_chunk: int = 8,
        max_steps: int | None = None,
        video_envs: int = 0,
    ) -> RolloutResult:
        env = self.env
        max_steps = env.sim.max_steps if max_steps is None else max_steps
        state = self._reset(rng)
        n, k = env.num_envs, env.num_stages
        stage_steps = np.full((n, k), -1, np.int64)
        frames: list[np.ndarray] = []
        policy_s = sim_s = render_s = 0.0
        t = 0
        while t < max_steps and not bool(np.all(np.asarray(state.done))):
            t0 = time.perf_counter()
            obs = self.observe(state)
            render_s += time.perf_counter() - t0
            if video_envs:
                frames.append(video_frame(obs, video_envs))
            t0 = time.perf_counter()
            chunk = np.asarray(policy_fn(obs), np.float32)  # [n, H, 17]
            policy_s += time.perf_counter() - t0
            if chunk.shape[0] != n or chunk.shape[2] != embodiment.ACTION_DIM:
                raise ValueError(f"policy returned {chunk.shape}, expected [{n}, H, 17]")
            t0 = time.perf_counter()
            for j in range(min(steps_per_chunk, chunk.shape[1], max_steps - t)):
                state = self._step(state, jnp.asarray(chunk[:, j]))
                t += 1
                stages = np.asarray(state.stages)
                newly = stages & (stage_steps < 0)
                stage_steps[newly] = t
            jax.block_until_ready(state.t)
            sim_s += time.perf_counter() - t0
        return RolloutResult(
            stages=np.asarray(state.stages),
            stage_steps=stage_steps,
            success=np.asarray(state.success),
            settings=[env.task.settings[int(s)] for s in np.asarray(state.setting)],
            steps=t,
            policy_s=policy_s,
            sim_s=sim_s,
            render_s=render_s,
            frames=frames,
        )


def policy_observation(images: dict, states, prompts: list[str]) -> dict:
    """The :data:`PolicyFn` observation of n envs from their rendered cameras ({camera:
    {"rgb": uint8 [n, ...]}}), states [n, 17] and prompts."""
    return {
        "images": {c: images[c]["rgb"] for c in embodiment.LOCAL_CAMERAS},
        "pano": images[embodiment.PANO_CAMERA]["rgb"],
        "state": np.asarray(states, np.float32),
        "prompt": list(prompts),
    }


def video_frame(obs: dict, envs: int) -> np.ndarray:
    """One row per env: the ERP panorama beside the three local views (scaled to its height)."""
    import cv2

    rows = []
    for i in range(min(envs, obs["pano"].shape[0])):
        pano = obs["pano"][i]
        h = pano.shape[0]
        views = [cv2.resize(obs["images"][c][i], (h, h)) for c in embodiment.LOCAL_CAMERAS]
        rows.append(np.concatenate([pano, *views], axis=1))
    frame = np.concatenate(rows, axis=0)
    # Video codecs want even sides.
    return frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2]
