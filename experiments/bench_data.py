"""Loader throughput: frames/s into ready model batches (decode + all transforms) on this machine.

    python -m experiments.bench_data [--out runs/bench_data.json]

Writes a synthetic dataset with camera-sized JPEGs (smooth scenes plus sensor-like noise, so JPEG
sizes and decode costs resemble real images), then times ``make_loader`` batches with augmentation
on, for each worker count. Also times raw record decode alone, to split the cost.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from data_pipeline import Dataset, DatasetWriter
from data_pipeline.loader import make_loader
from data_pipeline.stats import compute_norm_stats
from data_pipeline.synthetic import synthetic_episode
from data_pipeline.transforms import save_norm_stats


def _size(text: str) -> tuple[int, int]:
    h, w = text.lower().split("x")
    return int(h), int(w)


def build_dataset(root: Path, *, episodes: int, frames: int, image_size, pano_height, seed=0):
    rng = np.random.default_rng(seed)
    with DatasetWriter(root, shard_size=1000) as w:
        for _ in tqdm(range(episodes), desc="write synthetic episodes"):
            ep = synthetic_episode(
                rng, num_frames=frames, image_size=image_size, pano_height=pano_height
            )
            for arr in [*ep.images.values(), ep.pano]:
                noise = rng.normal(0, 3, size=arr.shape[1:]).astype(
                    np.float32
                )  # fixed sensor pattern
                arr[:] = np.clip(arr + noise, 0, 255).astype(np.uint8)
            w.add_episode(ep)
    save_norm_stats(root / "norm_stats.json", compute_norm_stats(Dataset(root), progress=False))


def time_decode(root: Path, n: int) -> float:
    ds = Dataset(root)
    idx = np.random.default_rng(0).permutation(ds.num_frames)[:n]
    t0 = time.perf_counter()
    for g in idx:
        ds.frame(int(g))
    return n / (time.perf_counter() - t0)


def time_loader(root: Path, *, batch_size, batches, num_workers, num_threads, pano_size) -> dict:
    loader = make_loader(
        root,
        batch_size=batch_size,
        seed=0,
        augment=True,
        num_workers=num_workers,
        num_threads=num_threads,
        pano_size=pano_size,
        shard_index=0,
        shard_count=1,
    )
    try:
        t0 = time.perf_counter()
        next(loader)  # worker start-up and first batch
        first = time.perf_counter() - t0
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in tqdm(range(batches), desc=f"loader, {num_workers} workers", leave=False):
            next(loader)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        loader.close()
    out = {
        "num_workers": num_workers,
        "num_threads": num_threads,
        "batch_size": batch_size,
        "batches_timed": batches,
        "first_batch_s": round(first, 3),
        "frames_per_s": round(batches * batch_size / dt, 2),
        "batch_s": round(dt / batches, 4),
    }
    if num_workers == 0:
        # CPU time of this process (all its threads) per frame: what one core spends per frame,
        # less sensitive than frames/s to other load on a shared machine.
        out["cpu_ms_per_frame"] = round(1000 * cpu / (batches * batch_size), 2)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_data", description=__doc__)
    p.add_argument("--out", default="runs/bench_data.json", help="JSON results path")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=60, help="frames per episode")
    p.add_argument("--image-size", type=_size, default=(480, 640), help="stored local views HxW")
    p.add_argument("--pano-height", type=int, default=512, help="stored ERP height (width 2x)")
    p.add_argument("--model-pano-height", type=int, default=224, help="model ERP height")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--batches", type=int, default=8, help="timed batches per configuration")
    p.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    p.add_argument("--threads", type=int, default=2, help="threads per process")
    p.add_argument("--dataset", help="use this dataset root instead of writing a synthetic one")
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.dataset) if args.dataset else Path(tmp) / "bench"
        if not args.dataset:
            build_dataset(
                root,
                episodes=args.episodes,
                frames=args.frames,
                image_size=args.image_size,
                pano_height=args.pano_height,
            )
        ds = Dataset(root)
        jpeg_bytes = np.mean([len(ds.record_bytes(i)) for i in range(min(20, ds.num_frames))])
        result = {
            "machine": {"cpu_count": os.cpu_count(), "load_average_before": os.getloadavg()},
            "dataset": {
                "frames": ds.num_frames,
                "local_views": {c: s["shape"] for c, s in ds.features["images"].items()},
                "pano": ds.features["pano"]["shape"],
                "mean_record_bytes": int(jpeg_bytes),
            },
            "model_inputs": {
                "image_size": [224, 224],
                "pano_size": [args.model_pano_height, 2 * args.model_pano_height],
                "action_horizon": 32,
                "model_action_dim": 32,
                "augment": True,
            },
            "decode_only_frames_per_s": round(time_decode(root, min(100, ds.num_frames)), 2),
            "loader": [
                time_loader(
                    root,
                    batch_size=args.batch_size,
                    batches=args.batches,
                    num_workers=w,
                    num_threads=args.threads,
                    pano_size=(args.model_pano_height, 2 * args.model_pano_height),
                )
                for w in args.workers
            ],
        }
    result["machine"]["load_average_after"] = os.getloadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
