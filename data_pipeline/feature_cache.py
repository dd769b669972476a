"""Frozen encoders' outputs computed once per frame: a feature cache beside a dataset.

A frozen local-view encoder (``frozen=siglip_body``) or panorama encoder (``pano_encoder``)
answers the same for a frame at every step, yet on a CPU its forward pass is a large part of
the step: the kp recipe's convolutions over three 56² views, the panorama encoder over a 64×128
ERP (experiments/RESULTS.md, point 3). With ``data.feature_cache=DIR`` the trainer computes
what the model can take in their place (:meth:`PanoVLAModel.cacheable_features`: the keypoint
detections of the local views, the panorama cells the token adapter pools) for every frame of
the dataset, once, and the loader hands those to the model instead of pixels: no image is
decoded or encoded during training, and the model sees the same tokens (tests).

Layout (``DIR/<key>/``, key = the first 16 hex digits of :func:`cache_key`)::

    cache.json               what it was computed from (dataset, sizes, fields, parameter digest)
    <field>.npy              float32 [N, ...] per global record index (N frames, record order)
    view_masks.npy           bool [N, n_cam] which local views the frame had (LOCAL_CAMERAS order)

The values are computed from the frozen parameters a fresh start holds (the model's init
with the pretrained encoders laid over, ``Trainer.initial_params``): what a resumed run also
holds, as frozen parameters never change. Inference (policies, serving, the closed loop)
reads pixels and computes the same values itself.

The key covers the dataset's manifest, the model input sizes, the hidden cameras, the fields
and the bytes of every parameter the fields are computed from, so a changed encoder, dataset or
size gets a cache of its own rather than a stale one. A cache is written under a temporary name
and renamed whole: a killed build leaves nothing that a later run would read.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from data_pipeline.manifest import MANIFEST_NAME, DatasetError
from panovla_jax import embodiment

CACHE_FILE = "cache.json"
MASKS_FILE = "view_masks.npy"
FIELDS = ("view_detections", "pano_cells")  # Observation fields a cache may hold


class FeatureCache:
    """Read side: the cached fields of one dataset, memory-mapped (shared by loader workers)."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        try:
            self.meta = json.loads((self.directory / CACHE_FILE).read_text())
        except (OSError, ValueError) as e:
            raise DatasetError(
                f"{self.directory / CACHE_FILE}: not a readable feature cache: {e}"
            ) from None
        self.fields = tuple(self.meta["fields"])
        self.num_frames = int(self.meta["num_frames"])
        self._arrays = None  # opened lazily: a pickled cache reaches each worker without them

    def _open(self) -> dict[str, np.ndarray]:
        if self._arrays is None:
            arrays = {}
            for name in (*self.fields, "view_masks"):
                path = self.directory / f"{name}.npy"
                try:
                    arr = np.load(path, mmap_mode="r")
                except (OSError, ValueError) as e:
                    raise DatasetError(
                        f"{path}: does not read as a feature-cache array: {e}"
                    ) from None
                if arr.shape[0] != self.num_frames:
                    raise DatasetError(
                        f"{path}: {arr.shape[0]} frames, {CACHE_FILE} says {self.num_frames}"
                    )
                arrays[name] = arr
            self._arrays = arrays
        return self._arrays

    def frame(self, index: int) -> dict:
        """Global record ``index`` → {field: array, "view_masks": {camera: bool}}."""
        arrays = self._open()
        out = {f: np.asarray(arrays[f][index]) for f in self.fields}
        masks = arrays["view_masks"][index]
        out["view_masks"] = {c: bool(m) for c, m in zip(embodiment.LOCAL_CAMERAS, masks)}
        return out

    def __getstate__(self):
        return {"directory": self.directory, "meta": self.meta}

    def __setstate__(self, state):
        self.directory, self.meta = state["directory"], state["meta"]
        self.fields = tuple(self.meta["fields"])
        self.num_frames = int(self.meta["num_frames"])
        self._arrays = None


def cache_key(dataset_root: str | os.PathLike, spec: dict) -> str:
    """sha256 of the dataset's manifest bytes and ``spec`` (sizes, fields, digests: JSON)."""
    manifest = Path(dataset_root) / MANIFEST_NAME
    h = hashlib.sha256(manifest.read_bytes())
    h.update(json.dumps(spec, sort_keys=True).encode())
    return h.hexdigest()


def open_or_build(
    cache_root: str | os.PathLike,
    dataset_root: str | os.PathLike,
    spec: dict,
    frames: Callable[[], object],
    encode: Callable[[list[dict]], dict[str, np.ndarray]],
    *,
    batch_size: int = 64,
    progress: bool = True,
) -> FeatureCache:
    """The cache of ``spec`` for a dataset under ``cache_root``, built first if absent.

    spec: JSON-able, with "fields" (a subset of FIELDS) and everything the features depend on.
    frames(): (number of frames, iterator over global record order of transformed samples:
    {"observation": {"images", "image_masks", "pano", ...}}, InputTransform's output without
    augmentation). encode(samples): their fields, {field: [len(samples), ...] float32}.
    """
    fields = list(spec["fields"])
    bad = [f for f in fields if f not in FIELDS]
    if not fields or bad:
        raise ValueError(
            f"feature cache fields must be a non-empty subset of {FIELDS}, got {fields}"
        )
    key = cache_key(dataset_root, spec)[:16]
    final = Path(cache_root) / key
    if (final / CACHE_FILE).is_file():
        return FeatureCache(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{key}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        n, samples = frames()
        _write(tmp, n, samples, encode, fields, batch_size, progress, f"feature cache {key}")
        meta = {"dataset": str(Path(dataset_root).absolute()), "num_frames": n, **spec}
        (tmp / CACHE_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
        try:
            os.replace(tmp, final)
        except OSError:
            if not (final / CACHE_FILE).is_file():  # not another process's finished copy
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return FeatureCache(final)


def _write(directory, n, samples, encode, fields, batch_size, progress, desc) -> None:
    from tqdm import tqdm

    arrays, masks = {}, np.zeros((n, len(embodiment.LOCAL_CAMERAS)), bool)
    bar = tqdm(total=n, desc=desc, disable=not progress, unit="frame")
    done, pending = 0, []

    def flush():
        nonlocal done
        out = encode(pending)
        for f in fields:
            block = np.asarray(out[f], np.float32)
            if f not in arrays:
                arrays[f] = np.lib.format.open_memmap(
                    directory / f"{f}.npy", mode="w+", dtype=np.float32, shape=(n, *block.shape[1:])
                )
            arrays[f][done : done + len(pending)] = block
        for i, s in enumerate(pending):
            view = s["observation"]["image_masks"]
            masks[done + i] = [bool(view[c]) for c in embodiment.LOCAL_CAMERAS]
        done += len(pending)
        bar.update(len(pending))
        pending.clear()

    for sample in samples:
        pending.append(sample)
        if len(pending) == batch_size:
            flush()
    if pending:
        flush()
    bar.close()
    if done != n:
        raise DatasetError(f"feature cache: {done} frames encoded, the dataset has {n}")
    for a in arrays.values():
        a.flush()
    np.save(directory / MASKS_FILE, masks)
