"""Loading the public π0.5 params checkpoints into PanoVLA's params tree.

A public π0.5 params checkpoint is an Orbax PyTree checkpoint (a ``.../params`` directory) whose
tree is ``{"params": {"PaliGemma": {"llm": ..., "img": ...}, "action_in_proj": ...,
"action_out_proj": ..., "time_mlp_in": ..., "time_mlp_out": ...}}``; trees saved from nnx end
every leaf path in an extra ``"value"`` key. PanoVLA keeps the same nesting for the shared parts
(Gemma under ``PaliGemma/llm``, SigLIP under ``PaliGemma/img``, projections at the top level) and
adds its own (the panorama expert ``*_2`` inside ``llm``, the panorama encoder, ...), so loading is
a strict path-by-path merge: every checkpoint leaf must land on a model leaf of the same shape.

Mapping the 32-D padded action/state projections onto another action width is left to the
caller; this module never reshapes weights.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath
from flax import traverse_util

Path = tuple[str, ...]


def _checkpoint_dir(path: str | os.PathLike) -> epath.Path:
    path = epath.Path(path)
    if "://" not in str(path):
        path = epath.Path(os.path.abspath(os.fspath(path)))  # Orbax wants absolute paths
    return path


def _join(path: Path) -> str:
    return "/".join(path)


def load_pi05_params(path: str | os.PathLike) -> dict:
    """Restore a π0.5-style params checkpoint as a nested dict of numpy arrays.

    path: the Orbax checkpoint directory (``.../params``). Arrays keep their stored dtype and are
    restored on the host (no device placement, no sharding). nnx-style trailing ``"value"`` keys
    are stripped. Returns the tree under the checkpoint's ``"params"`` key.
    """
    directory = _checkpoint_dir(path)
    if not directory.exists():
        raise FileNotFoundError(f"no params checkpoint at {directory}")
    with ocp.PyTreeCheckpointer() as checkpointer:
        metadata = checkpointer.metadata(directory)
        # StepMetadata -> TreeMetadata -> tree across Orbax versions; older ones give the tree.
        metadata = getattr(metadata, "item_metadata", metadata)
        metadata = getattr(metadata, "tree", metadata)
        if not isinstance(metadata, dict) or "params" not in metadata:
            keys = list(metadata) if isinstance(metadata, dict) else type(metadata).__name__
            raise ValueError(f"{directory}: expected a tree with a 'params' key, found {keys}")
        item = {"params": metadata["params"]}
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), item)
        restored = checkpointer.restore(
            directory, args=ocp.args.PyTreeRestore(item=item, restore_args=restore_args)
        )
    flat = traverse_util.flatten_dict(restored["params"])
    if flat and all(key[-1] == "value" for key in flat):
        flat = {key[:-1]: value for key, value in flat.items()}
    return traverse_util.unflatten_dict(flat)


def merge_pi05_params(
    target: dict, public: dict, *, allow_missing_prefixes: Sequence[str] = ()
) -> tuple[dict, list[str]]:
    """Overwrite the leaves of `target` that the public checkpoint provides.

    target: a freshly initialised params tree of the model (nested dicts of arrays).
    public: a params tree as returned by `load_pi05_params`.
    allow_missing_prefixes: "/"-joined path prefixes (e.g. "PaliGemma/img") whose checkpoint
        leaves may be absent from the model; they are then dropped instead of raising.

    Every other checkpoint leaf must exist in the target with the same shape, else a ValueError
    names the first offending path and both shapes. Loaded leaves are cast to the target leaf's
    dtype (numpy arrays). Returns (merged tree, "/"-joined paths of the target leaves the
    checkpoint did not provide, which keep their initial values), both in sorted path order.
    """
    flat_target = traverse_util.flatten_dict(target)
    flat_public = traverse_util.flatten_dict(public)
    target_prefixes = {key[:i] for key in flat_target for i in range(1, len(key))}
    merged = dict(flat_target)
    for key in sorted(flat_public):
        value = flat_public[key]
        name = _join(key)
        if key not in flat_target:
            if any(
                name == p or name.startswith(p.rstrip("/") + "/") for p in allow_missing_prefixes
            ):
                continue
            if key in target_prefixes:
                raise ValueError(f"{name}: checkpoint has an array where the model has a subtree")
            for i in range(1, len(key)):
                if key[:i] in flat_target:
                    raise ValueError(
                        f"{name}: checkpoint has a subtree where the model has the array "
                        f"{_join(key[:i])}"
                    )
            raise ValueError(f"{name}: in the checkpoint but not in the model")
        expected = flat_target[key]
        if tuple(value.shape) != tuple(expected.shape):
            raise ValueError(
                f"{name}: checkpoint {tuple(value.shape)} vs model {tuple(expected.shape)}"
            )
        merged[key] = np.asarray(value).astype(expected.dtype, copy=False)
    missing = sorted(_join(key) for key in flat_target if key not in flat_public)
    return traverse_util.unflatten_dict(merged), missing


def save_params_in_public_layout(path: str | os.PathLike, params: dict) -> None:
    """Write `params` as an Orbax PyTree checkpoint ``{"params": params}`` at `path`, the layout
    of the public π0.5 params checkpoints. The directory must not exist yet."""
    directory = _checkpoint_dir(path)
    if directory.exists():
        raise FileExistsError(f"refusing to overwrite an existing checkpoint at {directory}")
    host_params = jax.tree.map(np.asarray, params)
    with ocp.PyTreeCheckpointer() as checkpointer:
        checkpointer.save(directory, {"params": host_params})
