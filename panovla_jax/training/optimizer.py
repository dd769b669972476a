"""AdamW with global-norm clipping and a linear-warmup-then-constant learning rate."""

from __future__ import annotations

import dataclasses

import optax


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """The paper's recipe by default (AdamW, clip 1.0, 5K warmup to a constant 5e-5)."""

    peak_lr: float = 5e-5  # learning rate after warmup
    warmup_steps: int = 5_000  # linear warmup from 0 over this many steps
    b1: float = 0.9  # Adam first-moment decay (public π0.5 recipe)
    b2: float = 0.95  # Adam second-moment decay (public π0.5 recipe)
    eps: float = 1e-8  # Adam epsilon
    weight_decay: float = 1e-10  # decoupled weight decay (public π0.5 recipe)
    clip_norm: float = 1.0  # global gradient-norm clip
    # 0: constant after warmup (the paper). N > 0: cosine decay over the N steps after warmup
    # to decay_floor x peak, then constant; runs trained from scratch end far more precise.
    decay_steps: int = 0
    decay_floor: float = 0.05  # final learning rate as a fraction of peak_lr (decay_steps > 0)


def learning_rate_schedule(cfg: OptimizerConfig) -> optax.Schedule:
    """Linear from 0 to peak over warmup_steps, then constant (or, with decay_steps, a cosine
    down to decay_floor x peak over decay_steps, then constant)."""
    after = optax.constant_schedule(cfg.peak_lr)
    if cfg.decay_steps > 0:
        after = optax.cosine_decay_schedule(cfg.peak_lr, cfg.decay_steps, alpha=cfg.decay_floor)
    if cfg.warmup_steps <= 0:
        return after
    return optax.join_schedules(
        [optax.linear_schedule(0.0, cfg.peak_lr, cfg.warmup_steps), after],
        boundaries=[cfg.warmup_steps],
    )


def make_optimizer(cfg: OptimizerConfig) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip_by_global_norm(cfg.clip_norm),
        optax.adamw(
            learning_rate_schedule(cfg),
            b1=cfg.b1,
            b2=cfg.b2,
            eps=cfg.eps,
            weight_decay=cfg.weight_decay,
        ),
    )
