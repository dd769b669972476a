"""Where a policy's grasps fail: the policy and the expert's recorded actions from the same
recorded layouts, one gripper's approach to one body measured step by step (`sim.grasp_probe`).

  python -m experiments.diagnose_grasp --checkpoint runs/P1 --layouts-from data/move_pen \\
      --task move_pen --per-setting 5 --out runs/diag_P1

Writes diagnose.json (per trial: stages; closest approach; where the body lay in the base frame
when the gripper first closed, for the policy and for the expert; and a summary: how far the
policy's close was from the expert's, for the grasped and the missed trials) and
grasp_probe.png, and prints the table and the summary. Plain-MuJoCo twin, as
`experiments.evaluate --backend twin`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import jax
import numpy as np

from data_pipeline import Dataset
from data_pipeline.manifest import NORM_STATS_NAME
from data_pipeline.replay import ReplayPolicy, episodes_by_setting, reset_key_data
from data_pipeline.transforms import load_norm_stats
from experiments import policies
from sim.closed_loops import closed_loop, policy_fn_for
from sim.grasp_probe import GraspProbe
from sim.render import PANO_SOURCES
from sim.tasks import TASKS, get_task


def grasp_stage(task: str) -> int:
    """Index of the task's first grasp-like stage (its name has "grasp" or "grip"), else 1."""
    stages = get_task(task).stages
    for k, name in enumerate(stages):
        if "grasp" in name or "grip" in name:
            return k
    return min(1, len(stages) - 1)


def run(args) -> dict:
    ds = Dataset(args.layouts_from)
    by_setting = episodes_by_setting(ds, args.task, get_task(args.task).settings, args.per_setting)
    picked = [i for idx in by_setting.values() for i in idx]
    episodes = [ds.episode(i) for i in picked]
    where = [f"{args.layouts_from} episode {i}" for i in picked]
    keys = [jax.random.wrap_key_data(reset_key_data(e, w)) for e, w in zip(episodes, where)]
    settings = [e.spatial_setting for e in episodes]
    policy = policies.load_policy(args.checkpoint)
    cfg = policy.config
    privileged = bool(policy.metadata.get("privileged_state", False))
    n = len(episodes)
    loop = closed_loop(args.task, n, None, None, cfg.image_size[0], cfg.pano_size[0], "twin",
                       privileged, args.pano_source)  # fmt: skip
    kw = {} if args.ensemble is None else {"ensemble": args.ensemble}
    probe = GraspProbe(n, args.body, args.arm)
    res = loop.run_from(policy_fn_for(policy), keys, settings,
                        steps_per_chunk=args.steps_per_chunk, on_step=probe, **kw)  # fmt: skip
    expert = GraspProbe(n, args.body, args.arm)
    replay = ReplayPolicy(
        episodes, load_norm_stats(Path(args.layouts_from) / NORM_STATS_NAME),
        horizon=cfg.action_horizon, steps_per_chunk=args.steps_per_chunk,
    )  # fmt: skip
    ref = loop.run_from(replay, keys, settings, steps_per_chunk=args.steps_per_chunk,
                        on_step=expert)  # fmt: skip
    k = grasp_stage(args.task)
    trials = [
        {
            "episode_index": int(picked[j]),
            "setting": settings[j],
            "policy": {"stages": res.stages[j].astype(int).tolist(), **probe.trials[j].to_dict()},
            "expert": {"stages": ref.stages[j].astype(int).tolist(), **expert.trials[j].to_dict()},
        }
        for j in range(n)
    ]
    return {
        "checkpoint": str(args.checkpoint),
        "layouts_from": str(args.layouts_from),
        "task": args.task,
        "body": args.body,
        "arm": args.arm,
        "grasp_stage": get_task(args.task).stages[k],
        "execution": {"steps_per_chunk": args.steps_per_chunk, "ensemble": args.ensemble},
        "trials": trials,
    }


def table(result: dict) -> str:
    k = get_task(result["task"]).stages.index(result["grasp_stage"])
    lines = [
        f"| trial | setting | policy stages | {result['grasp_stage']} | closest xy (cm) | "
        f"{result['body']} in base at close (cm) | expert: stages | expert: at close (cm) |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def at_close(p):
        x, y = p["close_body_in_base"]
        return "never closed" if p["close_step"] < 0 else f"({100 * x:.1f}, {100 * y:.1f})"

    for j, t in enumerate(result["trials"]):
        p, e = t["policy"], t["expert"]
        lines.append(
            f"| {j} | {t['setting']} | {''.join('x' if s else '.' for s in p['stages'])} | "
            f"{'yes' if p['stages'][k] else 'no'} | {100 * p['min_dist_xy']:.1f} | "
            f"{at_close(p)} | {''.join('x' if s else '.' for s in e['stages'])} | {at_close(e)} |"
        )
    return "\n".join(lines)


def offset_summary(result: dict) -> dict:
    """How far the policy's first close was from the expert's, for grasped and missed trials.

    The offset is the distance (cm) between where the body lay in the base frame at the
    policy's first close and where it lay at the expert replay's, per trial where both closed.
    Returns {"grasped" | "missed": {"trials": n, "closed": n with both closes,
    "offset_cm_median", "offset_cm_p90", "offset_x_cm_median" (policy − expert, forward):
    float | None}}.
    """
    k = get_task(result["task"]).stages.index(result["grasp_stage"])
    groups = {"grasped": [], "missed": []}
    counts = {"grasped": 0, "missed": 0}
    for t in result["trials"]:
        p, e = t["policy"], t["expert"]
        group = "grasped" if p["stages"][k] else "missed"
        counts[group] += 1
        if p["close_step"] >= 0 and e["close_step"] >= 0:
            d = 100 * (np.asarray(p["close_body_in_base"]) - np.asarray(e["close_body_in_base"]))
            groups[group].append(d)
    out = {}
    for group, ds in groups.items():
        g = {"trials": counts[group], "closed": len(ds), "offset_cm_median": None,
             "offset_cm_p90": None, "offset_x_cm_median": None}  # fmt: skip
        if ds:
            d = np.asarray(ds)  # [closed, 2] cm
            dist = np.linalg.norm(d, axis=1)
            g["offset_cm_median"] = float(np.median(dist))
            g["offset_cm_p90"] = float(np.quantile(dist, 0.9))
            g["offset_x_cm_median"] = float(np.median(d[:, 0]))
        out[group] = g
    return out


def summary_lines(summary: dict) -> str:
    """One line per group of :func:`offset_summary`."""
    lines = []
    for group, g in summary.items():
        text = f"{group}: {g['trials']} trials, {g['closed']} with both closes"
        if g["closed"]:
            text += (
                f"; body offset from the expert's at the close: median "
                f"{g['offset_cm_median']:.1f} cm, p90 {g['offset_cm_p90']:.1f} cm, "
                f"forward {g['offset_x_cm_median']:+.1f} cm (median)"
            )
        lines.append(text)
    return "\n".join(lines)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = get_task(result["task"]).stages.index(result["grasp_stage"])
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for t in result["trials"]:
        p, e = t["policy"], t["expert"]
        if e["close_step"] >= 0:
            ex, ey = (100 * v for v in e["close_body_in_base"])
            ax[0].plot(ey, ex, "kx", ms=7)
        if p["close_step"] >= 0:
            px, py = (100 * v for v in p["close_body_in_base"])
            ax[0].plot(py, px, "o", color="tab:green" if p["stages"][k] else "tab:red", alpha=0.8)
    ax[0].set_xlabel(f"{result['body']} y in the base frame at the first close (cm, left +)")
    ax[0].set_ylabel("x, forward (cm)")
    ax[0].set_title(
        f"x: expert; o: policy ({result['grasp_stage']}: green yes, red no)", fontsize=9
    )
    ax[0].invert_xaxis()
    ax[0].grid(alpha=0.3)
    xs = np.arange(len(result["trials"]))
    ax[1].bar(xs - 0.2, [100 * t["policy"]["min_dist_xy"] for t in result["trials"]], 0.4,
              label="policy")  # fmt: skip
    ax[1].bar(xs + 0.2, [100 * t["expert"]["min_dist_xy"] for t in result["trials"]], 0.4,
              label="expert replay")  # fmt: skip
    ax[1].set_xticks(xs, [t["setting"][0] for t in result["trials"]])
    ax[1].set_xlabel("trial (setting)")
    ax[1].set_ylabel(f"closest horizontal TCP-{result['body']} distance (cm)")
    ax[1].legend(fontsize=8)
    ax[1].grid(alpha=0.3, axis="y")
    fig.suptitle(f"{Path(result['checkpoint']).name} on {result['task']}: "
                 f"{result['execution']}", fontsize=9)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, help="run directory")
    p.add_argument(
        "--layouts-from", required=True, metavar="DATASET",
        help="the recorded episodes whose layouts (and expert actions) are used",
    )  # fmt: skip
    p.add_argument("--task", required=True, help=f"one of: {', '.join(TASKS)}")
    p.add_argument("--per-setting", type=int, default=5, help="episodes per spatial setting")
    p.add_argument("--body", default=None, help="tracked body (default: the task's first)")
    p.add_argument("--arm", default="right", help="the gripper measured")
    p.add_argument("--steps-per-chunk", type=int, default=8)
    p.add_argument(
        "--ensemble", type=float, default=None, metavar="DECAY",
        help="execute the temporal ensemble of the chunks (as evaluate --ensemble)",
    )  # fmt: skip
    p.add_argument("--pano-source", choices=PANO_SOURCES, default="fisheye")
    p.add_argument("--out", default="runs/diagnose_grasp")
    args = p.parse_args(argv)
    if args.task not in TASKS:
        p.error(f"--task must be one of {', '.join(TASKS)}, got {args.task!r}")
    if args.per_setting < 1 or args.steps_per_chunk < 1:
        p.error("--per-setting and --steps-per-chunk must be >= 1")
    if args.ensemble is not None and not math.isfinite(args.ensemble):
        p.error(f"--ensemble must be finite, got {args.ensemble}")
    args.body = args.body or get_task(args.task).tracked_bodies[0]
    for path, what in ((args.checkpoint, "checkpoint"), (args.layouts_from, "dataset")):
        if not Path(path).is_dir():
            print(f"error: no {what} directory {path}", file=sys.stderr)
            return 2
    try:
        result = run(args)
    except (ValueError, FileNotFoundError, KeyError, policies.PolicyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result["summary"] = offset_summary(result)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "diagnose.json").write_text(json.dumps(result, indent=2))
    plot(result, out / "grasp_probe.png")
    print(table(result))
    print(summary_lines(result["summary"]))
    print(f"wrote {out / 'diagnose.json'} and {out / 'grasp_probe.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
