"""The pure training step: flow-matching loss, gradients of the trainable parameters only,
AdamW update. Jitted once by the trainer with explicit shardings and buffer donation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from panovla_jax.models.observation import Observation
from panovla_jax.models.panovla import PanoVLAModel
from panovla_jax.training import freeze
from panovla_jax.training.train_state import TrainState


def train_step(
    model: PanoVLAModel,
    optimizer: optax.GradientTransformation,
    state: TrainState,
    batch: dict,
) -> tuple[TrainState, dict]:
    """One optimizer step on `batch` = {"observation": {...}, "actions", "action_mask"?}."""
    obs = Observation.from_dict(batch["observation"])
    rng = jax.random.fold_in(state.rng, state.step)

    def loss_fn(trainable):
        params = freeze.merge(trainable, state.frozen)
        return model.compute_loss(
            params,
            rng,
            obs,
            batch["actions"],
            batch.get("action_mask"),
            pano_target=batch.get("pano_target"),
        )

    loss, grads = jax.value_and_grad(loss_fn)(state.trainable)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.trainable)
    trainable = optax.apply_updates(state.trainable, updates)
    metrics = {
        "loss": loss,
        "grad_norm": optax.global_norm(grads),
        "param_norm": optax.global_norm(trainable),
        "finite": jnp.isfinite(loss) & jnp.isfinite(optax.global_norm(grads)),
    }
    new_state = state.replace(step=state.step + 1, trainable=trainable, opt_state=opt_state)
    return new_state, metrics
