"""Saving and loading a pretrained panorama encoder (what the `panovla` configs load frozen).

Layout of an encoder directory:
  <dir>/params         Orbax PyTree checkpoint of the encoder's params tree
  <dir>/encoder.json   variant, ERP size, segmentation classes, pretraining metrics
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import flax.traverse_util
import jax
import numpy as np
import orbax.checkpoint as ocp

META_FILE = "encoder.json"


def save(directory: str | os.PathLike, params: dict, meta: dict) -> None:
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(directory / "params", jax.device_get(params), force=True)
    ckptr.wait_until_finished()
    tmp = directory / (META_FILE + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2))
    tmp.rename(directory / META_FILE)


def load(directory: str | os.PathLike) -> tuple[dict, dict]:
    directory = Path(directory).absolute()
    if not (directory / META_FILE).exists():
        raise FileNotFoundError(
            f"{directory} is not a panorama-encoder directory (no {META_FILE}); "
            f"make one with `python -m experiments.pretrain_pano`"
        )
    params = ocp.StandardCheckpointer().restore(directory / "params")
    return params, json.loads((directory / META_FILE).read_text())


def overlay(model_params: dict, directory: str | os.PathLike, variant: str) -> dict:
    """Replace model_params["pano_encoder"] by the pretrained one, checking every leaf."""
    if "pano_encoder" not in model_params:
        raise ValueError("this model has no panorama encoder (only method 'panovla' does)")
    enc, meta = load(directory)
    if meta.get("variant") != variant:
        raise ValueError(
            f"{directory}: encoder variant {meta.get('variant')!r} but the model uses {variant!r}"
        )
    want = flax.traverse_util.flatten_dict(model_params["pano_encoder"], sep="/")
    have = flax.traverse_util.flatten_dict(enc, sep="/")
    for path, leaf in want.items():
        if path not in have:
            raise ValueError(f"{directory}: pano_encoder/{path} missing from the checkpoint")
        if tuple(have[path].shape) != tuple(leaf.shape):
            raise ValueError(
                f"{directory}: pano_encoder/{path}: checkpoint {tuple(have[path].shape)} vs "
                f"model {tuple(leaf.shape)}"
            )
    loaded = {p: np.asarray(have[p], dtype=want[p].dtype) for p in want}
    out = dict(model_params)
    out["pano_encoder"] = flax.traverse_util.unflatten_dict(loaded, sep="/")
    return out
