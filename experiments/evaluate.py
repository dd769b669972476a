"""Closed-loop evaluation in simulation: SCR, SR, per-stage curves, Wilson 95% intervals.

`python -m experiments.evaluate --checkpoint DIR [DIR ...] --task T [T ...] [--trials N]
    [--setting S ...] [--envs N] [--steps-per-chunk 8] [--out DIR]`
`python -m experiments.evaluate --config NAME [field=value ...] --task T ...`: the same loop
    with a config's fresh random weights, for the throughput figures (env-steps/s and the
    split between policy, physics and rendering) at sizes no checkpoint exists for yet.

`python -m experiments.evaluate --replay DATASET --task T`: the dataset's recorded expert actions
    as the policy, each episode from its recorded reset key, through the same output transform,
    chunk execution and action clipping a trained policy goes through: the check that the
    evaluation path reproduces the expert (experiments/RESULTS.md).

`--positions-from RUN` and `--position-noise METRES` (twin, a privileged-state policy): the policy
reads RUN's position estimate from the views, or the true positions with Gaussian noise per query,
instead of the true ones: how precise a position a policy that can use one needs, and whether
the views give it (``sim.closed_loops.PositionSource``; experiments/RESULTS.md, 2026-12-24).

`--backend mjx` steps batched MJX envs (jitted; the GPU path), `--backend twin` steps as many
plain-MuJoCo twins in lockstep with batched cameras (`sim.twin_rollout`; the CPU path: MJX
compiles for minutes per batch shape on a CPU); `auto` picks twin on a CPU, mjx elsewhere.

Trials: `--protocol paper` (the default) runs 15 trials per TASK spread over its spatial
settings as evenly as possible, as the paper does; `--protocol wide` runs at least 100 per
(task, setting) for tight intervals; `--trials N` runs N per setting (protocol "custom").
The table names the protocol. For every checkpoint × task × spatial setting, the trials run
as batches of `--envs` parallel
envs: the policy sees the three local views, the ERP panorama and the state, predicts a
32-step chunk, the envs execute `--steps-per-chunk` of it (relative actions made absolute by
the policy's output transform), repeat until the episode ends. Writes `results.json`,
`results.md` (one row per checkpoint and task), a per-stage
bar chart `stages_<task>.png` (bars: stage completion; dashed: cumulative success, as the
paper's Wipe Table figure) and `rollouts_<task>.mp4` (panorama and local views side by side).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from data_pipeline import Dataset
from data_pipeline.manifest import NORM_STATS_NAME
from data_pipeline.replay import (
    ReplayPolicy,
    episodes_by_setting,
    first_frame_reset_key,
    reset_key_data,
)
from data_pipeline.transforms import load_norm_stats
from experiments import policies
from experiments.policies import load_policy
from sim import metrics
from sim.closed_loops import PositionSource, closed_loop, policy_fn_for
from sim.render import PANO_SOURCES
from sim.tasks import get_task

BACKENDS = ("auto", "mjx", "twin")


def resolve_backend(backend: str) -> str:
    """``auto`` → ``twin`` on a CPU (MJX compiles for minutes there), ``mjx`` elsewhere."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "auto":
        return "twin" if jax.default_backend() == "cpu" else "mjx"
    return backend


def evaluate_policy(
    policy,
    label: str,
    task: str,
    *,
    trials: int | dict[str, int],
    settings: list[str],
    envs: int,
    steps_per_chunk: int,
    max_steps: int | None,
    seed: int,
    video_envs: int = 0,
    progress: bool = True,
    backend: str = "mjx",
    pano_source: str = "direct",
    layouts: dict[str, list] | None = None,
    ensemble: float | None = None,
    positions: PositionSource | None = None,
) -> dict:
    """Every trial of every setting of one task, for one policy (``label`` names it in the
    results: its run directory, or ``random:<config>``).

    layouts: reset keys per setting to start the trials from instead of fresh ones from
    ``seed`` (twin only; :func:`dataset_layouts`), e.g. a training set's own layouts, which
    tells fitting from generalisation.
    ensemble: execute the temporal ensemble of overlapping chunks with this decay rate
    (``TwinClosedLoop.run_from``; twin only) instead of each chunk's actions in order.
    positions: what a privileged-state policy reads in place of the true positions
    (:class:`sim.closed_loops.PositionSource`); its summary goes into the results."""
    if layouts is not None and backend != "twin":
        raise ValueError("layouts from a dataset are evaluated with --backend twin")
    if ensemble is not None and backend != "twin":
        raise ValueError("temporal ensembling (--ensemble) is evaluated with --backend twin")
    twin_kw = {} if ensemble is None else {"ensemble": ensemble}
    cfg = policy.config
    fn = policy_fn_for(policy)
    privileged = bool(policy.metadata.get("privileged_state", False))
    if positions is not None:
        if not privileged:
            raise ValueError(
                f"{label}: --positions-from and --position-noise replace a privileged-state "
                "policy's positions; this run was trained without them"
            )
        fn = positions.wrap(fn)
    stage_names = get_task(task).stages
    completed, groups, frames = [], [], []
    timing = {"policy_s": 0.0, "sim_s": 0.0, "render_s": 0.0, "env_steps": 0}
    # The same split over every batch but each setting's first, which pays the compiles of the
    # policy and of a new env batch: the steady rate of a long evaluation.
    warm = {"policy_s": 0.0, "sim_s": 0.0, "render_s": 0.0, "env_steps": 0}
    for setting in settings:
        n = trials[setting] if isinstance(trials, dict) else trials  # this setting's trials
        loop = closed_loop(task, min(envs, n), setting, max_steps, cfg.image_size[0],
                           cfg.pano_size[0], backend, privileged, pano_source)  # fmt: skip
        setting_stages = []
        batches = -(-n // loop.num_envs)
        for b in tqdm(
            range(batches), desc=f"{Path(label).name} {task}/{setting}", disable=not progress
        ):
            video = video_envs if not frames else 0
            if layouts is None:
                rng = jax.random.fold_in(jax.random.key(seed), b)
                res = loop.run(
                    fn, rng, steps_per_chunk=steps_per_chunk, video_envs=video, **twin_kw
                )
            else:
                keys = layouts[setting][b * loop.num_envs : (b + 1) * loop.num_envs]
                keys += keys[:1] * (loop.num_envs - len(keys))  # fill the last batch
                res = loop.run_from(
                    fn, keys, steps_per_chunk=steps_per_chunk, video_envs=video, **twin_kw
                )
            frames = frames or res.frames
            setting_stages.append(res.stages)
            for split in (timing, warm) if b else (timing,):
                split["policy_s"] += res.policy_s
                split["sim_s"] += res.sim_s
                split["render_s"] += res.render_s
                split["env_steps"] += res.steps * loop.num_envs
        completed.append(np.concatenate(setting_stages)[:n])
        groups += [setting] * len(completed[-1])
    # Pooled over every trial of every setting exactly as sim.metrics defines it ("all").
    by_setting = metrics.evaluate_by_group(np.concatenate(completed), stage_names, groups)
    overall = by_setting.pop("all")
    out = {
        "checkpoint": str(label),
        "method": cfg.method,
        "task": task,
        "overall": overall.to_dict(),
        "settings": {s: r.to_dict() for s, r in by_setting.items()},
        "timing": {**timing, "warm": warm} if warm["env_steps"] else timing,
        "frames": frames,
    }
    if positions is not None:
        out["positions"] = positions.summary()
    return out


def dataset_layouts(dataset: str, task: str, settings: list[str], per_setting: int) -> dict:
    """The first ``per_setting`` recorded reset keys of each setting of ``task`` in a dataset:
    {setting: [key]}. Raises ValueError when a setting has fewer episodes."""
    ds = Dataset(dataset)
    picked = episodes_by_setting(ds, task, settings, per_setting, noun="layouts")
    return {
        s: [
            jax.random.wrap_key_data(first_frame_reset_key(ds, i, f"{dataset} episode {i}"))
            for i in idx
        ]
        for s, idx in picked.items()
    }


def evaluate_replay(
    dataset: str,
    task: str,
    *,
    envs: int,
    steps_per_chunk: int,
    horizon: int = 32,
    progress: bool = True,
) -> dict:
    """The dataset's episodes of ``task`` replayed open loop through the policy-side action
    transforms (``data_pipeline.replay``), each from its recorded reset key, in the twin."""
    ds = Dataset(dataset)
    picked = [i for i, e in enumerate(ds.episodes) if e["task"] == task]
    if not picked:
        raise ValueError(f"{dataset}: no episode of task {task!r}")
    norm_stats = load_norm_stats(Path(dataset) / NORM_STATS_NAME)
    stage_names = get_task(task).stages
    completed, groups = [], []
    timing = {"policy_s": 0.0, "sim_s": 0.0, "render_s": 0.0, "env_steps": 0}
    for lo in tqdm(range(0, len(picked), envs), desc=f"replay {task}", disable=not progress):
        episodes = [ds.episode(i) for i in picked[lo : lo + envs]]
        keys = [jax.random.wrap_key_data(reset_key_data(e, f"{dataset} episode {i}"))
                for e, i in zip(episodes, picked[lo : lo + envs])]  # fmt: skip
        settings = [e.spatial_setting for e in episodes]
        # Cameras at 8 px: the replayed actions never look at them.
        loop = closed_loop(task, len(episodes), None, None, 8, 8, "twin")
        policy = ReplayPolicy(
            episodes, norm_stats, horizon=horizon, steps_per_chunk=steps_per_chunk
        )
        res = loop.run_from(policy, keys, settings, steps_per_chunk=steps_per_chunk)
        completed.append(res.stages)
        groups += settings
        timing["sim_s"] += res.sim_s
        timing["env_steps"] += res.steps * len(episodes)
    by_setting = metrics.evaluate_by_group(np.concatenate(completed), stage_names, groups)
    overall = by_setting.pop("all")
    return {
        "checkpoint": f"replay:{dataset}",
        "method": "expert replay",
        "task": task,
        "overall": overall.to_dict(),
        "settings": {s: r.to_dict() for s, r in by_setting.items()},
        "timing": timing,
        "frames": [],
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
        "| task | method | checkpoint | protocol | trials | SCR | SR (95% CI) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        o = r["overall"]
        lo, hi = o["sr_ci"]
        lines.append(
            f"| {r['task']} | {r['method']} | {Path(r['checkpoint']).name} | "
            f"{r.get('protocol', 'custom')} | {o['num_trials']} | "
            f"{100 * o['scr']:.1f}% | {100 * o['sr']:.1f}% ({100 * lo:.0f}–{100 * hi:.0f}%) |"
        )
    return "\n".join(lines)


def trial_counts(task: str, settings: list[str], args) -> dict[str, int]:
    """{setting: trials} of one task: ``--trials`` per setting, else the protocol's plan."""
    if args.trials is not None:
        return {s: args.trials for s in settings}
    return metrics.trial_plan(settings, args.protocol)


def protocol_name(args) -> str:
    return "custom" if args.trials is not None else args.protocol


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
        policy = policies.fresh_policy(
            args.config, args.overrides, num_steps=args.num_steps, noise_scale=args.noise_scale
        )
        yield f"random:{args.config}", policy
        return
    for ckpt in args.checkpoint:
        yield (
            ckpt,
            policies.load_policy(ckpt, num_steps=args.num_steps, noise_scale=args.noise_scale),
        )


def run(args) -> list[dict]:
    """The sweep: every checkpoint × task × spatial setting."""
    plan = {task: _settings_for(task, args.setting) for task in args.task}  # check all first
    policies = [] if args.replay else list(_policies(args))
    # one estimator for the whole sweep (--positions-from)
    estimator = load_policy(args.positions_from) if args.positions_from and policies else None
    backend = resolve_backend(args.backend)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for task, settings in plan.items():
        task_results = []
        if args.replay:
            t0 = time.time()
            r = evaluate_replay(
                args.replay, task, envs=args.envs, steps_per_chunk=args.steps_per_chunk
            )
            r["wall_s"] = time.time() - t0
            r["protocol"] = "replay"
            task_results.append(r)
        counts = trial_counts(task, settings, args)
        layouts = None
        if args.layouts_from and policies:
            layouts = dataset_layouts(args.layouts_from, task, settings, max(counts.values()))
        for label, policy in policies:
            t0 = time.time()
            r = evaluate_policy(
                policy,
                label,
                task,
                trials=counts,
                settings=settings,
                envs=args.envs,
                steps_per_chunk=args.steps_per_chunk,
                max_steps=args.max_steps,
                seed=args.seed,
                video_envs=args.video_envs,
                backend=backend,
                pano_source=args.pano_source,
                layouts=layouts,
                ensemble=args.ensemble,
                positions=(
                    PositionSource(estimator, args.position_noise, seed=args.seed)
                    if estimator is not None or args.position_noise
                    else None
                ),
            )
            r["wall_s"] = time.time() - t0
            r["protocol"] = protocol_name(args)
            if layouts is not None:
                r["layouts_from"] = str(args.layouts_from)
            r["sampler"] = {"num_steps": policy.num_steps, "noise_scale": policy.noise_scale}
            r["execution"] = {"steps_per_chunk": args.steps_per_chunk, "ensemble": args.ensemble}
            for t in (r["timing"], r["timing"].get("warm")):
                if t is not None:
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
    src.add_argument("--replay", metavar="DATASET", help="recorded expert actions as the policy")
    p.add_argument("overrides", nargs="*", help="config field=value overrides (with --config)")
    p.add_argument("--task", nargs="+", required=True, help="one or more tasks (a sweep)")
    p.add_argument("--trials", type=int, default=None, help="trials per spatial setting (custom)")
    p.add_argument(
        "--protocol", choices=metrics.PROTOCOLS, default="paper",
        help="paper: 15 per task over its settings; wide: >= 100 per setting",
    )  # fmt: skip
    p.add_argument("--setting", nargs="*", help="spatial settings (default: all of the task)")
    p.add_argument("--envs", type=int, default=16, help="parallel envs per batch")
    p.add_argument("--steps-per-chunk", type=int, default=8, help="control steps per query")
    p.add_argument(
        "--ensemble", type=float, default=None, metavar="DECAY",
        help="execute the temporal ensemble of the overlapping chunks (ACT), weights "
        "exp(-DECAY * i) from the oldest (> 0: the oldest weigh most; < 0: the newest); twin",
    )  # fmt: skip
    p.add_argument("--max-steps", type=int, default=None, help="episode length (task default)")
    p.add_argument("--num-steps", type=int, default=10, help="flow steps per chunk")
    p.add_argument(
        "--noise-scale", type=float, default=1.0,
        help="the flow's starting noise × this (1: sample the policy; 0: its deterministic chunk)",
    )  # fmt: skip
    p.add_argument("--video-envs", type=int, default=2, help="envs shown in the mp4 (0: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--backend", choices=BACKENDS, default="auto",
        help="mjx (batched, jitted), twin (plain MuJoCo), auto: twin on a CPU",
    )  # fmt: skip
    p.add_argument(
        "--pano-source",
        choices=PANO_SOURCES,
        default="fisheye",
        help="the ERP stitched from the dual fisheye (as collect's default) or ray-cast directly",
    )
    p.add_argument(
        "--positions-from", metavar="CHECKPOINT",
        help="a privileged-state policy reads this run's position estimate from the views "
        "(its auxiliary head, e.g. model.pano_aux_source=views) instead of the true "
        "positions; twin",
    )  # fmt: skip
    p.add_argument(
        "--position-noise", type=float, default=0.0, metavar="METRES",
        help="Gaussian noise per query on the x, y a privileged-state policy reads; twin",
    )  # fmt: skip
    p.add_argument(
        "--layouts-from", metavar="DATASET",
        help="start each trial from a recorded episode's reset key (e.g. the training set's:"
        " fitting vs generalisation); twin backend",
    )  # fmt: skip
    p.add_argument("--out", default="runs/eval")
    args = p.parse_args(argv)
    if args.overrides and not args.config:
        p.error("overrides apply to --config only")
    if not (math.isfinite(args.noise_scale) and args.noise_scale >= 0):
        p.error(f"--noise-scale must be finite and >= 0, got {args.noise_scale}")
    if args.ensemble is not None and not math.isfinite(args.ensemble):
        p.error(f"--ensemble must be finite, got {args.ensemble}")
    if not (math.isfinite(args.position_noise) and args.position_noise >= 0):
        p.error(f"--position-noise must be finite and >= 0 metres, got {args.position_noise}")
    if (args.positions_from or args.position_noise) and not args.checkpoint:
        p.error("--positions-from and --position-noise apply to --checkpoint policies")
    if args.positions_from and not Path(args.positions_from).exists():
        print(f"error: no checkpoint directory {args.positions_from}", file=sys.stderr)
        return 2
    if args.layouts_from and args.replay:
        p.error("--layouts-from is for policies; --replay already uses its dataset's layouts")
    for ckpt in list(args.checkpoint or ()) + ([args.replay] if args.replay else []):
        if not Path(ckpt).exists():
            print(f"error: no checkpoint directory {ckpt}", file=sys.stderr)
            return 2
    if args.layouts_from and not Path(args.layouts_from).is_dir():
        print(f"error: no dataset directory {args.layouts_from}", file=sys.stderr)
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
        if "positions" in r:
            q = r["positions"]
            print(
                f"  positions read: {q['estimator'] or 'the true ones'}, noise {q['noise_m']} m;"
                f" planar error median {q['error_cm_median']:.1f} cm over {q['queries']} queries"
            )
        if "warm" in t:
            w = t["warm"]
            print(
                f"  after each setting's first batch (compiled): {w['env_steps']} env-steps,"
                f" {w['env_steps_per_s']:.1f}/s; policy {w['policy_s']:.1f} s, sim"
                f" {w['sim_s']:.1f} s, render {w['render_s']:.1f} s"
            )
    print(f"wrote {args.out}/results.json, results.md, stages_<task>.png, rollouts_<task>.mp4")
    return 0


if __name__ == "__main__":
    sys.exit(main())
