"""The dataset manifest: what a dataset root holds, written atomically beside its shards.

A dataset root contains ``manifest.json``, ArrayRecord shards ``shard-NNNNN.array_record`` (one
record per frame, see :mod:`data_pipeline.records`), and per shard a ``shard-NNNNN.lowdim.npz``
holding that shard's state/action/timestamp/episode/frame arrays, so that action chunks and
statistics need not touch the image bytes. Records are numbered globally in shard order.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from data_pipeline.records import DEFAULT_JPEG_CHROMA
from data_pipeline.schema import Episode, EpisodeError
from panovla_jax import embodiment

MANIFEST_NAME = "manifest.json"
NORM_STATS_NAME = "norm_stats.json"
FORMAT = "panovla-arrayrecord"
VERSION = 1
# Keys every manifest must have; a file missing any of them is not one of ours.
_REQUIRED = (
    "format",
    "version",
    "fps",
    "features",
    "image_format",
    "num_episodes",
    "num_frames",
    "shards",
    "episodes",
)


class DatasetError(RuntimeError):
    """A dataset's files are missing, inconsistent or corrupted; names the file (and record)."""


def shard_names(number: int) -> tuple[str, str]:
    """File names of shard ``number``: (records, low-dim sidecar)."""
    return f"shard-{number:05d}.array_record", f"shard-{number:05d}.lowdim.npz"


# The chroma sampling of a manifest without "jpeg_chroma": every dataset written before the
# writer took the option used libjpeg's default.
LEGACY_JPEG_CHROMA = "420"


def jpeg_chroma(manifest: dict) -> str:
    """The JPEG chroma sampling a dataset's frames were stored with (records.JPEG_CHROMAS)."""
    return manifest.get("jpeg_chroma", LEGACY_JPEG_CHROMA)


def new_manifest(
    image_format: str, jpeg_quality: int, jpeg_chroma: str = DEFAULT_JPEG_CHROMA
) -> dict:
    return {
        "format": FORMAT,
        "version": VERSION,
        "fps": embodiment.CONTROL_HZ,
        "features": None,  # fixed by the first episode
        "image_format": image_format,
        "jpeg_quality": int(jpeg_quality),
        "jpeg_chroma": jpeg_chroma,
        "num_episodes": 0,
        "num_frames": 0,
        "shards": [],  # [{"file", "lowdim", "num_records"}]
        "episodes": [],  # see episode_entry
    }


def features_of(ep: Episode, image_format: str) -> dict:
    """Per-frame feature description of an episode: shapes/dtypes without the time axis."""
    return {
        "images": {
            cam: {
                "shape": list(ep.images[cam].shape[1:]),
                "dtype": "uint8",
                "encoding": image_format,
            }
            for cam in embodiment.LOCAL_CAMERAS
            if cam in ep.images
        },
        "pano": {
            "shape": list(ep.pano.shape[1:]),
            "dtype": "uint8",
            "encoding": image_format,
            "present": bool(ep.has_pano),  # False: a masked placeholder (no 360° camera)
        },
        "state": {
            "shape": [embodiment.STATE_DIM],
            "dtype": "float32",
            "names": list(embodiment.STATE.names),
        },
        "action": {
            "shape": [embodiment.ACTION_DIM],
            "dtype": "float32",
            "names": list(embodiment.ACTION.names),
            "absolute": True,
        },
        "timestamp": {"shape": [], "dtype": "float64"},
        "extras": {
            name: {"shape": list(arr.shape[1:]), "dtype": arr.dtype.str}
            for name, arr in sorted(ep.extras.items())
        },
    }


def check_features(ep: Episode, features: dict, image_format: str, episode_index: int) -> None:
    """Raise EpisodeError if a valid episode does not fit the dataset's features."""
    mine = features_of(ep, image_format)
    where = f"episode {episode_index}"
    if set(mine["images"]) != set(features["images"]):
        raise EpisodeError(
            f"{where}, field 'images': cameras {sorted(mine['images'])} differ from the "
            f"dataset's {sorted(features['images'])}"
        )
    for cam, spec in features["images"].items():
        if mine["images"][cam]["shape"] != spec["shape"]:
            raise EpisodeError(
                f"{where}, field 'images[{cam!r}]': frame shape {mine['images'][cam]['shape']} "
                f"differs from the dataset's {spec['shape']}"
            )
    if mine["pano"]["present"] != features["pano"].get("present", True):
        have = "has a panorama" if mine["pano"]["present"] else "has no panorama"
        raise EpisodeError(
            f"{where}, field 'has_pano': the episode {have}, the dataset's episodes "
            f"{'do' if features['pano'].get('present', True) else 'do not'}"
        )
    if mine["pano"]["shape"] != features["pano"]["shape"]:
        raise EpisodeError(
            f"{where}, field 'pano': frame shape {mine['pano']['shape']} differs from the "
            f"dataset's {features['pano']['shape']}"
        )
    if mine["extras"] != features["extras"]:
        raise EpisodeError(
            f"{where}, field 'extras': {mine['extras']} differ from the dataset's "
            f"{features['extras']}"
        )


def episode_entry(ep: Episode, index: int, start: int) -> dict:
    return {
        "index": index,
        "start": start,  # global record index of frame 0
        "length": ep.num_frames,
        "task": ep.task,
        "instruction": ep.instruction,
        "spatial_setting": ep.spatial_setting,
        "stages": list(ep.stages),
        "stage_frames": [int(f) for f in ep.stage_frames],
    }


def read_manifest(root: str | os.PathLike) -> dict:
    """Load and sanity-check ``root/manifest.json``; raises DatasetError naming the problem."""
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        raise DatasetError(f"{path}: no manifest; is {root} a dataset root?")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e
    missing = [k for k in _REQUIRED if k not in manifest]
    if missing:
        raise DatasetError(f"{path}: missing keys {missing}")
    if manifest["format"] != FORMAT or manifest["version"] != VERSION:
        raise DatasetError(
            f"{path}: format {manifest['format']!r} version {manifest['version']} is not "
            f"{FORMAT!r} version {VERSION}"
        )
    shard_total = sum(int(s["num_records"]) for s in manifest["shards"])
    if shard_total != manifest["num_frames"]:
        raise DatasetError(
            f"{path}: shards list {shard_total} records but num_frames is {manifest['num_frames']}"
        )
    if len(manifest["episodes"]) != manifest["num_episodes"]:
        raise DatasetError(
            f"{path}: {len(manifest['episodes'])} episode entries but num_episodes is "
            f"{manifest['num_episodes']}"
        )
    expected_start = 0
    for ep in manifest["episodes"]:
        if ep["start"] != expected_start:
            raise DatasetError(
                f"{path}: episode {ep['index']} starts at record {ep['start']}, expected "
                f"{expected_start}"
            )
        expected_start += ep["length"]
    if expected_start != manifest["num_frames"]:
        raise DatasetError(
            f"{path}: episodes cover {expected_start} records but num_frames is "
            f"{manifest['num_frames']}"
        )
    return manifest


def write_json_atomic(path: Path, obj) -> None:
    """Write JSON to a temp file beside ``path`` and rename it over, so readers never see half."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_npz_atomic(path: Path, **arrays: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
