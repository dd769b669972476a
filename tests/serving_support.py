"""Shared pieces of the serving and policy tests: a tiny model with weights drawn directly at
its parameter shapes (seconds, where compiling the initialisers takes about a minute on a
loaded 2-core machine), a tiny tokenizer, norm stats, checkpoints and raw observations."""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import jax
import numpy as np

from data_pipeline.transforms import NormStats
from experiments.configs import TINY_MODEL
from experiments.policies import build_transforms
from panovla_jax import embodiment
from panovla_jax.models.panovla import ModelConfig, PanoVLAModel
from panovla_jax.models.tokenizer import format_prompt, train_tiny_sentencepiece
from panovla_jax.policy import Policy
from panovla_jax.training import checkpoint
from panovla_jax.training.config import DataConfig, TrainConfig
from panovla_jax.training.optimizer import make_optimizer

# The tiny model with room for the whole π0.5 prompt (17 state bins as digits).
MODEL = dataclasses.replace(TINY_MODEL, max_token_len=128)
INSTRUCTIONS = ("move the pen into the cup", "open the curtain", "wipe the table")


@functools.cache
def random_params(model: ModelConfig, seed: int = 0) -> dict:
    """Small random weights at the model's parameter shapes (numpy, float32)."""
    rng = np.random.default_rng(seed)
    shapes = PanoVLAModel(model).param_shapes()
    return jax.tree.map(lambda s: (0.05 * rng.standard_normal(s.shape)).astype(s.dtype), shapes)


def norm_stats() -> dict[str, NormStats]:
    """Plausible 17-D statistics: joint ranges for the state, small offsets for the actions."""
    d = embodiment.ACTION_DIM
    s_lo = np.concatenate([embodiment.ARM_JOINT_LOWER, [0, 0], [-1, -1, -np.pi]])
    s_hi = np.concatenate([embodiment.ARM_JOINT_UPPER, [1, 1], [1, 1, np.pi]])
    a_lo = np.concatenate([np.full(12, -0.3), [0, 0], [-0.5, -0.5, -1.0]])
    a_hi = -a_lo
    a_hi[embodiment.ACTION.gripper] = 1.0

    def stats(lo, hi):
        lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        return NormStats(mean=(lo + hi) / 2, std=(hi - lo) / 4, q01=lo, q99=hi)

    assert len(s_lo) == d
    return {"state": stats(s_lo, s_hi), "actions": stats(a_lo, a_hi)}


def make_tokenizer(directory: Path) -> Path:
    """A tiny SentencePiece model trained on π0.5 prompts of random states."""
    rng = np.random.default_rng(0)
    sentences = [
        format_prompt(INSTRUCTIONS[i % len(INSTRUCTIONS)], rng.integers(0, 256, 17))
        for i in range(60)
    ]
    return train_tiny_sentencepiece(Path(directory) / "tok", sentences, vocab_size=320)


def train_config(model: ModelConfig = MODEL, tokenizer: Path | str = "") -> TrainConfig:
    return TrainConfig(
        name="serving_tiny",
        model=model,
        data=DataConfig(source="dataset", tokenizer=str(tokenizer), num_workers=0, augment=False),
        frozen_dtype="",
    )


def write_checkpoint(run_dir: Path, cfg: TrainConfig, params: dict, stats, step: int = 1):
    """A run directory in the training layout: checkpoints/<step>/{params, opt_state, meta}."""
    opt_state = jax.jit(make_optimizer(cfg.optimizer).init)(params)
    meta = {
        "step": step,
        "config": json.loads(cfg.to_json()),
        "norm_stats": None if stats is None else {k: v.to_json() for k, v in stats.items()},
    }
    mngr = checkpoint.manager(Path(run_dir) / "checkpoints", async_save=False)
    checkpoint.save(mngr, step, params, opt_state, meta)
    mngr.wait_until_finished()
    mngr.close()
    return Path(run_dir)


def make_policy(tokenizer: Path, model: ModelConfig = MODEL, seed: int = 0) -> Policy:
    input_t, output_t = build_transforms(norm_stats(), model, tokenizer)
    return Policy(
        PanoVLAModel(model),
        random_params(model),
        input_transform=input_t,
        output_transform=output_t,
        seed=seed,
    )


def raw_observation(seed: int, image_hw=(36, 28), pano_h: int = 20) -> dict:
    """A raw robot frame: random images (not the model's size, so resizing runs), a state
    inside the joint ranges, a prompt."""
    rng = np.random.default_rng(seed)
    h, w = image_hw
    state = np.zeros(embodiment.STATE_DIM, np.float32)
    state[embodiment.STATE.arm] = rng.uniform(
        embodiment.ARM_JOINT_LOWER, embodiment.ARM_JOINT_UPPER
    )
    state[embodiment.STATE.gripper] = rng.integers(0, 2, 2)
    state[embodiment.STATE.base] = rng.uniform(-0.5, 0.5, 3)
    return {
        "images": {
            c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in embodiment.LOCAL_CAMERAS
        },
        "pano": rng.integers(0, 256, (pano_h, 2 * pano_h, 3), dtype=np.uint8),
        "state": state,
        "prompt": INSTRUCTIONS[seed % len(INSTRUCTIONS)],
    }
