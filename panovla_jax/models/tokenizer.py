"""Prompt tokenisation of π0.5: the instruction and the discretised state as one text prefix.

The normalised state (in [-1, 1]) is discretised into 256 bins and written into the prompt
``"Task: {instruction}, State: {bins};\\nAction: "``, which is tokenised with a SentencePiece
model (the PaliGemma tokenizer when the user has it) with BOS, right-padded to a fixed length.
A tokenizer made ``with_state=False`` writes ``"Task: {instruction};\\nAction: "`` (π0's prompt
holds no state): for models that read the state continuously, where the bins are ~70 of the
prompt's tokens and most of a CPU-size model's prefix compute.
Tokenisation belongs to the input transforms, not to the model, so this runs in numpy.

A prompt longer than ``max_len`` tokens is truncated (training data), or refused with
:class:`PromptTooLong` when the tokenizer is ``strict`` (serving: a client learns its prompt
was cut instead of being answered for a different one). Prompt text never goes to the logs:
they may hold what an operator typed, and a long prompt would flood them.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import sentencepiece as spm

logger = logging.getLogger(__name__)

STATE_BINS = 256
DEFAULT_MAX_LEN = 200


def discretize_state(state, bins: int = STATE_BINS) -> np.ndarray:
    """Normalised state [..., D] in [-1, 1] → bin indices int [..., D] in [0, bins).

    ``digitize(state, linspace(-1, 1, bins + 1)[:-1]) - 1``; values outside [-1, 1] fall into
    the first or the last bin.
    """
    state = np.asarray(state, dtype=np.float64)
    if not np.all(np.isfinite(state)):
        raise ValueError(f"discretize_state: state has non-finite values: {state}")
    edges = np.linspace(-1.0, 1.0, bins + 1)[:-1]
    return np.clip(np.digitize(state, edges) - 1, 0, bins - 1)


def clean_instruction(instruction: str) -> str:
    """The instruction as openpi writes it into the prompt: stripped, '_' and newlines → ' '."""
    return instruction.strip().replace("_", " ").replace("\n", " ")


def format_prompt(instruction: str, state_bins: Sequence[int] | None) -> str:
    """``"Task: {cleaned instruction}, State: {space separated ints};\\nAction: "``; with
    ``state_bins`` None, ``"Task: {cleaned instruction};\\nAction: "``."""
    if state_bins is None:
        return f"Task: {clean_instruction(instruction)};\nAction: "
    state_text = " ".join(str(int(b)) for b in state_bins)
    return f"Task: {clean_instruction(instruction)}, State: {state_text};\nAction: "


class PromptTooLong(ValueError):
    """A prompt over the strict tokenizer's ``max_len`` tokens; the message gives both counts."""


class PromptTokenizer:
    """SentencePiece tokenizer of π0.5 prompts into fixed-length ids and masks.

    ``strict``: refuse prompts over ``max_len`` tokens (:class:`PromptTooLong`) instead of
    truncating them. ``with_state``: write the discretised state into the prompt (π0.5); False
    for the instruction alone (``ModelConfig.prompt_state``).
    """

    def __init__(
        self,
        model_path: str | os.PathLike,
        max_len: int = DEFAULT_MAX_LEN,
        *,
        strict: bool = False,
        with_state: bool = True,
    ):
        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(
                f"SentencePiece model not found: {path} (point to the PaliGemma tokenizer, "
                "or train a small one with train_tiny_sentencepiece)"
            )
        if max_len < 1:
            raise ValueError(f"PromptTokenizer: max_len must be >= 1; got {max_len}")
        self.model_path = path
        self.max_len = max_len
        self.strict = strict
        self.with_state = with_state
        self._warned = False
        self._sp = spm.SentencePieceProcessor(model_file=str(path))
        if self._sp.bos_id() < 0:
            raise ValueError(f"SentencePiece model {path} defines no BOS token")

    @property
    def vocab_size(self) -> int:
        return self._sp.vocab_size()

    @property
    def bos_id(self) -> int:
        return self._sp.bos_id()

    def encode(self, text: str) -> list[int]:
        """Token ids of a text, BOS first, no padding or truncation."""
        return self._sp.encode(text, add_bos=True)

    def decode(self, ids) -> str:
        """Text of token ids (padding, i.e. masked-out ids, should be removed first)."""
        return self._sp.decode([int(i) for i in ids])

    def tokenize(self, instruction: str, state_normalized) -> tuple[np.ndarray, np.ndarray]:
        """Instruction and normalised state [D] → (ids int32 [max_len], mask bool [max_len])."""
        state_normalized = np.asarray(state_normalized)
        if state_normalized.ndim != 1:
            raise ValueError(
                f"PromptTokenizer.tokenize: state must be [D]; got shape {state_normalized.shape}"
            )
        bins = discretize_state(state_normalized) if self.with_state else None
        prompt = format_prompt(instruction, bins)
        tokens = self.encode(prompt)
        if len(tokens) > self.max_len:
            if self.strict:
                with_what = " with the state" if self.with_state else ""
                raise PromptTooLong(
                    f"prompt is {len(tokens)} tokens{with_what}; the model takes at most "
                    f"{self.max_len}"
                )
            if not self._warned:  # once per tokenizer: this runs per sample
                logger.warning(
                    "a prompt is %d tokens, more than max_len=%d; truncating (further "
                    "truncations are not logged)",
                    len(tokens),
                    self.max_len,
                )
                self._warned = True
            tokens = tokens[: self.max_len]
        ids = np.zeros(self.max_len, dtype=np.int32)
        mask = np.zeros(self.max_len, dtype=bool)
        ids[: len(tokens)] = tokens
        mask[: len(tokens)] = True
        return ids, mask

    def tokenize_batch(
        self, instructions: Sequence[str], states_normalized
    ) -> tuple[np.ndarray, np.ndarray]:
        """Instructions (b) and states [b, D] → (ids int32 [b, max_len], mask bool [b, max_len])."""
        states_normalized = np.asarray(states_normalized)
        if states_normalized.ndim != 2 or len(instructions) != states_normalized.shape[0]:
            raise ValueError(
                f"PromptTokenizer.tokenize_batch: {len(instructions)} instructions need states "
                f"[{len(instructions)}, D]; got shape {states_normalized.shape}"
            )
        pairs = [self.tokenize(i, s) for i, s in zip(instructions, states_normalized)]
        if not pairs:
            empty = np.zeros((0, self.max_len))
            return empty.astype(np.int32), empty.astype(bool)
        ids, masks = zip(*pairs)
        return np.stack(ids), np.stack(masks)


def train_tiny_sentencepiece(
    out_prefix: str | os.PathLike, sentences: Sequence[str], vocab_size: int = 320
) -> Path:
    """Train a small BPE SentencePiece model on ``sentences``; returns the ``.model`` path.

    Special ids follow PaliGemma's tokenizer (pad 0, eos 1, bos 2, unk 3), so padding with 0 is
    padding with the pad token. Byte fallback keeps any text encodable (it takes 256 ids, so
    vocab_size must exceed 260); digits are split as in Gemma. Writes ``{out_prefix}.txt``
    (the training text), ``.model`` and ``.vocab``.
    """
    if vocab_size <= 260:
        raise ValueError(
            f"train_tiny_sentencepiece: vocab_size={vocab_size} leaves no room beyond the 256 "
            "byte-fallback pieces and 4 special tokens; use more than 260"
        )
    if not sentences:
        raise ValueError("train_tiny_sentencepiece: no training sentences given")
    prefix = Path(out_prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    text_path = prefix.with_name(prefix.name + ".txt")
    # The trainer reads one sentence per line, so newlines inside a sentence become spaces.
    text_path.write_text("\n".join(s.replace("\n", " ") for s in sentences) + "\n")
    spm.SentencePieceTrainer.train(
        input=str(text_path),
        model_prefix=str(prefix),
        vocab_size=vocab_size,
        model_type="bpe",
        character_coverage=1.0,
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        byte_fallback=True,
        split_digits=True,
        normalization_rule_name="identity",
        remove_extra_whitespaces=False,
        hard_vocab_limit=False,
        minloglevel=2,
    )
    return prefix.with_name(prefix.name + ".model")
