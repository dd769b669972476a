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


def raw_observations(obs: dict, privileged: bool = True) -> list[dict]:
    """An env batch's observation (``sim.rollout.PolicyFn``'s layout) → the n raw observations
    a policy's ``infer_batch`` takes (the server's keys), with "privileged" where the batch
    has it and ``privileged`` asks for it."""
    has = privileged and "privileged" in obs
    return [
        {
            "images": {c: v[i] for c, v in obs["images"].items()},
            "pano": obs["pano"][i],
            "state": obs["state"][i],
            "prompt": obs["prompt"][i],
            **({"privileged": obs["privileged"][i]} if has else {}),
        }
        for i in range(obs["state"].shape[0])
    ]


def policy_fn_for(policy) -> PolicyFn:
    """The rollout's policy_fn [n, H, 17] over a policy's batched raw-observation interface
    (``infer_batch``, as ``panovla_jax.policy.Policy`` has)."""

    def fn(obs: dict) -> np.ndarray:
        return policy.infer_batch(raw_observations(obs))["actions"]

    return fn


class PositionSource:
    """The positions a privileged-state policy reads (obs["privileged"], [n, 3k] metres in the
    base frame), replaced: by another run's estimate from the same observation's views
    (``estimator``: a policy with ``auxiliary_positions``, e.g. one with
    ``model.pano_aux_source=views``), and/or with Gaussian noise of ``noise_m`` metres on each
    body's x and y, drawn per query. It asks how precise a position a policy that knows how to
    use one needs, and whether an estimate from the views gives it (experiments/RESULTS.md,
    2026-12-24). ``errors_m`` keeps each query's planar error of the first body [n]."""

    def __init__(self, estimator=None, noise_m: float = 0.0, seed: int = 0):
        if not (np.isfinite(noise_m) and noise_m >= 0):
            raise ValueError(f"position noise must be finite and >= 0 metres, got {noise_m}")
        self.estimator = estimator
        self.noise_m = float(noise_m)
        self._rng = np.random.default_rng(seed)
        self.errors_m: list[np.ndarray] = []

    def wrap(self, policy_fn: PolicyFn) -> PolicyFn:
        """policy_fn reading the replaced positions instead of the true ones."""

        def fn(obs: dict) -> np.ndarray:
            if "privileged" not in obs:
                raise ValueError("a PositionSource needs an env batch made with privileged=True")
            true = np.asarray(obs["privileged"], np.float32)
            given = true.copy()
            if self.estimator is not None:
                raws = raw_observations(obs, privileged=False)  # what the views give, only
                estimate = np.asarray(self.estimator.auxiliary_positions(raws), np.float32)
                if estimate.shape != true.shape:
                    raise ValueError(
                        f"the estimator gives {estimate.shape[1:]} positions, the env "
                        f"{true.shape[1:]}"
                    )
                given = estimate
            if self.noise_m:
                noise = self._rng.normal(0.0, self.noise_m, true.shape).astype(np.float32)
                noise[:, 2::3] = 0.0  # the heights are the tables': known, not estimated
                given = given + noise
            self.errors_m.append(np.linalg.norm(given[:, :2] - true[:, :2], axis=1))
            return policy_fn({**obs, "privileged": given})

        return fn

    def summary(self) -> dict:
        """{"estimator", "noise_m", "queries", "error_cm_median", "error_cm_p90"}."""
        err = np.concatenate(self.errors_m) * 100 if self.errors_m else np.zeros(0)
        name = None if self.estimator is None else self.estimator.metadata.get("checkpoint")
        return {
            "estimator": name,
            "noise_m": self.noise_m,
            "queries": int(err.size),
            "error_cm_median": float(np.median(err)) if err.size else None,
            "error_cm_p90": float(np.percentile(err, 90)) if err.size else None,
        }
