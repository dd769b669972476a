"""The ablation grid of the paper's Table II: panorama-expert size × panorama encoder.

`python -m experiments.ablate --task move_pen --data DIR [--experts pano_50m ...]
    [--encoders ours siglip] [--trials 15] [--out runs/ablate] [field=value ...]`

Each cell trains a policy (`experiments.train`, resuming a cell that was already trained) and
evaluates it in closed loop (`experiments.evaluate`). Writes `ablation.md` (the table, with
Wilson 95% intervals), `ablation.json` and `ablation.png`. `--base-config debug` with
`--experts tiny_pano` runs the whole grid on tiny variants (CPU). `--base-config
cpu_panovla_<task>` runs Table II at the CPU tier: the experts default to tiny_pano_50m ..
tiny_pano_300m, in the full sizes' pattern (8 cells of about 25 minutes each on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from experiments import configs, evaluate, policies, train
from sim import metrics
from sim.render import PANO_SOURCES
from sim.tasks import get_task

ENCODER_METHODS = {"ours": "panovla", "siglip": "panovla_siglip"}


def cell_config(
    base: str, task: str, encoder: str, expert: str, data: str, out: Path, overrides: list[str]
):
    cfg = configs.get_config(base if base else f"panovla_{task}")
    cfg = dataclasses.replace(
        cfg,
        name=f"{ENCODER_METHODS[encoder]}_{expert}_{task}",
        model=dataclasses.replace(
            cfg.model, method=ENCODER_METHODS[encoder], pano_expert_variant=expert
        ),
        checkpoint_dir=str(out / f"{encoder}_{expert}"),
    )
    if data:
        cfg = dataclasses.replace(
            cfg, data=dataclasses.replace(cfg.data, source="dataset", dataset=data)
        )
    return configs.apply_overrides(cfg, overrides)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = [f"{r['encoder']}\n{r['expert']}" for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(1.5 + 1.2 * len(rows), 3.2))
    scr = [r["scr"] for r in rows]
    sr = [r["sr"] for r in rows]
    lo = [r["sr"] - r["sr_ci"][0] for r in rows]
    hi = [r["sr_ci"][1] - r["sr"] for r in rows]
    ax.bar(x - 0.2, scr, 0.4, label="SCR")
    ax.bar(x + 0.2, sr, 0.4, yerr=[lo, hi], capsize=3, label="SR (95% CI)")
    ax.set_xticks(x, labels)
    ax.set_ylim(0, 1.05)
    ax.legend()
    ax.set_title("panorama expert size × encoder")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True, choices=configs.TASKS)
    p.add_argument("--data", default="", help="dataset root (default: the config's)")
    p.add_argument(
        "--experts", nargs="+", default=None,
        help="panorama-expert variants (default: pano_50m..pano_300m; with a cpu_ base config "
        "their CPU-tier twins tiny_pano_50m..tiny_pano_300m)",
    )  # fmt: skip
    p.add_argument(
        "--encoders", nargs="+", default=["ours", "siglip"], choices=sorted(ENCODER_METHODS)
    )
    p.add_argument(
        "--siglip-experts",
        nargs="*",
        default=None,
        help="expert sizes for the SigLIP rows (default: pano_100m, as the paper)",
    )
    p.add_argument("--base-config", default="", help="registered config the cells start from")
    p.add_argument(
        "--trials", type=int, default=None, help="per setting (default: the paper's 15 per task)"
    )
    p.add_argument("--backend", choices=evaluate.BACKENDS, default="auto", help="as for evaluate")
    p.add_argument("--pano-source", choices=PANO_SOURCES, default="fisheye", help="as for evaluate")
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--out", default="runs/ablate")
    p.add_argument("overrides", nargs="*", help="field=value overrides for every cell")
    args = p.parse_args(argv)
    if args.experts is None:
        cpu = args.base_config.startswith("cpu_")
        args.experts = list(
            configs.CPU_PANO_EXPERTS if cpu else (f"pano_{s}" for s in configs.PANO_EXPERT_SIZES)
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    siglip_experts = args.siglip_experts
    if siglip_experts is None:
        siglip_experts = [e for e in args.experts if e.endswith("100m")] or args.experts[:1]
    cells = [
        (enc, e)
        for enc in args.encoders
        for e in (args.experts if enc == "ours" else siglip_experts)
    ]
    rows = []
    for encoder, expert in cells:
        try:
            cfg = cell_config(
                args.base_config, args.task, encoder, expert, args.data, out, args.overrides
            )
            cfg.check_sources()
        except (configs.ConfigError, ValueError) as e:
            print(f"config error: {e}", file=sys.stderr)
            return 2
        print(f"== cell {encoder} / {expert}", flush=True)
        settings = list(get_task(args.task).settings)
        # The paper runs each ablation cell for 15 trials on Move Pen: its protocol by default.
        trials = (
            {s: args.trials for s in settings}
            if args.trials
            else metrics.trial_plan(settings, "paper")
        )
        train.run(cfg, progress=True)
        res = evaluate.evaluate_policy(
            policies.load_policy(cfg.run_dir, num_steps=10),
            cfg.run_dir,
            args.task,
            trials=trials,
            settings=settings,
            envs=args.envs,
            steps_per_chunk=8,
            max_steps=None,
            seed=0,
            backend=evaluate.resolve_backend(args.backend),
            pano_source=args.pano_source,
        )
        o = res["overall"]
        rows.append(
            {
                "encoder": encoder,
                "expert": expert,
                "scr": o["scr"],
                "sr": o["sr"],
                "sr_ci": o["sr_ci"],
                "trials": o["num_trials"],
                "run_dir": cfg.run_dir,
            }
        )
    lines = ["| encoder | expert | trials | SCR | SR (95% CI) |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['encoder']} | {r['expert']} | {r['trials']} | {100 * r['scr']:.1f}% |"
            f" {100 * r['sr']:.1f}% ({100 * r['sr_ci'][0]:.0f}–"
            f"{100 * r['sr_ci'][1]:.0f}%) |"
        )
    table = "\n".join(lines)
    (out / "ablation.md").write_text(table + "\n")
    (out / "ablation.json").write_text(json.dumps(rows, indent=2))
    plot(rows, out / "ablation.png")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
