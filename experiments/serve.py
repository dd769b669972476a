"""Serve a checkpoint over the openpi websocket protocol.

    python -m experiments.serve --checkpoint DIR [--port 8000] [--host 127.0.0.1] [--step N]
                                [--tokenizer FILE] [--norm-stats FILE]

DIR is a run directory (``runs/<name>``, from ``experiments.train`` or ``experiments.import_pi05``)
or its ``checkpoints`` folder. The server applies exactly the training input transforms
(``data_pipeline.transforms.InputTransform`` with the checkpoint's norm stats, image and
panorama sizes, padded action dim and prompt tokenizer; no augmentation), samples a chunk with
the KV cache, and returns absolute 17-D actions (``OutputTransform``). The sampler is compiled
and run once before the port opens; then the address is printed.

Norm stats come from ``--norm-stats``, else the checkpoint's meta, else the run's
``assets/norm_stats.json``, else the config's ``data.norm_stats`` / ``<dataset>/norm_stats.json``;
a checkpoint trained on the synthetic set (``data.source=synthetic``, already in model space)
gets identity statistics. The tokenizer comes from ``--tokenizer``, else the run's
``assets/tokenizer.model``, else the config's ``data.tokenizer`` / ``<dataset>/tokenizer.model``.
Observation schema and replies: ``panovla_jax.policy`` and ``panovla_jax.serving.server``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from data_pipeline.loader import TOKENIZER_NAME
from data_pipeline.manifest import NORM_STATS_NAME
from data_pipeline.transforms import (
    InputTransform,
    NormStats,
    OutputTransform,
    load_norm_stats,
    load_prompt_tokenizer,
)
from experiments import configs
from panovla_jax import embodiment
from panovla_jax.models.panovla import ModelConfig
from panovla_jax.models.tokenizer import PromptTokenizer
from panovla_jax.policy import Policy, load_policy
from panovla_jax.serving.server import HEALTH_PATH, PolicyServer


class ServeError(RuntimeError):
    """A checkpoint that cannot be served as asked; the message says what is missing."""


class ServingInputTransform:
    """The policy's raw observation → the training InputTransform's model sample."""

    def __init__(self, transform: InputTransform):
        self.transform = transform

    def __call__(self, raw: dict) -> dict:
        sample = self.transform(
            {
                "images": raw["images"],
                "pano": raw["pano"],
                "state": raw["state"],
                "instruction": raw["prompt"],
                "privileged": raw.get("privileged"),
            }
        )
        return sample["observation"]


def identity_norm_stats() -> dict[str, NormStats]:
    """Statistics under which quantile normalisation is the identity on [-1, 1]."""
    d = embodiment.ACTION_DIM
    one = NormStats(
        mean=np.zeros(d, np.float32),
        std=np.ones(d, np.float32),
        q01=np.full(d, -1.0, np.float32),
        q99=np.ones(d, np.float32),
    )
    return {"state": one, "actions": one}


def norm_stats_from_json(obj: dict, *, where: str) -> dict[str, NormStats]:
    """{"state": {...}, "actions": {...}} (optionally under "norm_stats"), 17-D each."""
    if isinstance(obj, dict) and "norm_stats" in obj:
        obj = obj["norm_stats"]
    if not isinstance(obj, dict):
        raise ServeError(f"{where}: norm stats must be a map, got {type(obj).__name__}")
    out = {}
    for key, dim in (("state", embodiment.STATE_DIM), ("actions", embodiment.ACTION_DIM)):
        if key not in obj:
            raise ServeError(f"{where}: norm stats have no {key!r} entry")
        try:
            out[key] = NormStats.from_json(obj[key], where=f"{where} [{key}]")
        except ValueError as e:
            raise ServeError(str(e)) from None
        if out[key].mean.shape != (dim,):
            raise ServeError(
                f"{where} [{key}]: stats are {out[key].mean.shape[0]}-D, expected {dim}"
            )
    return out


ASSETS = "assets"  # beside a run's checkpoints: what inference needs (train and import write it)


def run_dir_of(checkpoint: str | Path) -> Path:
    """The run directory of a --checkpoint argument (the run itself or its checkpoints folder)."""
    path = Path(checkpoint)
    if (path / "checkpoints").is_dir() or path.name != "checkpoints":
        return path
    return path.parent


def resolve_norm_stats(meta: dict, cfg, override: str | None, run_dir: Path) -> tuple[dict, str]:
    """(norm stats, where they came from); see the module docstring for the order."""
    if override:
        try:
            return load_norm_stats(override), override
        except (FileNotFoundError, ValueError) as e:
            raise ServeError(str(e)) from None
    if meta.get("norm_stats"):
        return norm_stats_from_json(meta["norm_stats"], where="checkpoint meta"), "checkpoint"
    data = cfg.data
    candidates = [run_dir / ASSETS / NORM_STATS_NAME]
    if data.norm_stats:
        candidates.append(Path(data.norm_stats))
    if data.dataset:
        candidates.append(Path(data.dataset) / NORM_STATS_NAME)
    for path in candidates:
        if path.is_file():
            try:
                return load_norm_stats(path), str(path)
            except ValueError as e:
                raise ServeError(str(e)) from None
    if data.source == "synthetic":
        return identity_norm_stats(), "identity (trained on the synthetic set)"
    tried = ", ".join(str(p) for p in candidates)
    raise ServeError(f"the checkpoint has no norm stats (tried {tried}); pass --norm-stats FILE")


def resolve_tokenizer(cfg, override: str | None, run_dir: Path) -> Path:
    if override:
        return Path(override)
    if (run_dir / ASSETS / TOKENIZER_NAME).is_file():
        return run_dir / ASSETS / TOKENIZER_NAME
    if cfg.data.tokenizer:
        return Path(cfg.data.tokenizer)
    if cfg.data.dataset:
        return Path(cfg.data.dataset) / TOKENIZER_NAME
    raise ServeError(
        f"no {run_dir / ASSETS / TOKENIZER_NAME} and the checkpoint's config names no "
        "tokenizer (data.tokenizer / data.dataset); "
        "pass --tokenizer FILE (the SentencePiece model it was trained with)"
    )


def build_transforms(
    norm_stats: dict[str, NormStats], model: ModelConfig, tokenizer_path: str | Path
) -> tuple[ServingInputTransform, OutputTransform]:
    """The serving transforms: training's InputTransform without augmentation, OutputTransform."""
    path = Path(tokenizer_path)
    if not path.is_file():
        raise ServeError(f"tokenizer {path} not found; pass --tokenizer FILE")
    vocab = PromptTokenizer(path, model.max_token_len).vocab_size
    if vocab > model.vocab_size:
        raise ServeError(
            f"tokenizer {path} has {vocab} tokens, more than the model's vocabulary "
            f"({model.vocab_size}): not the tokenizer this model was trained with"
        )
    transform = InputTransform(
        norm_stats=norm_stats,
        image_size=tuple(model.image_size),
        pano_size=tuple(model.pano_size),
        model_action_dim=model.action_dim,
        tokenizer=load_prompt_tokenizer(path, model.max_token_len),
        augment=None,
    )
    return ServingInputTransform(transform), OutputTransform(norm_stats)


def make_transforms_factory(
    checkpoint: str | Path, norm_stats: str | None = None, tokenizer: str | None = None
):
    """``make_transforms(meta, model_config)`` for ``load_policy`` of ``checkpoint``, with
    optional overrides of the norm stats and tokenizer files.

    The factory records where the stats and the tokenizer came from in ``.sources``.
    """
    sources: dict = {}
    run_dir = run_dir_of(checkpoint)

    def make(meta: dict, model: ModelConfig):
        try:
            cfg = configs.from_json(json.dumps(meta["config"]))
        except (KeyError, configs.ConfigError) as e:
            raise ServeError(f"checkpoint meta holds no usable config: {e}") from None
        stats, stats_source = resolve_norm_stats(meta, cfg, norm_stats, run_dir)
        tok = resolve_tokenizer(cfg, tokenizer, run_dir)
        sources.update(norm_stats=stats_source, tokenizer=str(tok), name=cfg.name)
        return build_transforms(stats, model, tok)

    make.sources = sources
    return make


def load_served_policy(
    checkpoint: str,
    *,
    step: int | None = None,
    tokenizer: str | None = None,
    norm_stats: str | None = None,
    num_steps: int = 10,
    seed: int = 0,
) -> Policy:
    """The policy ``serve`` runs (not yet warm); metadata says what was loaded."""
    factory = make_transforms_factory(checkpoint, norm_stats, tokenizer)
    policy = load_policy(checkpoint, factory, step=step, num_steps=num_steps, seed=seed)
    policy.metadata.update(
        config=factory.sources["name"],
        norm_stats_source=factory.sources["norm_stats"],
        tokenizer_source=factory.sources["tokenizer"],
    )
    return policy


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="run directory or its checkpoints folder")
    p.add_argument("--port", type=int, default=8000, help="TCP port (0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: all)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: newest)")
    p.add_argument("--tokenizer", default=None, help="SentencePiece model (default: config's)")
    p.add_argument("--norm-stats", default=None, help="norm_stats.json (default: checkpoint's)")
    p.add_argument("--num-steps", type=int, default=10, help="flow integration steps")
    p.add_argument("--seed", type=int, default=0, help="sampling noise seed (fixed per request)")
    p.add_argument("--workers", type=int, default=2, help="inference threads")
    p.add_argument("--verbose", action="store_true", help="log connections")
    args = p.parse_args(argv)
    if not 0 <= args.port < 65536:
        p.error(f"--port must be in 0..65535, got {args.port}")
    if args.num_steps < 1 or args.workers < 1:
        p.error("--num-steps and --workers must be >= 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    with tqdm(total=2, desc="serve", unit="stage", file=sys.stderr) as bar:
        bar.set_postfix_str("loading checkpoint")
        try:
            policy = load_served_policy(
                args.checkpoint,
                step=args.step,
                tokenizer=args.tokenizer,
                norm_stats=args.norm_stats,
                num_steps=args.num_steps,
                seed=args.seed,
            )
        except (ServeError, FileNotFoundError, ValueError) as e:
            bar.close()
            print(f"error: {e}", file=sys.stderr)
            return 1
        bar.update(1)
        bar.set_postfix_str("compiling the sampler")
        took = policy.warmup()
        bar.update(1)
    meta = policy.metadata
    print(
        f"{meta['method']} from {meta['checkpoint']} step {meta['step']} "
        f"(norm stats: {meta['norm_stats_source']}; tokenizer: {meta['tokenizer_source']}); "
        f"warm-up {took[1]:.1f} s",
        flush=True,
    )
    server = PolicyServer(
        policy, host=args.host, port=args.port, metadata=meta, workers=args.workers
    )

    def ready(srv: PolicyServer):
        print(f"serving on {srv.address} (health: http://{srv.host}:{srv.port}{HEALTH_PATH})",
              flush=True)  # fmt: skip

    try:
        server.serve_forever(ready=ready)
    except OSError as e:
        print(f"error: cannot listen on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 1
    print("server stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
