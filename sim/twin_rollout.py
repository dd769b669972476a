"""Closed-loop rollouts in the plain-MuJoCo twin: the CPU path of closed-loop evaluation.

Batched MJX compiles for minutes per batch shape on a CPU; plain MuJoCo steps one env in well
under a millisecond per physics substep and needs no compile. :class:`TwinClosedLoop` steps n
:class:`~sim.env.MujocoEnv` twins in lockstep, renders the cameras of all n with one jitted,
vmapped call of the same ray caster the MJX path uses, and queries the policy once per chunk
for the whole batch, so the policy sees exactly what :class:`sim.rollout.ClosedLoop` would show
it. Env ``i`` of a batch starts from ``env_keys(rng, n)[i]``, as env ``i`` of the MJX batch does.

Shapes: n envs, k stages, H chunk length.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np

from panovla_jax import embodiment
from panovla_jax.chunk_ensemble import TemporalEnsemble
from sim.cameras import FramePoses, frame_poses
from sim.env import MujocoEnv, env_keys, make_renderer
from sim.rollout import PolicyFn, RolloutResult, policy_observation, video_frame


def _stacked_poses(datas) -> FramePoses:
    """The render poses of n MjData stacked on a leading axis: [n, ...] per field."""
    frames = [frame_poses(d) for d in datas]
    return FramePoses(*(np.stack(f) for f in zip(*frames)))


class TwinClosedLoop:
    """n plain-MuJoCo envs of one task stepped together, with batched cameras."""

    def __init__(
        self,
        task: str,
        *,
        num_envs: int,
        setting: str | None = None,
        max_steps: int | None = None,
        image_size: int,
        pano_height: int,
        privileged: bool = False,
        pano_source: str = "direct",
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.envs = [MujocoEnv(task, setting=setting, max_steps=max_steps) for _ in range(num_envs)]
        env = self.envs[0]
        self.task = env.task
        self.num_envs = num_envs
        self.max_steps = env.sim.max_steps
        self.privileged = privileged  # add "privileged" [n, p] (TaskSim.privileged_state)
        renderer = make_renderer(
            env.model, env.sim.geom_class, image_size, pano_height, embodiment.LOCAL_CAMERAS,
            pano_source=pano_source,
        )  # fmt: skip
        self._render = jax.jit(jax.vmap(renderer.render))

    def observe(self) -> dict:
        """The policy's observation of every env (the layout of ``sim.rollout.PolicyFn``)."""
        images = jax.device_get(self._render(_stacked_poses([e.data for e in self.envs])))
        obs = policy_observation(
            images,
            np.stack([e.obs()["state"] for e in self.envs]),
            [e.instruction for e in self.envs],
        )
        if self.privileged:
            obs["privileged"] = np.stack([e.privileged_state() for e in self.envs])
        return obs

    def run(
        self,
        policy_fn: PolicyFn,
        rng: jax.Array,
        *,
        steps_per_chunk: int = 8,
        max_steps: int | None = None,
        video_envs: int = 0,
        ensemble: float | None = None,
        on_step: Callable[[int, MujocoEnv], None] | None = None,
    ) -> RolloutResult:
        """One episode per env from ``rng`` (env i from ``env_keys(rng, n)[i]``)."""
        return self.run_from(
            policy_fn, env_keys(rng, self.num_envs), steps_per_chunk=steps_per_chunk,
            max_steps=max_steps, video_envs=video_envs, ensemble=ensemble, on_step=on_step,
        )  # fmt: skip

    def run_from(
        self,
        policy_fn: PolicyFn,
        keys,
        settings: list[str] | None = None,
        *,
        steps_per_chunk: int = 8,
        max_steps: int | None = None,
        video_envs: int = 0,
        ensemble: float | None = None,
        on_step: Callable[[int, MujocoEnv], None] | None = None,
    ) -> RolloutResult:
        """One episode per env from explicit reset keys [n] (and spatial settings, default the
        envs' own); done envs keep their latched stages and stop stepping. ``on_step(i, env)``
        is called after every control step of env i (measurements, e.g. ``sim.grasp_probe``).

        The policy is queried every ``steps_per_chunk`` steps. ``ensemble`` None executes each
        chunk's first actions in order; a decay rate executes every step's temporal ensemble
        of the live chunks (:class:`~panovla_jax.chunk_ensemble.TemporalEnsemble`)."""
        if len(keys) != self.num_envs:
            raise ValueError(f"{len(keys)} reset keys for {self.num_envs} envs")
        max_steps = self.max_steps if max_steps is None else min(max_steps, self.max_steps)
        for i, env in enumerate(self.envs):
            env.reset(keys[i], None if settings is None else settings[i])
        frames: list[np.ndarray] = []
        policy_s = sim_s = render_s = 0.0
        ens = None if ensemble is None else TemporalEnsemble(ensemble)
        t = 0
        while t < max_steps and not all(e.done for e in self.envs):
            t0 = time.perf_counter()
            obs = self.observe()
            render_s += time.perf_counter() - t0
            if video_envs:
                frames.append(video_frame(obs, video_envs))
            t0 = time.perf_counter()
            chunk = np.asarray(policy_fn(obs), np.float32)  # [n, H, 17]
            policy_s += time.perf_counter() - t0
            if chunk.shape[0] != self.num_envs or chunk.shape[2] != embodiment.ACTION_DIM:
                raise ValueError(
                    f"policy returned {chunk.shape}, expected [{self.num_envs}, H, 17]"
                )
            t0 = time.perf_counter()
            steps = min(steps_per_chunk, chunk.shape[1], max_steps - t)
            if ens is not None:
                ens.add(t, chunk)
                actions = np.stack([ens.action(t + j) for j in range(steps)], 1)  # [n, s, 17]
            else:
                actions = chunk[:, :steps]
            for i, env in enumerate(self.envs):
                for j in range(steps):
                    if env.done:
                        break
                    env.step(actions[i, j])
                    if on_step is not None:
                        on_step(i, env)
            t += steps
            sim_s += time.perf_counter() - t0
        stage_steps = np.stack([e.stage_frames for e in self.envs])
        return RolloutResult(
            stages=np.stack([e.stages for e in self.envs]),
            stage_steps=stage_steps,
            success=np.array([e.success for e in self.envs]),
            settings=[e.setting for e in self.envs],
            steps=t,
            policy_s=policy_s,
            sim_s=sim_s,
            render_s=render_s,
            frames=frames,
        )
