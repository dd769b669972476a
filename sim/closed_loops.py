"""Closed-loop env batches for evaluation and diagnostics, and the adapter from a policy's
raw-observation interface to a rollout's ``policy_fn``.

Shapes: n envs, H chunk length.
"""

from __future__ import annotations

import functools

import numpy as np

from sim.env import Env
from sim.rollout import ClosedLoop, PolicyFn
from sim.twin_rollout import TwinClosedLoop


@functools.lru_cache(maxsize=16)
def closed_loop(task: str, num_envs: int, setting: str | None, max_steps: int | None,
                image_size: int, pano_height: int, backend: str = "mjx",
                privileged: bool = False,
                pano_source: str = "direct") -> ClosedLoop | TwinClosedLoop:  # fmt: skip
    """One env batch per task, setting, size and backend: a sweep builds (and for MJX compiles)
    the simulator once for all the checkpoints it evaluates, not once per checkpoint."""
    if backend == "twin":
        return TwinClosedLoop(
            task, num_envs=num_envs, setting=setting, max_steps=max_steps,
            image_size=image_size, pano_height=pano_height, privileged=privileged,
            pano_source=pano_source,
        )  # fmt: skip
    if privileged:
        raise ValueError("a privileged-state policy is evaluated with --backend twin")
    env = Env(task, num_envs=num_envs, setting=setting, max_steps=max_steps)
    return ClosedLoop(env, image_size=image_size, pano_height=pano_height, pano_source=pano_source)


def policy_fn_for(policy) -> PolicyFn:
    """The rollout's policy_fn [n, H, 17] over a policy's batched raw-observation interface
    (``infer_batch``, as ``panovla_jax.policy.Policy`` has)."""

    def fn(obs: dict) -> np.ndarray:
        n = obs["state"].shape[0]
        raws = [
            {
                "images": {c: v[i] for c, v in obs["images"].items()},
                "pano": obs["pano"][i],
                "state": obs["state"][i],
                "prompt": obs["prompt"][i],
                **({"privileged": obs["privileged"][i]} if "privileged" in obs else {}),
            }
            for i in range(n)
        ]
        return policy.infer_batch(raws)["actions"]

    return fn
