"""A fixed synthetic dataset for the debug config and tests: learnable, deterministic, resumable.

Each example belongs to one of a few classes; its images and panorama are constant-colour
fields and its prompt tokens name the class, and its action chunk is that class's smooth
trajectory. A tiny model can learn the map, so the loss visibly falls within a few hundred
steps on a CPU, and batch k is a pure function of (seed, k), so a resumed run sees the same
batches as an uninterrupted one.
"""

from __future__ import annotations

import numpy as np

from panovla_jax import embodiment
from panovla_jax.models.panovla import ModelConfig


class SyntheticSource:
    """Iterator of batches in the loader's layout; state is the number of batches drawn."""

    def __init__(self, model: ModelConfig, batch_size: int, size: int = 32, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.batch_size = batch_size
        self.position = 0
        self.seed = seed
        n_classes = 4
        self.labels = np.arange(size) % n_classes
        colours = rng.uniform(-1, 1, size=(n_classes, 3)).astype(np.float32)
        # Per class a smooth trajectory over the horizon in the real action dims.
        t = np.linspace(0, 1, model.action_horizon, dtype=np.float32)[:, None]
        freq = rng.uniform(0.5, 2.0, size=(n_classes, 1, model.real_action_dim))
        phase = rng.uniform(0, np.pi, size=(n_classes, 1, model.real_action_dim))
        traj = 0.8 * np.sin(2 * np.pi * freq * t[None] + phase).astype(np.float32)
        actions = np.zeros((n_classes, model.action_horizon, model.action_dim), np.float32)
        actions[:, :, : model.real_action_dim] = traj
        self.model = model
        self.colours = colours
        self.class_actions = actions

    def _example_batch(self, idx: np.ndarray) -> dict:
        cfg = self.model
        labels = self.labels[idx]
        b = len(idx)
        colour = self.colours[labels]  # [b, 3]
        img = np.broadcast_to(colour[:, None, None, :], (b, *cfg.image_size, 3)).copy()
        pano = np.broadcast_to(colour[:, None, None, :], (b, *cfg.pano_size, 3)).copy()
        state = np.zeros((b, cfg.action_dim), np.float32)
        state[:, : embodiment.STATE_DIM] = 0.1 * labels[:, None]
        prompt = np.zeros((b, cfg.max_token_len), np.int32)
        prompt[:, :4] = 1 + labels[:, None]
        prompt_mask = np.zeros((b, cfg.max_token_len), bool)
        prompt_mask[:, :4] = True
        return {
            "observation": {
                "images": {c: img for c in embodiment.LOCAL_CAMERAS},
                "image_masks": {c: np.ones((b,), bool) for c in embodiment.LOCAL_CAMERAS},
                "pano": pano,
                "pano_mask": np.ones((b,), bool),
                "state": state,
                "tokenized_prompt": prompt,
                "tokenized_prompt_mask": prompt_mask,
            },
            "actions": self.class_actions[labels],
            "action_mask": np.ones((b, cfg.action_horizon), bool),
        }

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        rng = np.random.default_rng((self.seed, self.position))
        idx = rng.integers(0, len(self.labels), size=self.batch_size)
        self.position += 1
        return self._example_batch(idx)

    def get_state(self) -> dict:
        return {"position": self.position}

    def set_state(self, state: dict) -> None:
        self.position = int(state["position"])
