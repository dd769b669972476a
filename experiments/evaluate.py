"""Closed-loop evaluation in batched MJX: SCR, SR, per-stage curves, Wilson 95% intervals.

`python -m experiments.evaluate --checkpoint DIR [DIR ...] --task T [T ...] [--trials N]
    [--setting S ...] [--envs N] [--steps-per-chunk 8] [--out DIR]`
`python -m experiments.evaluate --config NAME [field=value ...] --task T ...`: the same loop
    with a config's fresh random weights, for the throughput figures (env-steps/s and the
    split between policy, physics and rendering) at sizes no checkpoint exists for yet.

For every checkpoint × task × spatial setting, N trials run as batches of `--envs` parallel
MJX envs: the policy sees the three local views, the ERP panorama and the state, predicts a
32-step chunk, the envs execute `--steps-per-chunk` of it (relative actions made absolute by
the policy's output transform), repeat until the episode ends. Writes `results.json`,
`results.md` (one row per checkpoint and task), a per-stage
bar chart `stages_<task>.png` (bars: stage completion; dashed: cumulative success, as the
paper's Wipe Table figure) and `rollouts_<task>.mp4` (panorama and local views side by side).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from experiments import policies
from sim import metrics
from sim.env import Env
from sim.rollout import ClosedLoop
from sim.tasks import get_task


def policy_fn_for(policy):
    """The rollout's policy_fn over the Policy's batched raw-observation interface."""

    def fn(obs: dict) -> np.ndarray:
        n = obs["state"].shape[0]
        raws = [
            {
                "images": {c: v[i] for c, v in obs["images"].items()},
                "pano": obs["pano"][i],
                "state": obs["state"][i],
                "prompt": obs["prompt"][i],
                **({"privileged": obs["privileged"][i]} if "privileged" in obs else {}),
            }
            for i in range(n)
        ]
        return policy.infer_batch(raws)["actions"]

    return fn


@functools.lru_cache(maxsize=16)
def closed_loop(task: str, num_envs: int, setting: str, max_steps: int | None, image_size: int,
                pano_height: int) -> ClosedLoop:  # fmt: skip
    """One jitted env batch per task, setting and size: a sweep compiles the simulator once for
    all the checkpoints it evaluates, not once per checkpoint."""
    env = Env(task, num_envs=num_envs, setting=setting, max_steps=max_steps)
    return ClosedLoop(env, image_size=image_size, pano_height=pano_height)


def evaluate_policy(
    policy,
    label: str,
    task: str,
    *,
    trials: int,
    settings: list[str],
    envs: int,
    steps_per_chunk: int,
    max_steps: int | None,
    seed: int,
    video_envs: int = 0,
    progress: bool = True,
) -> dict:
    """Every trial of every setting of one task, for one policy (``label`` names it in the
    results: its run directory, or ``random:<config>``)."""
    cfg = policy.config
    fn = policy_fn_for(policy)
    stage_names = get_task(task).stages
    completed, groups, frames = [], [], []
    timing = {"policy_s": 0.0, "sim_s": 0.0, "render_s": 0.0, "env_steps": 0}
    for setting in settings:
        loop = closed_loop(task, min(envs, trials), setting, max_steps, cfg.image_size[0],
                           cfg.pano_size[0])  # fmt: skip
        env = loop.env
        setting_stages = []
        batches = -(-trials // env.num_envs)
        for b in tqdm(
            range(batches), desc=f"{Path(label).name} {task}/{setting}", disable=not progress
        ):
            rng = jax.random.fold_in(jax.random.key(seed), b)
            res = loop.run(
                fn, rng, steps_per_chunk=steps_per_chunk, video_envs=video_envs if not frames else 0
            )
            frames = frames or res.frames
            setting_stages.append(res.stages)
            timing["policy_s"] += res.policy_s
            timing["sim_s"] += res.sim_s
            timing["render_s"] += res.render_s
            timing["env_steps"] += res.steps * env.num_envs
        completed.append(np.concatenate(setting_stages)[:trials])
        groups += [setting] * len(completed[-1])
    # Pooled over every trial of every setting exactly as sim.metrics defines it ("all").
    by_setting = metrics.evaluate_by_group(np.concatenate(completed), stage_names, groups)
    overall = by_setting.pop("all")
    return {
        "checkpoint": str(label),
        "method": cfg.method,
        "task": task,
        "overall": overall.to_dict(),
        "settings": {s: r.to_dict() for s, r in by_setting.items()},
        "timing": timing,
        "frames": frames,
    }


def plot_stages(results: list[dict], path: Path) -> None:
    """Per-stage completion bars per method, cumulative success as dashed lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = results[0]["overall"]["stage_names"]
    x = np.arange(len(names))
    width = 0.8 / len(results)
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(names), 3.4))
    for i, r in enumerate(results):
        o = r["overall"]
        label = f"{r['method']} ({Path(r['checkpoint']).name})"
        rate = np.array([o["stage_rate"][s] for s in names])  # to_dict keys stages by name
        err = np.array([o["stage_ci"][s] for s in names]).T
        yerr = np.abs(err - rate[None])
        bars = ax.bar(
            x + (i - (len(results) - 1) / 2) * width,
            rate,
            width,
            yerr=yerr,
            capsize=2,
            label=label,
            alpha=0.8,
        )
        ax.plot(x, [o["cumulative"][s] for s in names], "--o", color=bars[0].get_facecolor(), ms=3)
    ax.set_xticks(x, names, rotation=15)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("stage completion")
    ax.set_title(f"{results[0]['task']}: stages (bars) and cumulative success (dashed)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> None:
    import imageio.v2 as imageio

    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7) as w:
        for f in frames:
            w.append_data(f)


def table(results: list[dict]) -> str:
    lines = [
        "| task | method | checkpoint | trials | SCR | SR (95% CI) |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        o = r["overall"]
        lo, hi = o["sr_ci"]
        lines.append(
            f"| {r['task']} | {r['method']} | {Path(r['checkpoint']).name} | {o['num_trials']} | "
            f"{100 * o['scr']:.1f}% | {100 * o['sr']:.1f}% ({100 * lo:.0f}–{100 * hi:.0f}%) |"
        )
    return "\n".join(lines)


def _settings_for(task_name: str, requested: list[str] | None) -> list[str]:
    task = get_task(task_name)
    settings = requested or list(task.settings)
    unknown = [s for s in settings if s not in task.settings]
    if unknown:
        raise ValueError(f"task {task_name} has settings {list(task.settings)}, not {unknown}")
    return settings


def _policies(args):
    """(label, policy) for each checkpoint, or the one fresh-weight policy of --config."""
    if args.config:
        policy = policies.fresh_policy(args.config, args.overrides, num_steps=args.num_steps)
        yield f"random:{args.config}", policy
        return
    for ckpt in args.checkpoint:
        yield ckpt, policies.load_policy(ckpt, num_steps=args.num_steps)


def run(args) -> list[dict]:
    """The sweep: every checkpoint × task × spatial setting."""
    plan = {task: _settings_for(task, args.setting) for task in args.task}  # check all first
    policies = list(_policies(args))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for task, settings in plan.items():
        task_results = []
        for label, policy in policies:
            t0 = time.time()
            r = evaluate_policy(
                policy,
                label,
                task,
                trials=args.trials,
                settings=settings,
                envs=args.envs,
                steps_per_chunk=args.steps_per_chunk,
                max_steps=args.max_steps,
                seed=args.seed,
                video_envs=args.video_envs,
            )
            r["wall_s"] = time.time() - t0
            t = r["timing"]
            busy = t["policy_s"] + t["sim_s"] + t["render_s"]
            t["env_steps_per_s"] = t["env_steps"] / max(busy, 1e-9)
            task_results.append(r)
        frames = next((r["frames"] for r in task_results if r["frames"]), [])
        if frames:
            write_video(frames, out / f"rollouts_{task}.mp4", fps=25 / args.steps_per_chunk)
        for r in task_results:
            r.pop("frames")
        plot_stages(task_results, out / f"stages_{task}.png")
        results.extend(task_results)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    (out / "results.md").write_text(table(results) + "\n")
    return results


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", nargs="+", help="run directories")
    src.add_argument("--config", help="a config with fresh random weights (throughput only)")
    p.add_argument("overrides", nargs="*", help="config field=value overrides (with --config)")
    p.add_argument("--task", nargs="+", required=True, help="one or more tasks (a sweep)")
    p.add_argument("--trials", type=int, default=15, help="trials per spatial setting")
    p.add_argument("--setting", nargs="*", help="spatial settings (default: all of the task)")
    p.add_argument("--envs", type=int, default=16, help="parallel envs per batch")
    p.add_argument("--steps-per-chunk", type=int, default=8)
    p.add_argument("--max-steps", type=int, default=None, help="episode length (task default)")
    p.add_argument("--num-steps", type=int, default=10, help="flow steps per chunk")
    p.add_argument("--video-envs", type=int, default=2, help="envs shown in the mp4 (0: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/eval")
    args = p.parse_args(argv)
    if args.overrides and not args.config:
        p.error("overrides apply to --config only")
    for ckpt in args.checkpoint or ():
        if not Path(ckpt).exists():
            print(f"error: no checkpoint directory {ckpt}", file=sys.stderr)
            return 2
    try:
        results = run(args)
    except (ValueError, FileNotFoundError, KeyError, policies.PolicyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table(results))
    for r in results:
        t = r["timing"]
        print(
            f"{Path(r['checkpoint']).name}: {t['env_steps']} env-steps, policy {t['policy_s']:.1f}"
            f" s, sim {t['sim_s']:.1f} s, render {t['render_s']:.1f} s"
        )
    print(f"wrote {args.out}/results.json, results.md, stages_<task>.png, rollouts_<task>.mp4")
    return 0


if __name__ == "__main__":
    sys.exit(main())
