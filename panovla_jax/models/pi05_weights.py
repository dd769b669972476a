"""Loading the public π0.5 params checkpoints into PanoVLA's params tree.

A public π0.5 params checkpoint is an Orbax PyTree checkpoint (a ``.../params`` directory) whose
tree is ``{"params": {"PaliGemma": {"llm": ..., "img": ...}, "action_in_proj": ...,
"action_out_proj": ..., "time_mlp_in": ..., "time_mlp_out": ...}}``; trees saved from nnx end
every leaf path in an extra ``"value"`` key. PanoVLA keeps the same nesting for the shared parts
(Gemma under ``PaliGemma/llm``, SigLIP under ``PaliGemma/img``, projections at the top level) and
adds its own (the panorama expert ``*_2`` inside ``llm``, the panorama encoder, ...), so loading is
a strict path-by-path merge: every checkpoint leaf must land on a model leaf of the same shape.

Another robot's action layout is mapped onto the public one by permuting the 32-D padded action
projections (:func:`action_permutation`, :func:`permute_action_projections`: our dim i takes
public dim map[i]); leaves the checkpoint lacks are initialised as the model initialises them
(:func:`fill_fresh`). This module never reshapes weights.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath
from flax import traverse_util

from panovla_jax import embodiment

Path = tuple[str, ...]

ACTION_PROJECTIONS = ("action_in_proj", "action_out_proj")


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


def public_action_dim(public: dict, where: str) -> int:
    """The padded action width of a public params tree (its action projections' width)."""
    for name in ACTION_PROJECTIONS:
        if name not in public or "kernel" not in public[name]:
            raise ValueError(f"{where}: no {name}/kernel; not a π0.5 params checkpoint")
    d_in = public["action_in_proj"]["kernel"].shape[0]
    d_out = public["action_out_proj"]["kernel"].shape[-1]
    if d_in != d_out:
        raise ValueError(
            f"{where}: action_in_proj takes {d_in}-D actions but action_out_proj gives {d_out}-D"
        )
    return int(d_in)


def check_dim_map(dims: Sequence[int], public_dim: int, *, option: str = "--dim-map") -> None:
    """`dims` names one distinct public dim for each of this embodiment's 17 action dims.

    ``option`` names what gave the map, for the ValueError."""
    if len(dims) != embodiment.ACTION_DIM:
        raise ValueError(
            f"{option} names {len(dims)} public dims; this embodiment has "
            f"{embodiment.ACTION_DIM} ({', '.join(embodiment.ACTION.names)})"
        )
    if len(set(dims)) != len(dims):
        repeated = sorted({d for d in dims if list(dims).count(d) > 1})
        raise ValueError(f"{option} repeats public dim(s) {repeated}")
    outside = [d for d in dims if not 0 <= d < public_dim]
    if outside:
        raise ValueError(
            f"{option} names dim(s) {outside} outside the checkpoint's {public_dim}-D layout"
        )


def action_permutation(dims: Sequence[int], public_dim: int) -> np.ndarray:
    """[public_dim] public index of each of our dims: the map first, then the unused dims in
    ascending order (so the layers stay a permutation of the public ones)."""
    used = set(dims)
    rest = [d for d in range(public_dim) if d not in used]
    return np.asarray(list(dims) + rest, np.int64)


def permute_action_projections(public: dict, perm: np.ndarray) -> dict:
    """The public tree with the action projections permuted to our dim order (perm [A])."""
    out = dict(public)
    proj_in = dict(public["action_in_proj"])
    proj_in["kernel"] = np.asarray(proj_in["kernel"])[perm]  # [A, w]: rows are action dims
    out["action_in_proj"] = proj_in
    proj_out = dict(public["action_out_proj"])
    proj_out["kernel"] = np.asarray(proj_out["kernel"])[:, perm]  # [w, A]
    if "bias" in proj_out:
        proj_out["bias"] = np.asarray(proj_out["bias"])[perm]  # [A]
    out["action_out_proj"] = proj_out
    return out


def fill_fresh(model, merged: dict, init_rng: jax.Array) -> tuple[dict, list[str]]:
    """`merged` (a params tree whose absent leaves are still ``jax.ShapeDtypeStruct``s, as
    `merge_pi05_params` leaves a tree of shapes) with those leaves initialised by
    ``model.init(init_rng)``. Returns (numpy params, "/"-joined paths of the fresh leaves)."""
    flat = traverse_util.flatten_dict(merged)
    fresh = sorted(k for k, v in flat.items() if isinstance(v, jax.ShapeDtypeStruct))
    if fresh:
        # Only the fresh leaves leave the jitted init, so XLA drops the other initialisers.
        def init_fresh(rng):
            full = traverse_util.flatten_dict(model.init(rng))
            return {_join(k): full[k] for k in fresh}

        values = jax.device_get(jax.jit(init_fresh)(init_rng))
        for k in fresh:
            flat[k] = np.asarray(values[_join(k)])
    return traverse_util.unflatten_dict(flat), [_join(k) for k in fresh]
