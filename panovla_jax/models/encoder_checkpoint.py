"""Saving and loading a pretrained encoder and laying it over a model's fresh params: the
panorama encoder (`experiments.pretrain_pano`, what the `panovla` configs load frozen) and the
local-view encoder, a SigLIP or a keypoint encoder (`experiments.probe_views --save-encoder`,
`image_encoder=` in a config).

Layout of an encoder directory:
  <dir>/params         Orbax PyTree checkpoint of the encoder's params tree
  <dir>/encoder.json   variant, input size, pretraining metrics (local-view ones: "kind" "siglip" or
                       "keypoints")
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import flax.traverse_util
import jax
import numpy as np
import orbax.checkpoint as ocp

from panovla_jax.models import keypoint_encoder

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
            f"{directory} is not an encoder directory (no {META_FILE}); make one with "
            f"`python -m experiments.pretrain_pano` or `experiments.probe_views --save-encoder`"
        )
    params = ocp.StandardCheckpointer().restore(directory / "params")
    return params, json.loads((directory / META_FILE).read_text())


def _overlay_leaves(target: dict, enc: dict, directory, prefix: str, skip: str = "") -> dict:
    """target with every leaf of it (but those under ``skip``) taken from enc, each checked for
    presence and shape."""
    want = flax.traverse_util.flatten_dict(target, sep="/")
    have = flax.traverse_util.flatten_dict(enc, sep="/")
    loaded = {}
    for path, leaf in want.items():
        if skip and path.startswith(skip):
            loaded[path] = leaf
            continue
        if path not in have:
            raise ValueError(f"{directory}: {prefix}/{path} missing from the checkpoint")
        if tuple(have[path].shape) != tuple(leaf.shape):
            raise ValueError(
                f"{directory}: {prefix}/{path}: checkpoint {tuple(have[path].shape)} vs "
                f"model {tuple(leaf.shape)}"
            )
        loaded[path] = np.asarray(have[path], dtype=leaf.dtype)
    return flax.traverse_util.unflatten_dict(loaded, sep="/")


def overlay_pano(model_params: dict, directory: str | os.PathLike, variant: str) -> dict:
    """Replace model_params["pano_encoder"] by the pretrained one, checking every leaf."""
    if "pano_encoder" not in model_params:
        raise ValueError("this model has no panorama encoder (only method 'panovla' does)")
    enc, meta = load(directory)
    if meta.get("variant") != variant:
        raise ValueError(
            f"{directory}: encoder variant {meta.get('variant')!r} but the model uses {variant!r}"
        )
    out = dict(model_params)
    out["pano_encoder"] = _overlay_leaves(
        model_params["pano_encoder"], enc, directory, "pano_encoder"
    )
    return out


def image_encoder_kind(variant: str) -> str:
    """The ``kind`` an encoder.json of a local-view encoder of ``variant`` records."""
    return "keypoints" if keypoint_encoder.is_variant(variant) else "siglip"


def overlay_image(model_params: dict, directory: str | os.PathLike, variant: str) -> dict:
    """Replace the local-view encoder (model_params["PaliGemma"]["img"], a SigLIP or a keypoint
    encoder) by a pretrained one, all but its head: the head projects to this model's VLM width
    and stays fresh."""
    enc, meta = load(directory)
    kind = image_encoder_kind(variant)
    if meta.get("kind") != kind or meta.get("variant") != variant:
        raise ValueError(
            f"{directory}: a {meta.get('kind', 'pano')!r} encoder of variant "
            f"{meta.get('variant')!r}, but the model's local views use "
            f"{'SigLIP' if kind == 'siglip' else 'a keypoint encoder'} {variant!r}"
        )
    img = model_params["PaliGemma"]["img"]
    out = dict(model_params)
    out["PaliGemma"] = dict(model_params["PaliGemma"])
    out["PaliGemma"]["img"] = _overlay_leaves(img, enc, directory, "PaliGemma/img", skip="head/")
    return out
