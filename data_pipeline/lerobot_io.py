"""LeRobot datasets in and out: import v3.0 / v2.1 layouts into our shards, export v3.0.

Neither direction needs the ``lerobot`` package (it stays out of the main environment): the
formats are read and written with pyarrow, pandas and the ffmpeg binary of imageio-ffmpeg.

LeRobot v3.0 layout (what :func:`export_lerobot` writes)::

    meta/info.json                       codebase_version "v3.0", fps, features, paths
    meta/tasks.parquet                   index: task string, column task_index
    meta/episodes/chunk-000/file-000.parquet
        episode_index, tasks, length, dataset_from_index, dataset_to_index,
        data/chunk_index, data/file_index, videos/<key>/{chunk_index, file_index,
        from_timestamp, to_timestamp}, meta/episodes/{chunk_index, file_index}
    meta/stats.json
    data/chunk-CCC/file-FFF.parquet      one row per frame, many episodes per file
    videos/<key>/chunk-CCC/file-FFF.mp4  episodes back to back; an episode starts at from_timestamp

LeRobot v2.1: ``data/chunk-CCC/episode_EEEEEE.parquet``, ``videos/chunk-CCC/<key>/
episode_EEEEEE.mp4``, ``meta/episodes.jsonl`` and ``meta/tasks.jsonl``.

LeRobot's ``task`` string is our instruction. Our own per-episode fields (task, spatial setting,
stages) travel as extra ``panovla/*`` columns of the episodes table (keys of episodes.jsonl for
v2.1), and our exact float64 timestamps as a ``panovla.timestamp`` feature, because LeRobot's
``timestamp`` must be frame_index / fps to address video frames. Extras (e.g. pano depth) are not
exported.

Most LeRobot datasets have no 360° camera. Their import (``LeRobotMapping.pano`` None, or the
default key absent from the dataset) gives episodes with ``has_pano=False``: a black placeholder
panorama of ``pano_height`` rows that the model sees masked out; only methods without a panorama
input (``pi05``) train on them (``data_pipeline.loader.require_panorama`` refuses the others).
The export's ``stats.json`` covers what LeRobot's writer covers: state, action, each camera
(per channel, in [0, 1], shape [3, 1, 1]) and the index columns.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import cv2
import imageio_ffmpeg
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm import tqdm

from data_pipeline.manifest import write_json_atomic
from data_pipeline.reader import Dataset
from data_pipeline.schema import Episode
from data_pipeline.writer import DatasetWriter
from panovla_jax import embodiment

V30, V21 = "v3.0", "v2.1"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
TIMESTAMP_KEY = "panovla.timestamp"
_DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


DEFAULT_PANO_KEY = "observation.images.pano"


class LeRobotFormatError(ValueError):
    """A LeRobot dataset lacks something the import needs; names the file and key."""


def _default_cameras() -> dict[str, str]:
    return {cam: f"observation.images.{cam}" for cam in embodiment.LOCAL_CAMERAS}


@dataclasses.dataclass(frozen=True)
class LeRobotMapping:
    """Which LeRobot feature keys become our cameras, panorama, state and action."""

    cameras: dict[str, str] = dataclasses.field(default_factory=_default_cameras)  # ours -> key
    # ERP panorama feature ([H, 2H, 3]); None (or the default key absent): no panorama
    pano: str | None = DEFAULT_PANO_KEY
    pano_height: int = 16  # rows of the masked placeholder panorama when there is none
    state: str = "observation.state"  # 17-D, or wider with state_indices
    action: str = "action"  # 17-D absolute actions, or wider with action_indices
    state_indices: tuple[int, ...] | None = None  # pick/reorder 17 dims of a wider state
    action_indices: tuple[int, ...] | None = None  # pick/reorder 17 dims of a wider action
    task: str | None = None  # our task label; None: the panovla/task column, else the instruction
    spatial_setting: str = "unknown"  # used when the dataset has no panovla/spatial_setting

    def __post_init__(self):
        unknown = set(self.cameras) - set(embodiment.LOCAL_CAMERAS)
        if unknown:
            raise ValueError(
                f"LeRobotMapping.cameras: unknown cameras {sorted(unknown)}; "
                f"ours are {embodiment.LOCAL_CAMERAS}"
            )
        if not self.cameras:
            raise ValueError("LeRobotMapping.cameras: map at least one local camera")
        if self.pano_height < 1:
            raise ValueError(f"LeRobotMapping.pano_height must be >= 1, got {self.pano_height}")
        for name, idx in (
            ("state_indices", self.state_indices),
            ("action_indices", self.action_indices),
        ):
            if idx is not None and len(idx) != embodiment.STATE_DIM:
                raise ValueError(f"LeRobotMapping.{name}: needs 17 indices, got {len(idx)}")


# -- video ------------------------------------------------------------------------------------


class _VideoWriter:
    """H.264 mp4 through imageio-ffmpeg's ffmpeg; frames [h, w, 3] uint8 RGB."""

    def __init__(
        self, path: Path, height: int, width: int, *, fps: int, crf: int, gop: int, pix_fmt: str
    ):
        if pix_fmt == "yuv420p" and (height % 2 or width % 2):
            raise ValueError(f"{path}: yuv420p needs even frame sizes, got {height}x{width}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.shape = (height, width, 3)
        self.frames = 0
        self._gen = imageio_ffmpeg.write_frames(
            str(path),
            (width, height),
            fps=fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out=pix_fmt,
            quality=None,
            macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=["-crf", str(crf), "-g", str(gop), "-preset", "veryfast"],
        )
        self._gen.send(None)

    def write(self, frames: np.ndarray) -> None:  # [n, h, w, 3]
        if frames.shape[1:] != self.shape:
            raise ValueError(f"{self.path}: frames of {frames.shape[1:]} into a {self.shape} video")
        for f in frames:
            self._gen.send(np.ascontiguousarray(f).tobytes())
        self.frames += len(frames)

    def close(self) -> None:
        self._gen.close()


class _VideoReader:
    """Sequential frame access to one video file (reopened if asked to go backwards)."""

    def __init__(self, path: Path):
        if not path.is_file():
            raise LeRobotFormatError(f"{path}: video file missing")
        self.path = path
        self._open()

    def _open(self):
        self._gen = imageio_ffmpeg.read_frames(str(self.path), pix_fmt="rgb24")
        meta = next(self._gen)
        self._w, self._h = meta["size"]
        self._pos = 0

    def frames(self, indices: np.ndarray) -> np.ndarray:
        """Frames at increasing frame ``indices`` → [n, h, w, 3] uint8."""
        if len(indices) and indices[0] < self._pos:
            self._gen.close()
            self._open()
        out = np.empty((len(indices), self._h, self._w, 3), np.uint8)
        for k, want in enumerate(indices):
            while True:
                try:
                    raw = next(self._gen)
                except StopIteration:
                    raise LeRobotFormatError(
                        f"{self.path}: frame {want} requested, the video has {self._pos}"
                    ) from None
                self._pos += 1
                if self._pos - 1 == want:
                    out[k] = np.frombuffer(raw, np.uint8).reshape(self._h, self._w, 3)
                    break
        return out

    def close(self):
        self._gen.close()


# -- import -------------------------------------------------------------------------------------


def import_lerobot(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    *,
    mapping: LeRobotMapping | None = None,
    episodes: list[int] | None = None,  # LeRobot episode indices to import; None: all
    append: bool = False,  # add to an existing dataset at dst
    shard_size: int = 1000,
    image_format: str = "jpeg",
    jpeg_quality: int = 95,
    jpeg_chroma: str | None = None,  # records.JPEG_CHROMAS; None: the writer's choice
    progress: bool = True,
) -> list[int]:
    """Convert a LeRobot dataset (v3.0 or v2.1) at ``src`` into our shards at ``dst``.

    Returns our episode indices of the imported episodes.
    """
    reader = _LeRobotReader(Path(src), mapping or LeRobotMapping())
    chosen = reader.episode_indices if episodes is None else list(episodes)
    missing = sorted(set(chosen) - set(reader.episode_indices))
    if missing:
        raise LeRobotFormatError(
            f"{src}: no episodes {missing} (has {len(reader.episode_indices)})"
        )
    written = []
    try:
        with DatasetWriter(
            dst,
            shard_size=shard_size,
            image_format=image_format,
            jpeg_quality=jpeg_quality,
            jpeg_chroma=jpeg_chroma,
            append=append,
        ) as w:
            for ep in tqdm(chosen, desc="import lerobot", disable=not progress):
                written.append(w.add_episode(reader.episode(ep)))
    finally:
        reader.close()
    return written


class _LeRobotReader:
    def __init__(self, root: Path, mapping: LeRobotMapping):
        self.root, self.mapping = root, mapping
        info_path = root / "meta" / "info.json"
        if not info_path.is_file():
            raise LeRobotFormatError(f"{info_path}: missing; is {root} a LeRobot dataset?")
        self.info = json.loads(info_path.read_text())
        self.version = str(self.info.get("codebase_version", ""))
        if not (self.version.startswith("v3.") or self.version.startswith("v2.")):
            raise LeRobotFormatError(
                f"{info_path}: codebase_version {self.version!r} not v2.x/v3.x"
            )
        self.fps = self.info["fps"]
        if round(self.fps) != embodiment.CONTROL_HZ:
            raise LeRobotFormatError(
                f"{info_path}: fps {self.fps}, but our datasets are {embodiment.CONTROL_HZ} Hz; "
                f"resample before importing"
            )
        features = self.info["features"]
        # The common case: no 360° camera. Only an explicitly named panorama key must exist.
        self.pano_key = mapping.pano
        if self.pano_key == DEFAULT_PANO_KEY and self.pano_key not in features:
            self.pano_key = None
        keys = {f"camera {c!r}": k for c, k in mapping.cameras.items()}
        if self.pano_key is not None:
            keys["pano"] = self.pano_key
        keys.update({"state": mapping.state, "action": mapping.action})
        for what, key in keys.items():
            if key not in features:
                raise LeRobotFormatError(
                    f"{info_path}: feature {key!r} (mapped to {what}) not found; features: "
                    f"{', '.join(sorted(features))}. Pass a LeRobotMapping naming the right key."
                )
        for what, key in (("state", mapping.state), ("action", mapping.action)):
            width = int(np.prod(features[key]["shape"]))
            idx = mapping.state_indices if what == "state" else mapping.action_indices
            if idx is None and width != embodiment.STATE_DIM:
                raise LeRobotFormatError(
                    f"{info_path}: feature {key!r} is {width}-D; map 17 dims with "
                    f"LeRobotMapping.{what}_indices"
                )
            if idx is not None and max(idx) >= width:
                raise LeRobotFormatError(
                    f"{info_path}: {what}_indices reach past {key!r} ({width}-D)"
                )
        for key in [*mapping.cameras.values(), *([self.pano_key] if self.pano_key else [])]:
            if features[key]["dtype"] not in ("video", "image"):
                raise LeRobotFormatError(f"{info_path}: feature {key!r} is not an image or video")
        self.features = features
        self._tasks = self._load_tasks()
        self._episodes = self._load_episodes()
        self.episode_indices = sorted(self._episodes)
        self._table_cache: tuple[Path, pa.Table] | None = None
        self._videos: dict[tuple[str, Path], _VideoReader] = {}

    # metadata
    def _load_tasks(self) -> dict[int, str]:
        if self.version.startswith("v3."):
            path = self.root / "meta" / "tasks.parquet"
            if not path.is_file():
                raise LeRobotFormatError(f"{path}: missing")
            df = pd.read_parquet(path)
            return {int(i): str(task) for task, i in zip(df.index, df["task_index"])}
        path = self.root / "meta" / "tasks.jsonl"
        if not path.is_file():
            raise LeRobotFormatError(f"{path}: missing")
        return {int(r["task_index"]): r["task"] for r in _jsonl(path)}

    def _load_episodes(self) -> dict[int, dict]:
        if self.version.startswith("v3."):
            files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
            if not files:
                raise LeRobotFormatError(f"{self.root / 'meta' / 'episodes'}: no episode tables")
            rows = [r for f in files for r in pq.read_table(f).to_pylist()]
        else:
            path = self.root / "meta" / "episodes.jsonl"
            if not path.is_file():
                raise LeRobotFormatError(f"{path}: missing")
            rows = _jsonl(path)
        return {int(r["episode_index"]): r for r in rows}

    # one episode
    def episode(self, ep: int) -> Episode:
        row = self._episodes[ep]
        data_path, table = self._episode_table(ep, row)
        n = table.num_rows
        if n == 0:
            raise LeRobotFormatError(f"{data_path}: no rows for episode {ep}")
        if "length" in row and int(row["length"]) != n:
            raise LeRobotFormatError(
                f"{data_path}: episode {ep} has {n} rows, metadata says {row['length']}"
            )
        order = np.argsort(table.column("frame_index").to_numpy())
        table = table.take(pa.array(order))
        m = self.mapping
        state = self._vectors(table, m.state, m.state_indices, data_path)
        action = self._vectors(table, m.action, m.action_indices, data_path)
        ts_key = TIMESTAMP_KEY if TIMESTAMP_KEY in table.column_names else "timestamp"
        timestamp = table.column(ts_key).to_numpy().astype(np.float64)
        lerobot_ts = table.column("timestamp").to_numpy().astype(np.float64)
        images = {
            cam: self._frames(key, ep, row, table, lerobot_ts) for cam, key in m.cameras.items()
        }
        if self.pano_key is not None:
            pano = self._frames(self.pano_key, ep, row, table, lerobot_ts)
        else:
            p = m.pano_height
            pano = np.zeros((n, p, 2 * p, 3), np.uint8)
        task_index = int(table.column("task_index")[0].as_py())
        if task_index not in self._tasks:
            raise LeRobotFormatError(
                f"{data_path}: episode {ep} task_index {task_index} not in tasks"
            )
        instruction = self._tasks[task_index]
        stages = tuple(row.get("panovla/stages") or ())
        return Episode(
            images=images,
            pano=pano,
            state=state,
            action=action,
            timestamp=timestamp,
            instruction=instruction,
            task=m.task or row.get("panovla/task") or instruction,
            spatial_setting=row.get("panovla/spatial_setting") or m.spatial_setting,
            stages=stages,
            stage_frames=tuple(int(f) for f in (row.get("panovla/stage_frames") or ())),
            has_pano=self.pano_key is not None,
        )

    def _episode_table(self, ep: int, row: dict) -> tuple[Path, pa.Table]:
        if self.version.startswith("v3."):
            rel = self.info["data_path"].format(
                chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])
            )
        else:
            rel = self.info["data_path"].format(
                episode_chunk=ep // int(self.info.get("chunks_size", CHUNKS_SIZE)), episode_index=ep
            )
        path = self.root / rel
        if self._table_cache is None or self._table_cache[0] != path:
            if not path.is_file():
                raise LeRobotFormatError(f"{path}: data file of episode {ep} missing")
            self._table_cache = (path, pq.read_table(path))
        table = self._table_cache[1]
        mask = pc.equal(table.column("episode_index"), ep)
        return path, table.filter(mask)

    def _vectors(self, table: pa.Table, key: str, indices, path: Path) -> np.ndarray:
        col = table.column(key).combine_chunks()
        values = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
        arr = values.reshape(table.num_rows, -1)
        if indices is not None:
            arr = arr[:, list(indices)]
        if arr.shape[1] != embodiment.STATE_DIM:
            raise LeRobotFormatError(f"{path}: column {key!r} rows are {arr.shape[1]}-D, not 17")
        return np.ascontiguousarray(arr)

    def _frames(self, key: str, ep: int, row: dict, table: pa.Table, ts: np.ndarray) -> np.ndarray:
        if self.features[key]["dtype"] == "image":
            cells = table.column(key).to_pylist()
            out = []
            for i, cell in enumerate(cells):
                data = cell.get("bytes") if isinstance(cell, dict) else None
                if data is None and isinstance(cell, dict) and cell.get("path"):
                    data = (self.root / cell["path"]).read_bytes()
                img = (
                    None
                    if data is None
                    else cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                )
                if img is None:
                    raise LeRobotFormatError(
                        f"episode {ep} frame {i}: {key!r} image does not decode"
                    )
                out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            return np.stack(out)
        if self.version.startswith("v3."):
            rel = self.info["video_path"].format(
                video_key=key,
                chunk_index=int(row[f"videos/{key}/chunk_index"]),
                file_index=int(row[f"videos/{key}/file_index"]),
            )
            start = float(row[f"videos/{key}/from_timestamp"])
        else:
            rel = self.info["video_path"].format(
                episode_chunk=ep // int(self.info.get("chunks_size", CHUNKS_SIZE)),
                video_key=key,
                episode_index=ep,
            )
            start = 0.0
        path = self.root / rel
        reader = self._videos.get((key, path))
        if reader is None:
            for (k, p), r in list(self._videos.items()):
                if k == key:  # one open file per camera
                    r.close()
                    del self._videos[(k, p)]
            reader = self._videos[(key, path)] = _VideoReader(path)
        indices = np.rint((start + ts) * self.fps).astype(np.int64)
        if np.any(np.diff(indices) <= 0):
            raise LeRobotFormatError(
                f"{path}: episode {ep} timestamps do not map to distinct frames"
            )
        return reader.frames(indices)

    def close(self):
        for r in self._videos.values():
            r.close()
        self._videos = {}


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# -- export -------------------------------------------------------------------------------------


def video_key(camera: str) -> str:
    """LeRobot feature key of one of our cameras (or the panorama)."""
    return f"observation.images.{camera}"


def export_lerobot(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    *,
    codebase_version: str = V30,  # "v3.0" (current lerobot) or "v2.1" (older lerobot, openpi)
    robot_type: str = "ranger_mini3_dual_piper",
    max_frames_per_file: int = 10_000,  # v3.0: roll data and video files past this many frames
    crf: int = 18,  # H.264 quality (0 = lossless with yuv444p; 18 = visually lossless)
    gop: int = 2,  # keyframe interval; small keeps random access cheap, as LeRobot does
    pix_fmt: str = "yuv420p",
    progress: bool = True,
) -> Path:
    """Write our dataset at ``src`` as a LeRobot dataset at ``dst`` (which must not exist)."""
    if codebase_version not in (V30, V21):
        raise ValueError(f"codebase_version must be {V30!r} or {V21!r}, got {codebase_version!r}")
    v3 = codebase_version == V30
    ds = Dataset(src)
    dst = Path(dst)
    if dst.exists() and any(dst.iterdir()):
        raise FileExistsError(f"{dst} exists and is not empty")
    fps = embodiment.CONTROL_HZ
    # A masked placeholder panorama is not exported: LeRobot has no notion of a masked video.
    cams = [*ds.cameras, *([embodiment.PANO_CAMERA] if ds.has_pano else [])]
    shapes = {c: ds.features["images"][c]["shape"] for c in ds.cameras}
    shapes[embodiment.PANO_CAMERA] = ds.features["pano"]["shape"]
    features = _export_features(cams, shapes, fps, pix_fmt)

    tasks: dict[str, int] = {}
    ep_rows: list[dict] = []
    file_number, frames_in_file, global_index = 0, 0, 0
    writers: dict[str, _VideoWriter] = {}
    rows = _empty_rows()
    total_stats: dict[str, _RunningStats] = {}
    episode_stats: list[dict] = []

    def flush(data_path: Path):
        nonlocal rows
        for w in writers.values():
            w.close()
        writers.clear()
        if rows["index"]:
            data_path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(_data_table(rows), data_path)
        rows = _empty_rows()

    def v3_paths(number: int, key: str | None = None) -> Path:
        c, f = divmod(number, CHUNKS_SIZE)
        if key is None:
            return dst / f"data/chunk-{c:03d}/file-{f:03d}.parquet"
        return dst / f"videos/{key}/chunk-{c:03d}/file-{f:03d}.mp4"

    def v2_paths(e: int, key: str | None = None) -> Path:
        c = e // CHUNKS_SIZE
        if key is None:
            return dst / f"data/chunk-{c:03d}/episode_{e:06d}.parquet"
        return dst / f"videos/chunk-{c:03d}/{key}/episode_{e:06d}.mp4"

    for e in tqdm(range(ds.num_episodes), desc="export lerobot", disable=not progress):
        ep = ds.episode(e)
        n = ep.num_frames
        if v3 and frames_in_file and frames_in_file + n > max_frames_per_file:
            flush(v3_paths(file_number))
            file_number, frames_in_file = file_number + 1, 0
        task_index = tasks.setdefault(ep.instruction, len(tasks))
        row = {"episode_index": e, "tasks": [ep.instruction], "length": n}
        if v3:
            c, f = divmod(file_number, CHUNKS_SIZE)
            row.update({"dataset_from_index": global_index, "dataset_to_index": global_index + n})
            row.update({"data/chunk_index": c, "data/file_index": f})
        for cam in cams:
            key = video_key(cam)
            if key not in writers:
                h, w = shapes[cam][:2]
                path = v3_paths(file_number, key) if v3 else v2_paths(e, key)
                writers[key] = _VideoWriter(path, h, w, fps=fps, crf=crf, gop=gop, pix_fmt=pix_fmt)
            writers[key].write(ep.pano if cam == embodiment.PANO_CAMERA else ep.images[cam])
            if v3:
                row[f"videos/{key}/chunk_index"] = c
                row[f"videos/{key}/file_index"] = f
                row[f"videos/{key}/from_timestamp"] = frames_in_file / fps
                row[f"videos/{key}/to_timestamp"] = (frames_in_file + n) / fps
        if v3:
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
        row["panovla/task"] = ep.task
        row["panovla/spatial_setting"] = ep.spatial_setting
        row["panovla/stages"] = list(ep.stages)
        row["panovla/stage_frames"] = [int(x) for x in ep.stage_frames]
        ep_rows.append(row)

        rows["observation.state"].extend(ep.state)
        rows["action"].extend(ep.action)
        # LeRobot addresses video frames by timestamp: it must be frame_index / fps.
        rows["timestamp"].extend((np.arange(n) / fps).astype(np.float32))
        rows[TIMESTAMP_KEY].extend(ep.timestamp)
        rows["frame_index"].extend(range(n))
        rows["episode_index"].extend([e] * n)
        rows["index"].extend(range(global_index, global_index + n))
        rows["task_index"].extend([task_index] * n)
        ep_stats = _episode_stats(
            ep, cams, index=np.arange(global_index, global_index + n), episode=e,
            task_index=task_index, fps=fps,
        )  # fmt: skip
        for key, st in ep_stats.items():
            total_stats.setdefault(key, _RunningStats(st.shape)).merge(st)
        episode_stats.append({k: v.to_json() for k, v in ep_stats.items()})
        global_index += n
        frames_in_file += n
        if not v3:
            flush(v2_paths(e))
    if v3:
        flush(v3_paths(file_number))

    meta = dst / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    if v3:
        (meta / "episodes/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(_episodes_table(ep_rows, cams), meta / "episodes/chunk-000/file-000.parquet")
        df = pd.DataFrame({"task_index": list(tasks.values())}, index=list(tasks.keys()))
        df.to_parquet(meta / "tasks.parquet")
    else:
        _write_jsonl(meta / "episodes.jsonl", ep_rows)
        _write_jsonl(meta / "tasks.jsonl", [{"task_index": i, "task": t} for t, i in tasks.items()])
        _write_jsonl(
            meta / "episodes_stats.jsonl",
            [{"episode_index": e, "stats": episode_stats[e]} for e in range(ds.num_episodes)],
        )
    write_json_atomic(meta / "stats.json", {k: v.to_json() for k, v in total_stats.items()})
    info = {
        "codebase_version": codebase_version,
        "robot_type": robot_type,
        "total_episodes": ds.num_episodes,
        "total_frames": global_index,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "fps": fps,
        "splits": {"train": f"0:{ds.num_episodes}"},
        "features": features,
    }
    if v3:
        info["data_files_size_in_mb"] = 100
        info["video_files_size_in_mb"] = 200
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    else:
        info["total_chunks"] = -(-ds.num_episodes // CHUNKS_SIZE)
        info["total_videos"] = ds.num_episodes * len(cams)
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        info["video_path"] = (
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        )
    write_json_atomic(meta / "info.json", info)
    return dst


def _export_features(cams, shapes, fps, pix_fmt) -> dict:
    features = {
        video_key(c): {
            "dtype": "video",
            "shape": list(shapes[c]),
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": shapes[c][0],
                "video.width": shapes[c][1],
                "video.codec": "h264",
                "video.pix_fmt": pix_fmt,
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
        for c in cams
    }
    features["observation.state"] = {
        "dtype": "float32",
        "shape": [embodiment.STATE_DIM],
        "names": list(embodiment.STATE.names),
    }
    features["action"] = {
        "dtype": "float32",
        "shape": [embodiment.ACTION_DIM],
        "names": list(embodiment.ACTION.names),
    }
    features[TIMESTAMP_KEY] = {"dtype": "float64", "shape": [1], "names": None}
    features.update(_DEFAULT_FEATURES)
    return features


class _RunningStats:
    """mean/std/min/max/count of rows [m, d] accumulated in float64, reported at ``shape``
    (LeRobot's: [d] for vectors, [3, 1, 1] for images, [1] for scalars); count is frames."""

    def __init__(self, shape: tuple[int, ...]):
        self.shape = tuple(shape)
        d = int(np.prod(shape))
        self.sum, self.sumsq = np.zeros(d), np.zeros(d)
        self.min, self.max = np.full(d, np.inf), np.full(d, -np.inf)
        self.rows = 0
        self.frames = 0

    def add(self, rows: np.ndarray, frames: int) -> _RunningStats:
        x = np.asarray(rows, np.float64).reshape(len(rows), -1)
        self.sum += x.sum(0)
        self.sumsq += (x * x).sum(0)
        self.min, self.max = np.minimum(self.min, x.min(0)), np.maximum(self.max, x.max(0))
        self.rows += len(x)
        self.frames += frames
        return self

    def merge(self, other: _RunningStats) -> None:
        self.sum += other.sum
        self.sumsq += other.sumsq
        self.min, self.max = np.minimum(self.min, other.min), np.maximum(self.max, other.max)
        self.rows += other.rows
        self.frames += other.frames

    def to_json(self) -> dict:
        mean = self.sum / self.rows
        std = np.sqrt(np.maximum(self.sumsq / self.rows - mean * mean, 0.0))
        return {
            "mean": mean.reshape(self.shape).tolist(),
            "std": std.reshape(self.shape).tolist(),
            "min": self.min.reshape(self.shape).tolist(),
            "max": self.max.reshape(self.shape).tolist(),
            "count": [self.frames],
        }


# Pixels sampled per image axis for image statistics (LeRobot also subsamples).
_IMAGE_STATS_STRIDE = 4


def _episode_stats(ep: Episode, cams, *, index, episode, task_index, fps) -> dict:
    """LeRobot's per-feature statistics of one episode: vectors, cameras, index columns."""
    n = ep.num_frames
    out = {
        "observation.state": _RunningStats((embodiment.STATE_DIM,)).add(ep.state, n),
        "action": _RunningStats((embodiment.ACTION_DIM,)).add(ep.action, n),
    }
    for cam in cams:
        frames = ep.pano if cam == embodiment.PANO_CAMERA else ep.images[cam]
        px = frames[:, ::_IMAGE_STATS_STRIDE, ::_IMAGE_STATS_STRIDE].reshape(-1, 3) / 255.0
        out[video_key(cam)] = _RunningStats((3, 1, 1)).add(px, n)
    scalars = {
        "timestamp": np.arange(n) / fps,
        "frame_index": np.arange(n),
        "episode_index": np.full(n, episode),
        "index": index,
        "task_index": np.full(n, task_index),
    }
    for key, values in scalars.items():
        out[key] = _RunningStats((1,)).add(np.asarray(values)[:, None], n)
    return out


def _write_jsonl(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _empty_rows() -> dict[str, list]:
    keys = (
        "observation.state",
        "action",
        "timestamp",
        TIMESTAMP_KEY,
        "frame_index",
        "episode_index",
    )
    return {k: [] for k in (*keys, "index", "task_index")}


def _data_table(rows: dict[str, list]) -> pa.Table:
    def vec(key):
        flat = pa.array(np.stack(rows[key]).astype(np.float32).ravel())
        return pa.FixedSizeListArray.from_arrays(flat, embodiment.STATE_DIM)

    return pa.table(
        {
            "observation.state": vec("observation.state"),
            "action": vec("action"),
            "timestamp": pa.array(np.asarray(rows["timestamp"], np.float32)),
            TIMESTAMP_KEY: pa.array(np.asarray(rows[TIMESTAMP_KEY], np.float64)),
            "frame_index": pa.array(np.asarray(rows["frame_index"], np.int64)),
            "episode_index": pa.array(np.asarray(rows["episode_index"], np.int64)),
            "index": pa.array(np.asarray(rows["index"], np.int64)),
            "task_index": pa.array(np.asarray(rows["task_index"], np.int64)),
        }
    )


def _episodes_table(rows: list[dict], cams: list[str]) -> pa.Table:
    cols: dict[str, pa.Array] = {}
    int_keys = ["episode_index", "length", "dataset_from_index", "dataset_to_index"]
    int_keys += ["data/chunk_index", "data/file_index"]
    for cam in cams:
        int_keys += [f"videos/{video_key(cam)}/chunk_index", f"videos/{video_key(cam)}/file_index"]
    int_keys += ["meta/episodes/chunk_index", "meta/episodes/file_index"]
    for key in int_keys:
        cols[key] = pa.array([r[key] for r in rows], pa.int64())
    for cam in cams:
        for end in ("from_timestamp", "to_timestamp"):
            key = f"videos/{video_key(cam)}/{end}"
            cols[key] = pa.array([r[key] for r in rows], pa.float64())
    cols["tasks"] = pa.array([r["tasks"] for r in rows], pa.list_(pa.string()))
    cols["panovla/task"] = pa.array([r["panovla/task"] for r in rows], pa.string())
    cols["panovla/spatial_setting"] = pa.array(
        [r["panovla/spatial_setting"] for r in rows], pa.string()
    )
    cols["panovla/stages"] = pa.array([r["panovla/stages"] for r in rows], pa.list_(pa.string()))
    cols["panovla/stage_frames"] = pa.array(
        [r["panovla/stage_frames"] for r in rows], pa.list_(pa.int64())
    )
    return pa.table(cols)
