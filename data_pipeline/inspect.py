"""Look at a dataset: ``python -m data_pipeline.inspect DATASET [--episode N] [--out PNG]``.

Prints the manifest summary, counts per task and setting, statistics of a few frames, and writes
a contact sheet of one episode: rows are the four views (front, left wrist, right wrist, ERP
panorama), columns are evenly spaced moments of the episode.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

from data_pipeline.manifest import DatasetError
from data_pipeline.reader import Dataset
from panovla_jax import embodiment


def describe(ds: Dataset, num_frames: int = 3) -> str:
    """A printable summary of the dataset and of ``num_frames`` evenly spaced frames."""
    m = ds.manifest
    lines = [
        f"dataset   {ds.root}",
        f"format    {m['format']} v{m['version']}, {m['fps']} Hz, images as {m['image_format']}",
        f"episodes  {ds.num_episodes}   frames {ds.num_frames}   "
        f"({ds.num_frames / m['fps'] / 60:.1f} min)   shards {len(m['shards'])}",
    ]
    f = ds.features
    for cam, spec in f["images"].items():
        lines.append(f"  image   {cam:<12} {spec['shape']} {spec['dtype']}")
    lines.append(f"  pano    {'ERP':<12} {f['pano']['shape']} {f['pano']['dtype']}")
    lines.append(f"  state   {f['state']['shape']}   action {f['action']['shape']} (absolute)")
    for name, spec in f["extras"].items():
        lines.append(f"  extra   {name:<12} {spec['shape']} {spec['dtype']}")
    for key in ("task", "spatial_setting"):
        counts = collections.Counter(e[key] for e in ds.episodes)
        lines.append(f"{key:<9} " + ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())))
    lengths = np.array([e["length"] for e in ds.episodes])
    if len(lengths):
        lines.append(
            f"length    min {lengths.min()}  median {int(np.median(lengths))}  max {lengths.max()}"
        )
    picks = np.linspace(0, ds.num_frames - 1, num=min(num_frames, ds.num_frames)).astype(int)
    for g in picks:
        fr = ds.frame(int(g))
        lines.append(f"frame {g} (episode {fr['episode_index']}, t={fr['timestamp']:.2f}s)")
        for cam, img in sorted(fr["images"].items()) + [("pano", fr["pano"])]:
            lines.append(f"    {cam:<12} mean {img.mean():6.1f}  std {img.std():6.1f}")
        for key, layout in (("state", embodiment.STATE), ("action", embodiment.ACTION)):
            v = fr[key]
            lines.append(
                f"    {key:<12} arm [{v[layout.arm].min():+.3f}, {v[layout.arm].max():+.3f}]  "
                f"gripper {v[layout.gripper].tolist()}  "
                f"base {[round(float(x), 3) for x in v[layout.base]]}"
            )
    return "\n".join(lines)


def contact_sheet(ds: Dataset, episode: int, out: Path, columns: int = 6) -> Path:
    """Write a PNG grid of one episode: a row per view, ``columns`` moments across."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entry = ds.episodes[episode]
    times = np.linspace(0, entry["length"] - 1, num=min(columns, entry["length"])).astype(int)
    views = [c for c in embodiment.LOCAL_CAMERAS if c in ds.cameras] + ["pano"]
    fig, axes = plt.subplots(
        len(views), len(times), figsize=(2.2 * len(times), 2.0 * len(views)), squeeze=False
    )
    for j, t in enumerate(times):
        fr = ds.frame(entry["start"] + int(t))
        for i, view in enumerate(views):
            ax = axes[i][j]
            ax.imshow(fr["pano"] if view == "pano" else fr["images"][view])
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"t={fr['timestamp']:.2f}s", fontsize=8)
            if j == 0:
                ax.set_ylabel(view, fontsize=8)
    fig.suptitle(f"episode {episode}: {entry['instruction']}", fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m data_pipeline.inspect", description=__doc__)
    parser.add_argument("dataset", help="dataset root (the folder holding manifest.json)")
    parser.add_argument("--episode", type=int, default=0, help="episode for the contact sheet")
    parser.add_argument("--frames", type=int, default=3, help="frames to print statistics of")
    parser.add_argument("--columns", type=int, default=6, help="moments in the contact sheet")
    parser.add_argument("--out", help="contact sheet path (default DATASET/contact_sheet_epN.png)")
    args = parser.parse_args(argv)
    try:
        ds = Dataset(args.dataset)
        if not 0 <= args.episode < ds.num_episodes:
            print(f"error: episode {args.episode} not in [0, {ds.num_episodes})", file=sys.stderr)
            return 2
        print(describe(ds, args.frames))
        out = Path(args.out) if args.out else ds.root / f"contact_sheet_ep{args.episode:05d}.png"
        contact_sheet(ds, args.episode, out, args.columns)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
