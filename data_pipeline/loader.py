"""The training loader: a grain pipeline from a dataset root to model batches.

Pipeline (grain ``MapDataset``, so every position is addressable and resumable):

    FrameSource (random access over all shards)
      → [frame repeats]                   optional: each episode's first frames, and those
                                          around each gripper close, several times
      → shuffle(seed)                     global permutation, a different one each epoch
      → [shard_index::shard_count]        this JAX process's slice of every epoch
      → repeat(num_epochs)
      → map / random_map(InputTransform)  decode, chunk, relative, normalise, pad, resize, augment
      → batch(batch_size)
      → to_iter_dataset → mp_prefetch(num_workers)

Batching happens before the workers, so each worker produces whole batches and the stream is the
same for any ``num_workers``; augmentation randomness is derived by grain from (seed, position),
so a restored iterator reproduces the uninterrupted stream exactly.

Batch structure (B = batch_size, h = action_horizon, D = model_action_dim, L = prompt length)::

    {"observation": {"images": {cam: float32 [B, 224, 224, 3] in [-1, 1]},
                     "image_masks": {cam: bool [B]},
                     "pano": float32 [B, H, 2H, 3] in [-1, 1], "pano_mask": bool [B],
                     "state": float32 [B, D],
                     "tokenized_prompt": int32 [B, L], "tokenized_prompt_mask": bool [B, L]},
     "actions": float32 [B, h, D], "action_mask": bool [B, h]}

(the prompt keys are present when a tokenizer is given; "ids" when include_ids is set).
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import grain
import numpy as np

from data_pipeline import feature_cache
from data_pipeline.feature_cache import FeatureCache
from data_pipeline.manifest import MANIFEST_NAME, NORM_STATS_NAME, DatasetError
from data_pipeline.reader import Dataset
from data_pipeline.records import decode_image
from data_pipeline.transforms import (
    PRIVILEGED_EXTRA,
    AugmentConfig,
    InputTransform,
    NormStats,
    Tokenizer,
    chunk_actions,
    decode_reduction,
    load_norm_stats,
    load_prompt_tokenizer,
)
from panovla_jax import embodiment

TOKENIZER_NAME = "tokenizer.model"  # default SentencePiece model file beside a dataset


class FrameSource:
    """grain random-access source: global record index → raw sample with its action chunk.

    Raw sample: "images" {camera: [h, w, 3] uint8}, "pano" [H, W, 3] uint8, "pano_mask" bool
    (False: the dataset has no panorama), "state" [17],
    "actions" [horizon, 17] absolute (padded past the episode end), "action_mask" [horizon],
    "instruction" str, "index" (global record index), "episode_index", "frame_index".
    """

    def __init__(
        self,
        root: str | os.PathLike,
        action_horizon: int,
        image_size: tuple[int, int] | None = None,  # model sizes, to decode JPEGs no larger
        pano_size: tuple[int, int] | None = None,  # than needed (None: full size)
        privileged: bool = False,  # add "privileged" from the PRIVILEGED_EXTRA extra
        pano_target: bool = False,  # add "pano_target" from the same extra
        features: FeatureCache | None = None,  # cached fields in place of the pixels they encode
    ):
        self._dataset = Dataset(root)
        self._features = features
        if features is not None and features.num_frames != self._dataset.num_frames:
            raise DatasetError(
                f"{features.directory}: a feature cache of {features.num_frames} frames, "
                f"{root} has {self._dataset.num_frames}"
            )
        self._privileged = privileged
        self._pano_target = pano_target
        wanted = [n for n, on in [("data.privileged_state", privileged),
                                  ("model.pano_aux_dim", pano_target)] if on]  # fmt: skip
        if wanted and PRIVILEGED_EXTRA not in self._dataset.features.get("extras", {}):
            raise ValueError(
                f"{root}: no {PRIVILEGED_EXTRA!r} extra in this dataset (collect it again with "
                f"experiments.collect) but {' and '.join(wanted)} is set"
            )
        self._horizon = action_horizon
        self._episodes = self._dataset.episodes
        self._reduce = _decode_reductions(self._dataset, image_size, pano_size)

    @property
    def episodes(self) -> list[dict]:
        """The dataset's episodes ("start", "length", ...), in record order."""
        return self._episodes

    def actions(self) -> np.ndarray:
        """Every frame's absolute action [N, 17], in record order (no image is decoded)."""
        return self._dataset.lowdim()["action"]

    def __len__(self) -> int:
        return self._dataset.num_frames

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        cached = {} if self._features is None else self._features.frame(index)
        if cached:
            # The cache stands in for the local views; the panorama is decoded only if needed.
            fr = self._dataset.frame(index, decode_images=False)
            fr["images"] = {}
            if "pano_cells" in cached:
                fr["pano"] = None
            else:
                fr["pano"] = decode_image(fr["pano"], self._reduce.get("pano", 1))
        else:
            fr = self._dataset.frame(index, reduce=self._reduce)
        ep = self._episodes[fr["episode_index"]]
        low = self._dataset.lowdim()
        episode_actions = low["action"][ep["start"] : ep["start"] + ep["length"]]
        actions, valid = chunk_actions(episode_actions, fr["frame_index"], self._horizon)
        out = {
            "images": fr["images"],
            "pano": fr["pano"],
            "pano_mask": self._dataset.has_pano,
            "state": fr["state"],
            "actions": actions,
            "action_mask": valid,
            "instruction": ep["instruction"],
            "index": index,
            "episode_index": fr["episode_index"],
            "frame_index": fr["frame_index"],
        }
        out.update(cached)
        if self._privileged:
            out["privileged"] = fr["extras"][PRIVILEGED_EXTRA]
        if self._pano_target:
            out["pano_target"] = fr["extras"][PRIVILEGED_EXTRA]
        return out

    def __repr__(self) -> str:  # grain prints sources in its debug output
        return f"FrameSource({self._dataset.root}, horizon={self._horizon})"


def early_frame_indices(episodes: list[dict], frames: int) -> np.ndarray:
    """Global record indices of each episode's first ``frames`` frames, [<= E * frames]."""
    return np.asarray(
        [ep["start"] + i for ep in episodes for i in range(min(frames, ep["length"]))], np.int64
    )


def close_frame_indices(episodes: list[dict], actions: np.ndarray, half: int) -> np.ndarray:
    """Global record indices of the frames within ``half`` of a gripper closing, [n].

    actions: [N, 17] absolute, all frames in record order. A close is a frame whose command for
    either gripper is closed (>= 0.5) where the frame before it was open; the window is
    [close - half, close + half], cut to its episode. Each frame is listed once.
    """
    grip = np.asarray(actions)[:, embodiment.ACTION.gripper] >= 0.5  # [N, 2]
    picked = np.zeros(len(grip), bool)
    for ep in episodes:
        a, n = ep["start"], ep["length"]
        g = grip[a : a + n]
        closes = np.nonzero((g[1:] & ~g[:-1]).any(axis=1))[0] + 1  # frame within the episode
        for c in closes:
            picked[a + max(0, c - half) : a + min(n, c + half + 1)] = True
    return np.nonzero(picked)[0].astype(np.int64)


class RepeatFrames:
    """A FrameSource in which chosen frames each appear ``repeat`` times per epoch.

    Why: a policy's few decisive frames are a small share of a uniform sample. Move Pen's turn
    is each episode's first frames (after them the state's heading gives the answer away), and
    its grasp is the frames around the gripper's close (a policy whose descent lags its close
    grasps the air). Index i < len(source) is source frame i; the rest are the repeats, in a
    fixed order (the shuffle after this mixes them). ``selections``: (name, global indices,
    repeat) triples; a frame in two selections gets both repeats.
    """

    def __init__(self, source: FrameSource, selections: list[tuple[str, np.ndarray, int]]):
        extra = []
        for name, index, repeat in selections:
            if repeat < 2 or len(index) == 0:
                raise ValueError(
                    f"{name} frames need at least one frame and repeat >= 2, got "
                    f"{len(index)} frame(s) and repeat {repeat}"
                )
            extra.append(np.repeat(np.asarray(index, np.int64), repeat - 1))
        self._source = source
        self._index = np.concatenate([np.arange(len(source), dtype=np.int64), *extra])

    @property
    def episodes(self) -> list[dict]:
        return self._source.episodes

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, index: int) -> dict:
        return self._source[int(self._index[int(index)])]

    def __repr__(self) -> str:
        return f"RepeatFrames({self._source!r}, {len(self)} records)"


def _decode_reductions(ds: Dataset, image_size, pano_size) -> dict[str, int]:
    """Per view, the smallest JPEG decode scale that the model resolution still allows."""
    out = {}
    if ds.manifest["image_format"] != "jpeg" or ds.features is None:
        return out
    if image_size is not None:
        for cam, spec in ds.features["images"].items():
            out[cam] = decode_reduction(tuple(spec["shape"][:2]), image_size, keep_aspect=True)
    if pano_size is not None:
        shape = tuple(ds.features["pano"]["shape"][:2])
        out["pano"] = decode_reduction(shape, pano_size, keep_aspect=False)
    return out


class _Apply(grain.transforms.Map):
    def __init__(self, transform: InputTransform, include_ids: bool):
        self._transform = transform
        self._include_ids = include_ids

    def map(self, raw: dict) -> dict:
        return _with_ids(self._transform(raw), raw, self._include_ids)


class _ApplyRandom(grain.transforms.RandomMap):
    def __init__(self, transform: InputTransform, include_ids: bool):
        self._transform = transform
        self._include_ids = include_ids

    def random_map(self, raw: dict, rng: np.random.Generator) -> dict:
        return _with_ids(self._transform(raw, rng), raw, self._include_ids)


def _with_ids(sample: dict, raw: dict, include_ids: bool) -> dict:
    if include_ids:
        sample["ids"] = {
            "index": np.int64(raw["index"]),
            "episode_index": np.int64(raw["episode_index"]),
            "frame_index": np.int64(raw["frame_index"]),
        }
    return sample


# The environment grain's worker processes start with. They decode and transform on the host
# and never need an accelerator; a spawned worker that imports JAX with the parent's platforms
# would initialise the GPU and claim the parent's memory fraction: with three runs sharing a
# card, their workers ran out of its memory and stopped the run (2026-12-24, H200).
WORKER_ENV = {"JAX_PLATFORMS": "cpu"}


@contextlib.contextmanager
def _worker_environment():
    """os.environ with WORKER_ENV while the iterator may start workers (they inherit it at
    spawn), restored afterwards: the parent's JAX read its own platforms at import."""
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class Loader:
    """An iterator of batches whose position checkpoints as JSON bytes."""

    def __init__(self, iter_dataset: grain.IterDataset, description: dict):
        self._iter = iter(iter_dataset)
        self.description = description  # what the stream is; checked on set_state
        # Workers start at the first batch and again after set_state.
        self._workers_may_start = description.get("num_workers", 0) > 0

    def __iter__(self) -> Loader:
        return self

    def __next__(self) -> dict:
        if not self._workers_may_start:
            return next(self._iter)
        with _worker_environment():
            batch = next(self._iter)
        self._workers_may_start = False
        return batch

    def get_state(self) -> bytes:
        """JSON bytes of the position (grain's iterator state) and the pipeline description."""
        return json.dumps({"pipeline": self.description, "grain": self._iter.get_state()}).encode()

    def set_state(self, state: bytes) -> None:
        """Continue from a position saved by :meth:`get_state` of an identical pipeline."""
        obj = json.loads(state)
        if obj["pipeline"] != self.description:
            diff = {
                k: (obj["pipeline"].get(k), v)
                for k, v in self.description.items()
                if obj["pipeline"].get(k) != v
            }
            raise ValueError(f"loader state is for a different pipeline (saved, now): {diff}")
        self._iter.set_state(obj["grain"])
        self._workers_may_start = self.description.get("num_workers", 0) > 0

    def close(self) -> None:
        close = getattr(self._iter, "close", None)
        if close is not None:
            close()


def _let_grain_read_its_flags() -> None:
    """With a jaxlib that supports subprocess profiling (0.11+), grain 0.2.18 reads an Abseil
    flag when it starts its workers, and Abseil raises UnparsedFlagAccessError in a program
    that never parsed flags (ours use argparse; grain issue 1355, fixed after 0.2.18). Marking
    the flags parsed keeps every flag at its declared default, which is what grain reads then."""
    from absl import flags

    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()


def make_loader(
    dataset_root: str | os.PathLike,
    *,
    batch_size: int,
    seed: int,
    norm_stats: dict[str, NormStats] | str | os.PathLike | None = None,
    image_size: tuple[int, int] = (224, 224),
    pano_size: tuple[int, int] = (224, 448),
    action_horizon: int = 32,
    model_action_dim: int = 32,
    tokenizer: Tokenizer | None = None,
    augment: bool = False,
    num_workers: int = 0,
    num_threads: int = 2,
    shard_index: int | None = None,
    shard_count: int | None = None,
    num_epochs: int | None = None,
    include_ids: bool = False,
    privileged: bool = False,
    early_frames: int = 0,
    early_repeat: int = 1,
    close_frames: int = 0,
    close_repeat: int = 1,
    pano_target: bool = False,
    hidden_state: tuple[str, ...] = (),
    privileged_scale: float = 1.0,
    hidden_cameras: tuple[str, ...] = (),
    features: FeatureCache | None = None,
) -> Loader:
    """Batches of one JAX process's shard of a dataset (see the module docstring).

    norm_stats: the stats dict, a path to a norm_stats.json, or None for
    DATASET/norm_stats.json. shard_index/shard_count default to jax.process_index() /
    jax.process_count(). num_epochs None repeats forever; a finite count ends the iterator
    (the last partial batch is dropped). num_threads: threads per process preparing batches.
    include_ids adds batch["ids"] = {"index", "episode_index", "frame_index"}: int64 [B], for
    bookkeeping (evaluation, debugging); the model ignores it. privileged feeds each frame's
    PRIVILEGED_EXTRA into the state's padding (the learning diagnostic; simulated data only).
    early_frames/early_repeat: each episode's first early_frames frames appear early_repeat
    times per epoch (`RepeatFrames`; 0 / 1: every frame once). close_frames/close_repeat: the
    frames within close_frames of each gripper close (`close_frame_indices`) appear
    close_repeat times. pano_target adds
    batch["pano_target"] = the same extra [B, p] (ModelConfig.pano_aux_dim's target).
    hidden_state: state dim names the model never sees (InputTransform.hidden_state).
    privileged_scale: metres per input unit of the privileged positions.
    hidden_cameras: local camera names the model never sees (InputTransform.hidden_cameras).
    features: a feature cache of this dataset (data_pipeline.feature_cache): the observations
    carry its fields ("view_detections", "pano_cells") instead of the images (the pano) they
    were computed from, whose masks the cache keeps. Not with augment (an augmented image is
    not the one cached).
    """
    root = Path(dataset_root)
    if features is not None and augment:
        raise ValueError("a feature cache holds unaugmented frames; it cannot serve augment=True")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not 0 <= seed < 2**32:
        raise ValueError(f"seed must be in [0, 2**32), got {seed}")
    if num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {num_workers}")
    if shard_index is None or shard_count is None:
        import jax

        shard_index = jax.process_index() if shard_index is None else shard_index
        shard_count = jax.process_count() if shard_count is None else shard_count
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index {shard_index} not in [0, shard_count={shard_count})")
    if norm_stats is None or isinstance(norm_stats, str | os.PathLike):
        norm_stats = load_norm_stats(norm_stats or root / NORM_STATS_NAME)

    transform = InputTransform(
        norm_stats=norm_stats,
        image_size=tuple(image_size),
        pano_size=tuple(pano_size),
        model_action_dim=model_action_dim,
        tokenizer=tokenizer,
        augment=AugmentConfig() if augment else None,
        hidden_state=tuple(hidden_state),
        privileged_scale=privileged_scale,
        hidden_cameras=tuple(hidden_cameras),
    )
    source = FrameSource(
        root,
        action_horizon,
        transform.image_size,
        transform.pano_size,
        privileged=privileged,
        pano_target=pano_target,
        features=features,
    )
    selections = []
    if early_frames > 0 and early_repeat > 1:
        selections.append(
            ("early", early_frame_indices(source.episodes, early_frames), early_repeat)
        )
    if close_frames > 0 and close_repeat > 1:
        index = close_frame_indices(source.episodes, source.actions(), close_frames)
        selections.append(("close", index, close_repeat))
    if selections:
        source = RepeatFrames(source, selections)
    if len(source) < shard_count:
        raise ValueError(f"{root}: {len(source)} frames cannot be split over {shard_count} shards")
    ds = grain.MapDataset.source(source).shuffle(seed=seed)[shard_index::shard_count]
    ds = ds.repeat(num_epochs)
    if augment:
        ds = ds.random_map(_ApplyRandom(transform, include_ids), seed=seed)
    else:
        ds = ds.map(_Apply(transform, include_ids))
    ds = ds.batch(batch_size, drop_remainder=True)
    it = ds.to_iter_dataset(
        grain.ReadOptions(num_threads=num_threads, prefetch_buffer_size=max(1, num_threads) * 2)
    )
    if num_workers > 0:
        _let_grain_read_its_flags()
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
    description = {
        "dataset_frames": len(source),
        "batch_size": batch_size,
        "seed": seed,
        "shard_index": shard_index,
        "shard_count": shard_count,
        "num_epochs": num_epochs,
        "action_horizon": action_horizon,
        "augment": augment,
        "num_workers": num_workers,
        "early_frames": early_frames,
        "early_repeat": early_repeat,
        **({"close_frames": close_frames, "close_repeat": close_repeat} if close_frames else {}),
    }
    return Loader(it, description)


# Methods whose model takes no panorama input; every other method needs one.
PANO_FREE_METHODS = ("pi05",)


def require_panorama(dataset: Dataset, method: str) -> None:
    """DatasetError when ``method`` needs a panorama that ``dataset`` does not have."""
    if method not in PANO_FREE_METHODS and not dataset.has_pano:
        raise DatasetError(
            f"{dataset.root}: has no 360° panorama (imported without one), and method "
            f"{method!r} needs it; train {' or '.join(PANO_FREE_METHODS)} on it, or import a "
            "dataset with a panorama camera (LeRobotMapping.pano)"
        )


def check_dataset_root(path: str | os.PathLike) -> Path:
    """The dataset root a training config names, or :class:`DatasetError` saying what is wrong
    (unset, missing, a file, no manifest, no frames) and what to pass instead."""
    if not str(path):
        raise DatasetError(
            "data.dataset is empty: set data.dataset= to a dataset root (the folder holding "
            "manifest.json, from experiments.collect or data_pipeline.lerobot_io)"
        )
    root = Path(path)
    if not root.exists():
        raise DatasetError(f"{root}: no such dataset; set data.dataset= to a dataset root")
    if not root.is_dir():
        raise DatasetError(
            f"{root}: a file, not a dataset; data.dataset= must be the folder holding "
            f"{MANIFEST_NAME}"
        )
    if not (root / MANIFEST_NAME).is_file():
        raise DatasetError(
            f"{root}: holds no {MANIFEST_NAME}, so it is not a dataset (collect one with "
            "experiments.collect, or import one with data_pipeline.lerobot_io)"
        )
    ds = Dataset(root)  # a corrupt manifest or shard list is a DatasetError naming the file
    if ds.num_frames == 0:
        raise DatasetError(f"{root}: the dataset has no episodes; collect some first")
    return root


def feature_cache_for_training(cfg, spec: dict, encode, *, progress: bool = True) -> FeatureCache:
    """The feature cache of a training config (``cfg.data.feature_cache``; the trainer's
    ``feature_plan()`` gives spec and encode), built first from the dataset's frames as the
    loader transforms them (no augmentation) if this spec has none yet."""
    data, model = cfg.data, cfg.model
    root = check_dataset_root(data.dataset)
    stats_path = Path(data.norm_stats) if data.norm_stats else root / NORM_STATS_NAME
    transform = InputTransform(
        norm_stats=load_norm_stats(stats_path),
        image_size=tuple(model.image_size),
        pano_size=tuple(model.pano_size),
        model_action_dim=model.action_dim,
        hidden_cameras=tuple(getattr(data, "hidden_cameras", ())),
    )

    def frames():
        source = FrameSource(root, model.action_horizon, transform.image_size, transform.pano_size)
        return len(source), (transform(source[i]) for i in range(len(source)))

    return feature_cache.open_or_build(
        data.feature_cache, root, spec, frames, encode, progress=progress
    )


def loader_for_training(
    cfg, local_batch_size: int, features: FeatureCache | None = None
) -> tuple[Loader, dict[str, NormStats]]:
    """The loader of a training config for this JAX process, and the norm stats it uses.

    Every problem with the data (dataset, norm stats, tokenizer, a corrupt file) is a
    :class:`~data_pipeline.manifest.DatasetError` naming the path and what to do: the one type
    a CLI catches and prints.

    Reads ``cfg.data`` (dataset, norm_stats, tokenizer, num_workers, augment, and
    early_frames / early_repeat, close_frames / close_repeat where it has them), ``cfg.model``
    (image_size, pano_size, action_horizon, action_dim, max_token_len) and ``cfg.seed``.
    Empty paths default to ``<dataset>/norm_stats.json`` and ``<dataset>/tokenizer.model``.
    ``features``: the run's feature cache (:func:`feature_cache_for_training`).
    """
    data, model = cfg.data, cfg.model
    root = check_dataset_root(data.dataset)
    method = getattr(model, "method", None)
    if method is not None:
        require_panorama(Dataset(root), method)
    aux_dim = getattr(model, "pano_aux_dim", 0)
    if aux_dim:
        extra = Dataset(root).features.get("extras", {}).get(PRIVILEGED_EXTRA)
        if extra is None:
            raise DatasetError(
                f"{root}: model.pano_aux_dim={aux_dim} needs the {PRIVILEGED_EXTRA!r} extra, "
                "which this dataset lacks (simulated data from experiments.collect has it)"
            )
        if int(np.prod(extra["shape"])) != aux_dim:
            raise DatasetError(
                f"{root}: the {PRIVILEGED_EXTRA!r} extra has {int(np.prod(extra['shape']))} "
                f"values per frame, model.pano_aux_dim is {aux_dim}"
            )
    stats_path = Path(data.norm_stats) if data.norm_stats else root / NORM_STATS_NAME
    try:
        norm_stats = load_norm_stats(stats_path)
    except FileNotFoundError:
        raise DatasetError(
            f"{stats_path}: no norm stats; run `python -m data_pipeline.stats {root}` first"
            + ("" if not data.norm_stats else " or fix data.norm_stats=")
        ) from None
    except ValueError as e:
        raise DatasetError(
            f"{e}; rerun `python -m data_pipeline.stats {root}` (or pass data.norm_stats=)"
        ) from None
    tokenizer_path = Path(data.tokenizer) if data.tokenizer else root / TOKENIZER_NAME
    if not tokenizer_path.is_file():
        raise DatasetError(
            f"{tokenizer_path}: no prompt tokenizer; pass data.tokenizer=FILE (a SentencePiece "
            "model)"
        )
    loader = make_loader(
        root,
        batch_size=local_batch_size,
        seed=cfg.seed,
        norm_stats=norm_stats,
        image_size=tuple(model.image_size),
        pano_size=tuple(model.pano_size),
        action_horizon=model.action_horizon,
        model_action_dim=model.action_dim,
        tokenizer=load_prompt_tokenizer(
            tokenizer_path, model.max_token_len, with_state=getattr(model, "prompt_state", True)
        ),
        augment=data.augment,
        num_workers=data.num_workers,
        privileged=data.privileged_state,
        early_frames=getattr(data, "early_frames", 0),
        early_repeat=getattr(data, "early_repeat", 1),
        close_frames=getattr(data, "close_frames", 0),
        close_repeat=getattr(data, "close_repeat", 1),
        pano_target=aux_dim > 0,
        hidden_state=tuple(getattr(data, "hidden_state", ())),
        privileged_scale=getattr(data, "privileged_scale", 1.0),
        hidden_cameras=tuple(getattr(data, "hidden_cameras", ())),
        features=features,
    )
    return loader, norm_stats
