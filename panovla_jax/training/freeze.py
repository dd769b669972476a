"""Parameter freezing by path filters.

Paths are '/'-joined keys of the params tree, e.g. `PaliGemma/llm/layers/attn/q_einsum_1/w`.
A filter is a regular expression matched (re.search) against that path. Named groups cover
the paper's recipe: the language model (expert 0 of `PaliGemma/llm`, whose module names carry
no `_<i>` expert suffix) and the panorama encoder.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

import flax.traverse_util

from panovla_jax.models import gemma

# Expert i > 0 suffixes a module name with `_i` (q_einsum_1, mlp_2, final_norm_1, ...).
NAMED_FILTERS = {
    # The VLM expert's language model: embedder and every unsuffixed layer module.
    "lm": "__lm__",
    "pano_encoder": r"^pano_encoder/",
    "siglip": r"^PaliGemma/img/",
    # The local-view encoder without its projection head (a pretrained SigLIP of another
    # width's model: the head is fresh and must train).
    "siglip_body": r"^PaliGemma/img/(?!head/)",
    "action_expert": r"^PaliGemma/llm/.*_1(/|$)",
    "pano_expert": r"^PaliGemma/llm/.*_2(/|$)",
}


def expert_index(path: str) -> int | None:
    """Which Gemma expert a `PaliGemma/llm/...` path belongs to (None outside the LLM)."""
    parts = path.split("/")
    if parts[:2] != ["PaliGemma", "llm"]:
        return None
    expert = gemma.expert_of_path(parts[2:])
    return 0 if expert is None else expert


def _matches(path: str, pattern: str) -> bool:
    if pattern == "__lm__":
        return expert_index(path) == 0
    return re.search(pattern, path) is not None


def resolve_filters(names_or_patterns: Iterable[str]) -> tuple[str, ...]:
    """Named groups (see NAMED_FILTERS) become their patterns; others must be valid regexes."""
    out = []
    for item in names_or_patterns:
        pattern = NAMED_FILTERS.get(item, item)
        if pattern != "__lm__":
            try:
                re.compile(pattern)
            except re.error as e:
                raise ValueError(f"frozen filter {item!r} is not a valid regex: {e}") from None
        out.append(pattern)
    return tuple(out)


def frozen_paths(params: dict, filters: Iterable[str]) -> set[str]:
    patterns = resolve_filters(filters)
    flat = flax.traverse_util.flatten_dict(params, sep="/")
    return {p for p in flat if any(_matches(p, pat) for pat in patterns)}


def partition(params: dict, filters: Iterable[str]) -> tuple[dict, dict]:
    """Split params into (trainable, frozen) nested dicts by the filters."""
    frozen = frozen_paths(params, filters)
    flat = flax.traverse_util.flatten_dict(params, sep="/")
    trainable = {k: v for k, v in flat.items() if k not in frozen}
    fixed = {k: v for k, v in flat.items() if k in frozen}
    return (
        flax.traverse_util.unflatten_dict(trainable, sep="/"),
        flax.traverse_util.unflatten_dict(fixed, sep="/"),
    )


def merge(trainable: dict, frozen: dict) -> dict:
    """Inverse of partition."""
    flat = flax.traverse_util.flatten_dict(trainable, sep="/")
    flat.update(flax.traverse_util.flatten_dict(frozen, sep="/"))
    return flax.traverse_util.unflatten_dict(flat, sep="/")
