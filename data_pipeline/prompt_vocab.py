"""A dataset's own small SentencePiece model, for runs with no PaliGemma tokenizer at hand.

    python -m data_pipeline.prompt_vocab DATASET [--vocab-size 320]

Writes ``DATASET/tokenizer.model`` (the loader's default tokenizer path). The sentences are the
dataset's instructions in the π0.5 prompt format with state bins spread over 0..255, so every
instruction word and every bin number gets a piece. Models trained from scratch (the CPU and
`small` tiers) use it; the full-size models use PaliGemma's 257,152-piece model instead.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from data_pipeline.loader import TOKENIZER_NAME
from data_pipeline.manifest import DatasetError
from data_pipeline.reader import Dataset
from panovla_jax import embodiment
from panovla_jax.models import tokenizer as tok


def build(dataset: str | Path, vocab_size: int = 320) -> Path:
    """Train the model over the dataset's instructions; returns ``DATASET/tokenizer.model``."""
    root = Path(dataset)
    instructions = sorted({e["instruction"] for e in Dataset(root).episodes})
    sentences = []
    for text in instructions:
        for k in range(0, 256, 5):
            bins = [(k + 7 * i) % 256 for i in range(embodiment.STATE_DIM)]
            sentences.append(tok.format_prompt(text, bins))
    with tempfile.TemporaryDirectory() as tmp:
        model = tok.train_tiny_sentencepiece(Path(tmp) / "tok", sentences, vocab_size=vocab_size)
        # Written beside the shards in one rename: a reader never sees half a model.
        partial = root / (TOKENIZER_NAME + ".partial")
        shutil.copyfile(model, partial)
        partial.replace(root / TOKENIZER_NAME)
    return root / TOKENIZER_NAME


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", help="dataset root (manifest.json + shards)")
    p.add_argument("--vocab-size", type=int, default=320, help="pieces (>= 257)")
    args = p.parse_args(argv)
    try:
        path = build(args.dataset, args.vocab_size)
    except (DatasetError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
