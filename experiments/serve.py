"""Serve a checkpoint over the openpi websocket protocol.

    python -m experiments.serve --checkpoint DIR [--port 8000] [--host 127.0.0.1] [--step N]
                                [--tokenizer FILE] [--norm-stats FILE]

DIR is a run directory (``runs/<name>``, from ``experiments.train`` or ``experiments.import_pi05``)
or its ``checkpoints`` folder. The server applies exactly the training input transforms
(``data_pipeline.transforms.InputTransform`` with the checkpoint's norm stats, image and
panorama sizes, padded action dim and prompt tokenizer; no augmentation), samples a chunk with
the KV cache, and returns absolute 17-D actions (``OutputTransform``). The sampler is compiled
and run once before the port opens; then the address is printed.

Each raw image is stored and read back as the run's training set stored its frames (JPEG q95
for collected data: ``assets/image_codec.json``), so that the model sees the artifacts it was
trained on; ``--images-as-stored`` skips that for clients whose frames are such already (a
replay of recorded frames) and says so in the metadata (``image_codec`` null).

``--max-message-mb`` caps one observation message (default 128 MiB, far above a frame of four
224-pixel views and a panorama); a bigger message closes that client's connection unread, and
the cap is in the metadata (``max_message_bytes``). Prompts over the model's token length are
refused (``max_prompt_tokens`` in the metadata), not truncated.

Norm stats come from ``--norm-stats``, the tokenizer from ``--tokenizer``, else each resolves
from the run directory and its config as ``experiments.policies`` says (checkpoint meta, then
``assets/``, then the dataset's files; identity statistics for the synthetic set).
Observation schema and replies: ``panovla_jax.policy`` and ``panovla_jax.serving.server``.
"""

from __future__ import annotations

import argparse
import logging
import sys

from tqdm import tqdm

from experiments import policies
from panovla_jax.serving.server import HEALTH_PATH, PolicyServer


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
    p.add_argument(
        "--max-message-mb",
        type=float,
        default=128.0,
        help="largest observation message accepted, MiB (a bigger one closes that connection)",
    )
    p.add_argument(
        "--images-as-stored",
        action="store_true",
        help="pass images as they come, without the training set's codec round trip",
    )
    p.add_argument("--verbose", action="store_true", help="log connections")
    args = p.parse_args(argv)
    if not 0 <= args.port < 65536:
        p.error(f"--port must be in 0..65535, got {args.port}")
    if args.num_steps < 1 or args.workers < 1:
        p.error("--num-steps and --workers must be >= 1")
    if not args.max_message_mb > 0:
        p.error(f"--max-message-mb must be > 0, got {args.max_message_mb}")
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
            policy = policies.load_policy(
                args.checkpoint,
                step=args.step,
                tokenizer=args.tokenizer,
                norm_stats=args.norm_stats,
                num_steps=args.num_steps,
                seed=args.seed,
                images_as_stored=args.images_as_stored,
            )
        except (policies.PolicyError, FileNotFoundError, ValueError) as e:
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
    if meta.get("prompts_truncated"):
        print(f"note: the model's {meta['max_prompt_tokens']} prompt tokens cannot hold a prompt "
              "with its state: prompts are truncated, as in its training", flush=True)  # fmt: skip
    server = PolicyServer(
        policy,
        host=args.host,
        port=args.port,
        metadata=meta,
        workers=args.workers,
        max_message_bytes=int(args.max_message_mb * 2**20),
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
