"""Writes episodes into a dataset root as ArrayRecord shards plus a manifest.

Usage::

    with DatasetWriter("runs/data/demo", shard_size=1000) as w:
        w.add_episode(episode)

Nothing reaches the disk for an episode until it has passed :meth:`Episode.validate` and the
dataset's feature check. Each finished episode is durable at once (``durable=True``, the
default): its shard is closed and the manifest replaced atomically right after it, so a run
killed at any point (SIGKILL included) keeps every episode that finished, and the directory
opens as a dataset and takes ``append=True``. The price is that shards end at episode
boundaries (``shard_size`` is then an upper bound). With ``durable=False`` shards are filled to
``shard_size`` across episodes and the manifest is written only at :meth:`close`.

Either way a rejected episode or a crash mid-episode leaves the listed dataset as it was: new
shard files of an unfinished episode are not listed in the manifest and are ignored (reported
as ``orphans``). A directory holding shard files but no manifest (a crash before the first
episode finished, without durability) is refused with a message saying what to do.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
from array_record.python.array_record_module import ArrayRecordWriter

from data_pipeline import manifest as mf
from data_pipeline.reader import Dataset
from data_pipeline.records import (
    DEFAULT_JPEG_CHROMA,
    IMAGE_FORMATS,
    JPEG_CHROMAS,
    encode_frame,
    encode_image,
)
from data_pipeline.schema import Episode

# One record per chunk: a frame is read alone, and its JPEG bytes gain nothing from compression.
_WRITER_OPTIONS = "group_size:1,uncompressed"

log = logging.getLogger(__name__)


class DatasetWriter:
    """Context manager that adds episodes to a dataset root (created, or appended with append)."""

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        shard_size: int = 1000,  # frames (records) per shard
        image_format: str = "jpeg",  # "jpeg" or "png" (lossless)
        jpeg_quality: int = 95,  # 1..100, for image_format="jpeg"
        # records.JPEG_CHROMAS; None: the default (4:4:4) for a new dataset, an appended one's own
        jpeg_chroma: str | None = None,
        append: bool = False,  # add to an existing dataset instead of creating one
        durable: bool = True,  # commit (shard + manifest) after every finished episode
    ):
        if shard_size < 1:
            raise ValueError(f"shard_size must be >= 1 frame, got {shard_size}")
        if image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {image_format!r}")
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        if jpeg_chroma is not None and jpeg_chroma not in JPEG_CHROMAS:
            raise ValueError(f"jpeg_chroma must be one of {JPEG_CHROMAS}, got {jpeg_chroma!r}")
        self.root = Path(root)
        self._shard_size = shard_size
        manifest_path = self.root / mf.MANIFEST_NAME
        if manifest_path.exists():
            if not append:
                raise FileExistsError(
                    f"{self.root} already holds a dataset; pass append=True (collect: "
                    "--append) to add episodes, or choose a new directory"
                )
            Dataset(self.root)  # refuse to append to a dataset whose shards disagree
            self._manifest = mf.read_manifest(self.root)
            if self._manifest["image_format"] != image_format:
                raise ValueError(
                    f"{self.root} stores images as {self._manifest['image_format']!r}; "
                    f"appending with image_format={image_format!r} would mix encodings"
                )
            stored_chroma = mf.jpeg_chroma(self._manifest)
            if image_format == "jpeg" and jpeg_chroma not in (None, stored_chroma):
                raise ValueError(
                    f"{self.root} stores JPEG chroma {stored_chroma}; appending with "
                    f"jpeg_chroma={jpeg_chroma!r} would mix encodings"
                )
            self._jpeg_quality = jpeg_quality
            self._jpeg_chroma = stored_chroma
        else:
            if self.root.exists() and any(self.root.iterdir()):
                shards = sorted(p.name for p in self.root.glob("shard-*"))
                if shards:
                    raise FileExistsError(
                        f"{self.root} holds {len(shards)} shard file(s) but no manifest: a "
                        "run stopped before its first episode was committed, so nothing in it "
                        "is a dataset; delete the directory (or its shard-* files) and rerun"
                    )
                raise FileExistsError(f"{self.root} is not empty and holds no manifest")
            self.root.mkdir(parents=True, exist_ok=True)
            self._jpeg_chroma = jpeg_chroma or DEFAULT_JPEG_CHROMA
            self._manifest = mf.new_manifest(image_format, jpeg_quality, self._jpeg_chroma)
            self._jpeg_quality = jpeg_quality
        self._image_format = image_format
        self._durable = durable
        listed = {f for sh in self._manifest["shards"] for f in (sh["file"], sh["lowdim"])}
        # Shard files no manifest lists: an unfinished episode of an interrupted run.
        self.orphans = sorted(
            p.name for p in self.root.glob("shard-*") if p.name not in listed and p.is_file()
        )
        if self.orphans:
            log.warning(
                "%s: %d shard file(s) of an unfinished episode are not in the manifest and are "
                "ignored (%s ...)", self.root, len(self.orphans), self.orphans[0],
            )  # fmt: skip
        self._new_episodes: list[dict] = []
        self._new_shards: list[dict] = []
        self._next_shard_number = self._first_free_shard_number()
        self._shard: ArrayRecordWriter | None = None
        self._shard_lowdim: dict[str, list] = {}
        self._failed: BaseException | None = None
        self._closed = False

    # -- public API --------------------------------------------------------------------------

    @property
    def num_episodes(self) -> int:
        return self._manifest["num_episodes"] + len(self._new_episodes)

    @property
    def num_frames(self) -> int:
        return self._manifest["num_frames"] + sum(e["length"] for e in self._new_episodes)

    def add_episode(self, ep: Episode) -> int:
        """Validate, encode and write one episode; returns its episode index."""
        if self._closed:
            raise RuntimeError(f"DatasetWriter for {self.root} is closed")
        if self._failed is not None:
            raise RuntimeError(f"DatasetWriter for {self.root} failed earlier: {self._failed!r}")
        index = self.num_episodes
        ep.validate(index)
        features = self._manifest["features"]
        if features is None:
            features = mf.features_of(ep, self._image_format)
        else:
            mf.check_features(ep, features, self._image_format, index)
        records = self._encode(ep, index)
        start = self.num_frames
        try:
            for t, record in enumerate(records):
                self._write_record(record, ep, index, t)
        except BaseException as e:
            # Part of the episode may be on disk: stop here so no manifest ever lists it.
            self._failed = e
            self._abort_shard()
            raise
        self._manifest["features"] = features
        self._new_episodes.append(mf.episode_entry(ep, index, start))
        if self._durable:
            self._finish_shard()
            self._commit()
        return index

    def close(self) -> None:
        """Finish the open shard and replace the manifest (a no-op if nothing was added)."""
        if self._closed:
            return
        self._closed = True
        if self._failed is not None:
            return
        self._finish_shard()
        self._commit()

    def _commit(self) -> None:
        """List the finished shards and episodes in the manifest (atomic replace)."""
        if not self._new_episodes:
            return  # nothing added: the manifest (or the absence of one) stays as it was
        m = self._manifest
        m["shards"] = m["shards"] + self._new_shards
        m["episodes"] = m["episodes"] + self._new_episodes
        m["num_episodes"] = len(m["episodes"])
        m["num_frames"] = sum(s["num_records"] for s in m["shards"])
        mf.write_json_atomic(self.root / mf.MANIFEST_NAME, m)
        self._new_episodes, self._new_shards = [], []

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # Episodes completed before an exception are kept; a half-written one never is.
        self.close()

    # -- internals ---------------------------------------------------------------------------

    def _first_free_shard_number(self) -> int:
        used = {s["file"] for s in self._manifest["shards"]}
        n = len(self._manifest["shards"])
        while True:
            rec, low = mf.shard_names(n)
            if (
                rec not in used
                and not (self.root / rec).exists()
                and not (self.root / low).exists()
            ):
                return n
            n += 1

    def _encode(self, ep: Episode, index: int) -> list[bytes]:
        cams = sorted(ep.images)
        codec = self._image_format, self._jpeg_quality, self._jpeg_chroma
        out = []
        for t in range(ep.num_frames):
            out.append(
                encode_frame(
                    episode=index,
                    frame=t,
                    timestamp=ep.timestamp[t],
                    state=ep.state[t],
                    action=ep.action[t],
                    images={c: encode_image(ep.images[c][t], *codec) for c in cams},
                    pano=encode_image(ep.pano[t], *codec),
                    extras={k: v[t] for k, v in ep.extras.items()},
                )
            )
        return out

    def _write_record(self, record: bytes, ep: Episode, index: int, t: int) -> None:
        if self._shard is None:
            self._open_shard()
        self._shard.write(record)
        low = self._shard_lowdim
        low["state"].append(ep.state[t])
        low["action"].append(ep.action[t])
        low["timestamp"].append(ep.timestamp[t])
        low["episode"].append(index)
        low["frame"].append(t)
        if len(low["frame"]) >= self._shard_size:
            self._finish_shard()

    def _open_shard(self) -> None:
        rec, low = mf.shard_names(self._next_shard_number)
        self._next_shard_number += 1
        self._shard_files = (rec, low)
        self._shard = ArrayRecordWriter(str(self.root / rec), _WRITER_OPTIONS)
        self._shard_lowdim = {k: [] for k in ("state", "action", "timestamp", "episode", "frame")}

    def _finish_shard(self) -> None:
        if self._shard is None:
            return
        self._shard.close()
        self._shard = None
        rec, low = self._shard_files
        lowdim = self._shard_lowdim
        mf.write_npz_atomic(
            self.root / low,
            state=np.asarray(lowdim["state"], dtype=np.float32),
            action=np.asarray(lowdim["action"], dtype=np.float32),
            timestamp=np.asarray(lowdim["timestamp"], dtype=np.float64),
            episode=np.asarray(lowdim["episode"], dtype=np.int64),
            frame=np.asarray(lowdim["frame"], dtype=np.int64),
        )
        self._new_shards.append({"file": rec, "lowdim": low, "num_records": len(lowdim["frame"])})

    def _abort_shard(self) -> None:
        if self._shard is not None:
            try:
                self._shard.close()
            finally:
                self._shard = None
