"""`make demo`: the whole loop on an embedded default, sized for a 2-core CPU (< 10 minutes).

1. collect Move Pen demonstrations with the scripted expert (every spatial setting),
2. train a tiny SentencePiece tokenizer on the prompts and compute norm stats,
3. train the tiny PanoVLA (`debug` config) on the episodes,
4. evaluate it in closed loop in batched MJX and print the SCR / SR table; the stage plot,
   rollout video and JSON land in runs/demo/eval.

The tiny model is far too small and too briefly trained to solve the task; the demo shows the
system working end to end, not the paper's numbers (see experiments/RESULTS.md for those).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from data_pipeline import prompt_vocab, stats
from experiments import collect, evaluate, train

TASK = "move_pen"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--trials", type=int, default=2, help="trials per spatial setting")
    # MJX steps slowly on a CPU (contacts, 10 substeps per control step): short episodes.
    p.add_argument("--eval-steps", type=int, default=100, help="control steps per trial")
    args = p.parse_args(argv)
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    t0 = time.time()
    data = out / "data"
    print(f"== 1/4 collect {args.episodes} {TASK} episodes", flush=True)
    rc = collect.main(
        [
            "--task",
            TASK,
            "--episodes",
            str(args.episodes),
            "--out",
            str(data),
            "--image-size",
            "28",
            "--pano-height",
            "16",
        ]
    )
    if rc:
        return rc
    print("== 2/4 tokenizer and norm stats", flush=True)
    prompt_vocab.build(data)
    stats.main([str(data)])
    print(f"== 3/4 train the tiny PanoVLA for {args.steps} steps", flush=True)
    rc = train.main(
        [
            "--config",
            "debug",
            "--no-progress",
            "data.source=dataset",
            f"data.dataset={data}",
            "data.num_workers=0",
            "model.max_token_len=96",
            f"num_train_steps={args.steps}",
            "save_every=100",
            f"checkpoint_dir={out / 'train'}",
            "overwrite=true",
        ]
    )
    if rc:
        return rc
    print("== 4/4 closed-loop evaluation in MJX", flush=True)
    rc = evaluate.main(
        [
            "--checkpoint",
            str(out / "train"),
            "--task",
            TASK,
            "--trials",
            str(args.trials),
            "--envs",
            str(args.trials),
            "--out",
            str(out / "eval"),
            "--video-envs",
            "2",
            "--max-steps",
            str(args.eval_steps),
        ]
    )
    print(f"demo finished in {time.time() - t0:.0f} s; outputs in {out}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
