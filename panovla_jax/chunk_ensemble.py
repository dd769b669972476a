"""Temporal ensembling of overlapping action chunks (ACT's execution rule, Zhao et al. 2023).

A policy queried every k control steps returns chunks of H > k actions, so several chunks
predict each step. Executing one chunk's actions in order (openpi's ActionChunkBroker) switches
abruptly between independently sampled chunks; a step's ensembled action is instead the weighted
mean of every live prediction for it: w_i = exp(-decay * i), i = 0 for the chunk queried first.
A positive decay weights the oldest most (ACT's choice, 0.01: nearly the plain mean); a
negative one the newest, which follows new observations sooner but averages fewer samples
(for the privileged Move Pen policies it did worse: experiments/RESULTS.md).
Gripper dims come out as weighted votes in [0, 1] and are rounded where the action is clipped
(``embodiment.clip_action``), as any other command is.

Shapes: n envs, H chunk length, d action dims.
"""

from __future__ import annotations

import numpy as np


class TemporalEnsemble:
    """Chunks of n envs queried at control steps t0; :meth:`action` at step t ≥ the first t0."""

    def __init__(self, decay: float):
        if not np.isfinite(decay):
            raise ValueError(f"ensemble decay must be finite, got {decay}")
        self.decay = float(decay)
        self._chunks: list[tuple[int, np.ndarray]] = []  # (t0, [n, H, d]), oldest first

    def reset(self) -> None:
        self._chunks = []

    def add(self, t0: int, chunk) -> None:
        """A chunk [n, H, d] whose action j is meant for control step t0 + j."""
        chunk = np.asarray(chunk, np.float64)
        if chunk.ndim != 3:
            raise ValueError(f"a chunk must be [n, H, d], got shape {chunk.shape}")
        if self._chunks and chunk.shape[0::2] != self._chunks[-1][1].shape[0::2]:
            raise ValueError(
                f"chunk of shape {chunk.shape} after chunks of {self._chunks[-1][1].shape}"
            )
        if self._chunks and t0 < self._chunks[-1][0]:
            raise ValueError(f"chunk for step {t0} after one for step {self._chunks[-1][0]}")
        self._chunks.append((int(t0), chunk))

    def action(self, t: int) -> np.ndarray:
        """[n, d]: the weighted mean of the live predictions for step t. Chunks that end
        before t are dropped; a step no chunk covers is an error (query more often)."""
        self._chunks = [(t0, c) for t0, c in self._chunks if t < t0 + c.shape[1]]
        live = [(t0, c) for t0, c in self._chunks if t0 <= t]
        if not live:
            raise ValueError(f"no chunk predicts step {t}")
        w = np.exp(-self.decay * np.arange(len(live)))
        preds = np.stack([c[:, t - t0] for t0, c in live])  # [m, n, d]
        return np.tensordot(w / w.sum(), preds, axes=1)
