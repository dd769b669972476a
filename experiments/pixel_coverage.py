"""How many pixels a task's objects cover in each camera, along the expert's own trajectories.

  python -m experiments.pixel_coverage --data DIR --task move_pen --per-setting 3 \\
      --sizes 28,56,112 --pano-heights 16,32,64 --every 8 --out FILE.json

A policy can only steer by an object its cameras resolve. This steps recorded episodes' executed
actions open loop in the plain-MuJoCo twin from their reset keys (the replay `evaluate --replay`
shows to reproduce the expert), renders every ``every``-th control step at each (local side, ERP
height) pair, and counts the pixels whose segmentation class is each of ``--classes``. It
prints, per setting, camera and size, the share of the sampled frames where the class covers at
least one pixel, the median cover over the frames where it does, and the median over episodes
of the cover at frame 0; the JSON keeps every count.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

from data_pipeline import Dataset
from data_pipeline.manifest import DatasetError
from data_pipeline.replay import episodes_by_setting, executed_actions, reset_key_data
from panovla_jax import embodiment
from sim.cameras import frame_poses
from sim.env import MujocoEnv, make_renderer
from sim.scene import SEG_CLASSES
from sim.tasks import TASKS, get_task


def int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset of the task's recorded episodes")
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--per-setting", type=int, default=3, help="episodes per spatial setting")
    p.add_argument("--sizes", type=int_list, default=[28, 56, 112], help="local views' sides")
    p.add_argument("--pano-heights", type=int_list, default=[16, 32, 64],
                   help="ERP heights, one per --sizes entry")  # fmt: skip
    p.add_argument("--every", type=int, default=8, help="render every N-th control step")
    p.add_argument("--classes", default="pen,holder", help="segmentation classes to count")
    p.add_argument("--out", type=Path, default=None, help="JSON of every count")
    args = p.parse_args(argv)
    if len(args.sizes) != len(args.pano_heights):
        p.error(f"--sizes has {len(args.sizes)} entries, --pano-heights {len(args.pano_heights)}")
    unknown = [c for c in args.classes.split(",") if c not in SEG_CLASSES]
    if unknown:
        p.error(f"--classes {unknown} are not among the segmentation classes {list(SEG_CLASSES)}")
    if args.every < 1 or args.per_setting < 1:
        p.error("--every and --per-setting must be >= 1")
    return args


def count_pixels(data, task: str, per_setting: int, sizes, pano_heights, every, classes):
    """({setting: {camera@size: {class: [pixel count per sampled frame]}}}, the same of the
    counts at frame 0, one per episode) over the first ``per_setting`` episodes of each
    setting, replayed open loop in the twin."""
    ds = Dataset(data)
    settings = list(get_task(task).settings)
    picked = episodes_by_setting(ds, task, settings, per_setting)
    env = MujocoEnv(task)
    cams = [*embodiment.LOCAL_CAMERAS, embodiment.PANO_CAMERA]
    renders = [
        jax.jit(make_renderer(env.model, env.sim.geom_class, s, h, embodiment.LOCAL_CAMERAS).render)
        for s, h in zip(sizes, pano_heights)
    ]
    ids = {c: SEG_CLASSES.index(c) for c in classes}
    counts: dict = {}
    first: dict = {}
    for setting, idx in picked.items():
        per_view = counts.setdefault(setting, {})
        per_view0 = first.setdefault(setting, {})
        for i in idx:
            ep = ds.episode(i)
            env.reset(jax.random.wrap_key_data(reset_key_data(ep, f"{data} episode {i}")), setting)
            for t, action in enumerate(executed_actions(ep)):
                if t % every == 0:
                    poses = frame_poses(env.data)
                    for (s, h), render in zip(zip(sizes, pano_heights), renders):
                        out = jax.device_get(render(poses))
                        for cam in cams:
                            seg = np.asarray(out[cam]["seg"])
                            side = s if cam in embodiment.LOCAL_CAMERAS else h
                            view = per_view.setdefault(f"{cam}@{side}", {})
                            view0 = per_view0.setdefault(f"{cam}@{side}", {})
                            for c, cid in ids.items():
                                px = int((seg == cid).sum())
                                view.setdefault(c, []).append(px)
                                if t == 0:
                                    view0.setdefault(c, []).append(px)
                env.step(action)
                if env.done:
                    break
    return counts, first


def summary_rows(counts: dict, first: dict) -> list[dict]:
    """One row per setting, camera@size and class: frames, share visible, median when visible."""
    rows = []
    for setting, views in counts.items():
        for view, by_class in views.items():
            for c, px in by_class.items():
                px = np.asarray(px)
                seen = px[px > 0]
                rows.append({
                    "setting": setting, "view": view, "class": c, "frames": int(px.size),
                    "visible": float((px > 0).mean()),
                    "median_px_when_visible": float(np.median(seen)) if seen.size else 0.0,
                    "frame0_px": float(np.median(first[setting][view][c])),
                })  # fmt: skip
    return rows


def main(argv=None) -> int:
    args = parse_args(argv)
    classes = args.classes.split(",")
    try:
        counts, first = count_pixels(args.data, args.task, args.per_setting, args.sizes,
                              args.pano_heights, args.every, classes)  # fmt: skip
    except (ValueError, FileNotFoundError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = summary_rows(counts, first)
    print("| setting | view | class | frames | visible | median px when visible |"
          " frame 0 px (median of episodes) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        cells = [r["setting"], r["view"], r["class"], r["frames"], f"{r['visible']:.0%}",
                 f"{r['median_px_when_visible']:.0f}", f"{r['frame0_px']:.0f}"]  # fmt: skip
        print("| " + " | ".join(str(c) for c in cells) + " |")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".tmp")
        meta = vars(args) | {"data": str(args.data), "out": str(args.out)}
        doc = {"args": meta, "rows": rows, "counts": counts, "frame0_counts": first}
        tmp.write_text(json.dumps(doc))
        tmp.rename(args.out)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
