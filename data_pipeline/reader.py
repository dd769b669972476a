"""Random access to a dataset written by :class:`data_pipeline.writer.DatasetWriter`.

Opening checks the manifest against every shard (the file exists, its record count and its
low-dim sidecar agree) and refuses a mismatch. A record that fails to read or decode raises
:class:`DatasetError` naming the shard file and the record index inside it.

The object pickles without its open file handles, so grain worker processes reopen shards lazily.
"""

from __future__ import annotations

import bisect
import os
import threading
import zipfile
from pathlib import Path

import numpy as np
from array_record.python.array_record_module import ArrayRecordReader

from data_pipeline import manifest as mf
from data_pipeline.manifest import DatasetError
from data_pipeline.records import RecordError, decode_frame
from data_pipeline.schema import Episode

# Random access: read exactly the requested record, nothing ahead.
_READER_OPTIONS = "readahead_buffer_size:0"


class Dataset:
    """A dataset root opened for reading. Global record index = frame across all episodes."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.manifest = mf.read_manifest(self.root)
        self._shards = self.manifest["shards"]
        # Global index of each shard's first record, for bisecting.
        self._shard_starts = np.cumsum([0] + [s["num_records"] for s in self._shards]).tolist()
        self._readers: dict[int, ArrayRecordReader] = {}
        self._lowdim: dict[str, np.ndarray] | None = None
        # Readers are thread-safe once open; opening (and the low-dim load) is guarded.
        self._lock = threading.Lock()
        self._episode_starts = [e["start"] for e in self.manifest["episodes"]]
        self._verify_shards()

    # -- metadata ----------------------------------------------------------------------------

    @property
    def num_frames(self) -> int:
        return int(self.manifest["num_frames"])

    @property
    def num_episodes(self) -> int:
        return int(self.manifest["num_episodes"])

    @property
    def episodes(self) -> list[dict]:
        """Per-episode index entries: index, start, length, task, instruction, ... ."""
        return self.manifest["episodes"]

    @property
    def features(self) -> dict:
        return self.manifest["features"]

    @property
    def has_pano(self) -> bool:
        """Whether the episodes carry a real panorama (False: a masked placeholder)."""
        return bool(self.features["pano"].get("present", True))

    @property
    def cameras(self) -> tuple[str, ...]:
        """Local cameras this dataset holds (a subset of embodiment.LOCAL_CAMERAS)."""
        return tuple(self.features["images"])

    def __len__(self) -> int:
        return self.num_frames

    def locate(self, index: int) -> tuple[int, int]:
        """Global record index -> (episode index, frame index within the episode)."""
        self._check_index(index)
        e = bisect.bisect_right(self._episode_starts, index) - 1
        return e, index - self._episode_starts[e]

    # -- records -----------------------------------------------------------------------------

    def record_bytes(self, index: int) -> bytes:
        """The raw bytes of global record ``index``."""
        self._check_index(index)
        s = bisect.bisect_right(self._shard_starts, index) - 1
        local = index - self._shard_starts[s]
        try:
            return self._reader(s).read([local])[0]
        except (RuntimeError, OSError, IndexError) as e:
            raise DatasetError(
                f"{self.root / self._shards[s]['file']}: record {local} (global {index}) "
                f"does not read: {e}"
            ) from e

    def frame(
        self, index: int, *, decode_images: bool = True, reduce: dict[str, int] | None = None
    ) -> dict:
        """Global record ``index`` decoded (see records.decode_frame for the keys and reduce)."""
        data = self.record_bytes(index)
        try:
            out = decode_frame(data, decode_images=decode_images, reduce=reduce)
        except RecordError as e:
            s, local = self._shard_of(index)
            raise DatasetError(
                f"{self.root / self._shards[s]['file']}: record {local} (global {index}) "
                f"is corrupted: {e}"
            ) from e
        e, f = self.locate(index)
        if (out["episode_index"], out["frame_index"]) != (e, f):
            s, local = self._shard_of(index)
            raise DatasetError(
                f"{self.root / self._shards[s]['file']}: record {local} (global {index}) holds "
                f"episode {out['episode_index']} frame {out['frame_index']}, the manifest says "
                f"episode {e} frame {f}"
            )
        return out

    def iter_frames(self, *, decode_images: bool = False, batch: int = 256):
        """Every frame in record order, read sequentially shard by shard (one pass)."""
        for s, shard in enumerate(self._shards):
            path = self.root / shard["file"]
            reader = self._open(s, options="readahead_buffer_size:4194304")
            try:
                n = int(shard["num_records"])
                for lo in range(0, n, batch):
                    hi = min(n, lo + batch)
                    try:
                        chunk = reader.read(lo, hi)
                    except (RuntimeError, OSError) as e:
                        bad = self._first_bad_record(s, lo, hi)
                        raise DatasetError(f"{path}: record {bad} does not read: {e}") from e
                    for k, data in enumerate(chunk):
                        try:
                            yield decode_frame(data, decode_images=decode_images)
                        except RecordError as e:
                            raise DatasetError(f"{path}: record {lo + k} is corrupted: {e}") from e
            finally:
                reader.close()

    def episode(self, i: int) -> Episode:
        """Episode ``i`` read back in full."""
        if not 0 <= i < self.num_episodes:
            raise IndexError(f"episode {i} out of range: {self.root} has {self.num_episodes}")
        entry = self.episodes[i]
        frames = [self.frame(entry["start"] + t) for t in range(entry["length"])]
        return Episode(
            images={c: np.stack([fr["images"][c] for fr in frames]) for c in self.cameras},
            pano=np.stack([fr["pano"] for fr in frames]),
            state=np.stack([fr["state"] for fr in frames]),
            action=np.stack([fr["action"] for fr in frames]),
            timestamp=np.array([fr["timestamp"] for fr in frames], dtype=np.float64),
            instruction=entry["instruction"],
            task=entry["task"],
            spatial_setting=entry["spatial_setting"],
            stages=tuple(entry["stages"]),
            stage_frames=tuple(entry["stage_frames"]),
            extras={
                k: np.stack([fr["extras"][k] for fr in frames]) for k in self.features["extras"]
            },
            has_pano=self.has_pano,
        )

    def lowdim(self) -> dict[str, np.ndarray]:
        """All frames' state [n, 17], action [n, 17], timestamp [n], episode [n], frame [n]."""
        if self._lowdim is None:
            with self._lock:
                if self._lowdim is None:
                    self._lowdim = self._load_all_lowdim()
        return self._lowdim

    # -- internals ---------------------------------------------------------------------------

    def _load_all_lowdim(self) -> dict[str, np.ndarray]:
        parts = [self._load_lowdim(s) for s in range(len(self._shards))]
        if parts:
            return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        return {
            "state": np.zeros((0, 17), np.float32),
            "action": np.zeros((0, 17), np.float32),
            "timestamp": np.zeros((0,), np.float64),
            "episode": np.zeros((0,), np.int64),
            "frame": np.zeros((0,), np.int64),
        }

    def _check_index(self, index: int) -> None:
        if not 0 <= index < self.num_frames:
            raise IndexError(f"record {index} out of range: {self.root} has {self.num_frames}")

    def _shard_of(self, index: int) -> tuple[int, int]:
        s = bisect.bisect_right(self._shard_starts, index) - 1
        return s, index - self._shard_starts[s]

    def _reader(self, s: int) -> ArrayRecordReader:
        reader = self._readers.get(s)
        if reader is None:
            with self._lock:
                reader = self._readers.get(s)
                if reader is None:
                    reader = self._readers[s] = self._open(s)
        return reader

    def _open(self, s: int, options: str = _READER_OPTIONS) -> ArrayRecordReader:
        path = self.root / self._shards[s]["file"]
        if not path.is_file():
            raise DatasetError(f"{path}: shard listed in the manifest is missing")
        try:
            return ArrayRecordReader(str(path), options)
        except (RuntimeError, OSError) as e:
            raise DatasetError(f"{path}: shard does not open: {e}") from e

    def _verify_shards(self) -> None:
        for s, shard in enumerate(self._shards):
            path = self.root / shard["file"]
            expected = int(shard["num_records"])
            found = self._reader(s).num_records()
            if found != expected:
                raise DatasetError(
                    f"{path}: shard holds {found} records but the manifest lists {expected}; "
                    f"records from index {min(found, expected)} on are missing or unlisted "
                    f"(truncated shard or stale manifest)"
                )
            low = self._load_lowdim(s)
            if len(low["frame"]) != expected:
                raise DatasetError(
                    f"{self.root / shard['lowdim']}: {len(low['frame'])} rows for the "
                    f"{expected} records of {shard['file']}"
                )
        self._close_readers()

    def _load_lowdim(self, s: int) -> dict[str, np.ndarray]:
        path = self.root / self._shards[s]["lowdim"]
        try:
            with np.load(path) as z:
                low = {k: z[k] for k in ("state", "action", "timestamp", "episode", "frame")}
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
            raise DatasetError(f"{path}: low-dim sidecar does not load: {e}") from e
        for key in ("state", "action", "timestamp"):
            finite = np.isfinite(low[key]).reshape(len(low[key]), -1).all(axis=1)
            if not finite.all():
                r = int(np.flatnonzero(~finite)[0])
                raise DatasetError(
                    f"{path}: record {r} (episode {int(low['episode'][r])} frame "
                    f"{int(low['frame'][r])}) has a non-finite {key}"
                )
        return low

    def _first_bad_record(self, s: int, lo: int, hi: int) -> int:
        """Which record of shard ``s`` in [lo, hi) fails to read (for the error message)."""
        reader = self._open(s)
        try:
            for i in range(lo, hi):
                try:
                    reader.read([i])
                except (RuntimeError, OSError):
                    return i
            return lo
        finally:
            reader.close()

    def _close_readers(self) -> None:
        for r in self._readers.values():
            r.close()
        self._readers = {}

    def close(self) -> None:
        self._close_readers()

    def __getstate__(self):
        # Pickled into grain workers: file handles and locks are per process.
        state = dict(self.__dict__)
        state["_readers"] = {}
        state["_lowdim"] = None
        del state["_lock"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()
