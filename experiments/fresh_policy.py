"""A policy of a named config with fresh random weights, for benchmarks that need no checkpoint.

The weights are the model's initialisers under the config's seed, the norm stats are the
identity, and without a tokenizer file a small SentencePiece model is trained on the spot: every
prompt is padded to the model's token length, so the tokenizer changes none of the work timed.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import jax
import numpy as np

from experiments.serve import build_transforms, identity_norm_stats
from experiments.train import load_config
from panovla_jax.models.panovla import PanoVLAModel
from panovla_jax.models.tokenizer import format_prompt, train_tiny_sentencepiece
from panovla_jax.policy import Policy


def fresh_policy(config_name: str, overrides=(), tokenizer: str | None = None,
                 num_steps: int = 10) -> Policy:  # fmt: skip
    """Raises configs.ConfigError for an unknown config or override."""
    cfg = load_config(config_name, list(overrides))
    model = PanoVLAModel(cfg.model)
    params = jax.jit(model.init)(jax.random.key(cfg.seed))
    if tokenizer is None:
        rng = np.random.default_rng(0)
        text = [format_prompt("pick up the object", rng.integers(0, 256, 17)) for _ in range(50)]
        tokenizer = str(train_tiny_sentencepiece(Path(tempfile.mkdtemp()) / "tok", text))
    input_t, output_t = build_transforms(identity_norm_stats(), cfg.model, tokenizer)
    return Policy(model, params, input_transform=input_t, output_transform=output_t,
                  num_steps=num_steps, metadata={"config": cfg.name})  # fmt: skip
