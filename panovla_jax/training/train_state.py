"""The train state: trainable and frozen parameters kept apart, so gradients and optimizer
moments exist only for what trains."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import optax

from panovla_jax.training import freeze


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: optimizer steps taken
    trainable: dict  # float32 master weights that the optimizer updates
    frozen: dict  # parameters left untouched (optionally stored in bf16)
    opt_state: optax.OptState  # moments of `trainable` only
    rng: jax.Array  # base key; step keys are fold_in(rng, step)

    @property
    def params(self) -> dict:
        return freeze.merge(self.trainable, self.frozen)


def create(
    params: dict,
    optimizer: optax.GradientTransformation,
    rng: jax.Array,
    frozen_filters=(),
    frozen_dtype: str | None = None,
) -> TrainState:
    trainable, frozen = freeze.partition(params, frozen_filters)
    if frozen_dtype is not None:
        # Frozen weights are only read in the forward pass; storing them in the compute dtype
        # halves their memory without changing what bf16 compute sees.
        frozen = jax.tree.map(lambda x: x.astype(jnp.dtype(frozen_dtype)), frozen)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        trainable=trainable,
        frozen=frozen,
        opt_state=optimizer.init(trainable),
        rng=rng,
    )
