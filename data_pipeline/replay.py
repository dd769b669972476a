"""Recorded expert actions as a chunking policy: the check of the evaluation path.

A trained policy reaches the simulator through a chain of conventions: chunks relative to the
state at the query, quantile normalisation, zero padding to the model's width, the output
transform back to absolute targets, `steps_per_chunk` actions executed per query, action
clipping and gripper rounding in the env. :class:`ReplayPolicy` sends an episode's own recorded
actions through exactly that chain (:class:`~data_pipeline.transforms.InputTransform`'s action
half and :class:`~data_pipeline.transforms.OutputTransform`), so an evaluator that resets each
env from the episode's recorded reset key must reproduce the expert's success. A gap names a
broken convention, not a weak model.

Shapes: n envs (one episode each), H chunk length, d = 17.
"""

from __future__ import annotations

import numpy as np

from data_pipeline.schema import Episode
from data_pipeline.transforms import (
    NormStats,
    OutputTransform,
    chunk_actions,
    pad_last,
    quantile_normalize,
)
from panovla_jax import embodiment

# Episodes written by the simulator carry the reset key of their env (per frame, identical):
# jax.random.key_data of the key, uint32 [2].
RESET_KEY_EXTRA = "sim_reset_key"
# Episodes collected with action noise (DART) record the expert's command as the action and
# what the env executed in this extra [t, 17]; replaying reproduces the episode only from it.
EXECUTED_ACTION_EXTRA = "executed_action"


def reset_key_data(episode: Episode, where: str = "episode") -> np.ndarray:
    """The recorded simulator reset key data (uint32 [2]) of a simulated episode."""
    return _key_of(episode.extras, where, per_frame=True)


def first_frame_reset_key(dataset, i: int, where: str = "episode") -> np.ndarray:
    """:func:`reset_key_data` of episode ``i`` of a :class:`~data_pipeline.Dataset`, read from
    its first frame alone, images not decoded (picking layouts needs no whole episode)."""
    start = dataset.episodes[i]["start"]
    return _key_of(dataset.frame(start, decode_images=False)["extras"], where, per_frame=False)


def episodes_by_setting(
    dataset, task: str, settings, per_setting: int, noun: str = "episodes"
) -> dict[str, list[int]]:
    """The first ``per_setting`` episode indices of ``task`` in each spatial setting of a
    :class:`~data_pipeline.Dataset`: {setting: [i]}. Raises ValueError naming the settings
    with fewer (``noun``: what the caller calls them in that message)."""
    picked: dict[str, list[int]] = {s: [] for s in settings}
    for i, e in enumerate(dataset.episodes):
        s = e.get("spatial_setting")
        if e["task"] == task and s in picked and len(picked[s]) < per_setting:
            picked[s].append(i)
    short = {s: len(v) for s, v in picked.items() if len(v) < per_setting}
    if short:
        raise ValueError(
            f"{dataset.root}: {per_setting} {task} {noun} wanted per setting, found "
            + ", ".join(f"{s}: {n}" for s, n in short.items())
        )
    return picked


def executed_actions(episode: Episode) -> np.ndarray:
    """The absolute actions [T, 17] float32 the simulator executed in a recorded episode: the
    :data:`EXECUTED_ACTION_EXTRA` where the episode has them (DART noise, detours), else its
    action labels."""
    return np.asarray(episode.extras.get(EXECUTED_ACTION_EXTRA, episode.action), np.float32)


def _key_of(extras: dict, where: str, per_frame: bool) -> np.ndarray:
    keys = extras.get(RESET_KEY_EXTRA)
    if keys is None:
        raise ValueError(
            f"{where}: no {RESET_KEY_EXTRA!r} extra; only episodes collected by "
            "experiments.collect in this version can be replayed"
        )
    return np.asarray(keys[0] if per_frame else keys, np.uint32)


class ReplayPolicy:
    """n recorded episodes, replayed open loop through the model-side action transforms.

    Each call returns, for env i, the recorded actions t .. t+H-1 of episode i (the executed
    ones, :data:`EXECUTED_ACTION_EXTRA`, where the episode has them; the last one repeated
    past the end), where t counts the control steps executed so far
    (``steps_per_chunk`` per call, as the rollout executes them). The chunk is made relative
    to the state the env reports now, normalised with the policy's norm stats, padded to
    ``model_action_dim`` and turned back by :class:`OutputTransform`, as a model's output is.
    """

    def __init__(
        self,
        episodes: list[Episode],
        norm_stats: dict[str, NormStats],
        *,
        horizon: int,
        steps_per_chunk: int,
        model_action_dim: int = 32,
    ):
        if not episodes:
            raise ValueError("ReplayPolicy needs at least one episode")
        if not 1 <= steps_per_chunk <= horizon:
            raise ValueError(f"steps_per_chunk must be in [1, {horizon}], got {steps_per_chunk}")
        self.actions = [executed_actions(e) for e in episodes]
        self.norm_stats = norm_stats
        self.horizon = horizon
        self.steps_per_chunk = steps_per_chunk
        self.model_action_dim = model_action_dim
        self.output = OutputTransform(norm_stats)
        self.t = 0

    def __call__(self, obs: dict) -> np.ndarray:
        """obs {"state": [n, 17], ...} → absolute actions [n, H, 17]."""
        states = np.asarray(obs["state"], np.float32)
        if states.shape[0] != len(self.actions):
            raise ValueError(f"{states.shape[0]} envs for {len(self.actions)} episodes")
        model_out = []
        for state, actions in zip(states, self.actions):
            chunk, _ = chunk_actions(actions, min(self.t, len(actions) - 1), self.horizon)
            rel = embodiment.to_relative(chunk, state)
            norm = quantile_normalize(rel, self.norm_stats["actions"])
            model_out.append(pad_last(norm, self.model_action_dim))
        self.t += self.steps_per_chunk
        return self.output(np.stack(model_out), states)
