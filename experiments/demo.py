"""`make demo`: the whole loop on an embedded default, sized for a 2-core CPU (< 10 minutes).

1. collect Move Pen demonstrations with the scripted expert (every spatial setting; the base
   moves only as its spin / Ackermann / crab modes allow; the panorama comes through the
   robot's dual-fisheye path),
2. fit a prompt vocabulary and the norm stats,
3. train the CPU recipe (`cpu_pi05_move_pen`) with the privileged-state input: the object
   positions in the robot frame (in decimetres) beside the proprioceptive state, the odometry
   hidden, and the instruction alone in the prompt (RESULTS.md's P31 recipe, here at batch 32
   for 3,000 steps). A vision policy needs more training than ten CPU minutes allow
   (experiments/RESULTS.md); this one shows the learner, the action path and the simulator
   working together in closed loop,
4. evaluate it in closed loop in the plain-MuJoCo twin under the paper's protocol (15 trials
   over the three settings) and print the SCR / SR table; the stage plot, the rollout video
   and the JSON land in runs/demo/eval.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from data_pipeline import prompt_vocab, stats
from experiments import collect, evaluate, train

TASK = "move_pen"
# The privileged control of experiments/RESULTS.md (P24's inputs, P31's prompt) at the demo's
# size. Against the demo before it (positions in metres, odometry seen, the state's bins in the
# prompt, batch 16), on the same 2-core VM: the first stage in 13 of 15 trials against 10,
# SR 4 of 15 against 0, in 403 s (2026-12-25) against 356 (2026-12-24).
RECIPE = (
    "data.privileged_state=true",
    "data.privileged_scale=0.1",  # positions in decimetres: the policy follows them (P9)
    "data.hidden_state=base_x,base_y,base_theta",  # odometry hidden, as in P24's recipe
    "model.prompt_state=false",  # the 17 bins are ~70 of the 86 prompt tokens ...
    "model.max_token_len=24",  # ... and without them the step runs 1.75x as fast
    "batch_size_per_device=32",
)

EXPLAIN = """\
What the numbers mean: each trial is one uninterrupted closed-loop episode from a fresh
random layout (the pen on the front, left or right table). A stage is credited when its
condition first holds (approach_pen: a gripper within 5 cm of the pen; grasp_pen: the pen
lifted; place_pen: the pen in its holder). SCR is the mean fraction of stages completed, SR
the fraction of trials that complete all three, with its Wilson 95% interval. This policy
reads the objects' positions directly (privileged input), so it measures the learner and the
action path, not the vision; experiments/RESULTS.md has the image-based methods."""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--steps", type=int, default=3000, help="training steps")
    p.add_argument(
        "--trials", type=int, default=None, help="per setting (default: the paper's 15 per task)"
    )
    p.add_argument(
        "--override", action="append", default=[], metavar="FIELD=VALUE",
        help="a training config override after the demo's own (repeatable)",
    )  # fmt: skip
    args = p.parse_args(argv)
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    t0 = time.time()
    data = out / "data"
    print(f"== 1/4 collect {args.episodes} {TASK} episodes", flush=True)
    rc = collect.main(
        ["--task", TASK, "--episodes", str(args.episodes), "--out", str(data),
         "--image-size", "28", "--pano-height", "16"]
    )  # fmt: skip
    if rc:
        return rc
    print("== 2/4 prompt vocabulary and norm stats", flush=True)
    prompt_vocab.build(data)
    rc = stats.main([str(data)])
    if rc:
        return rc
    print(f"== 3/4 train the CPU recipe (privileged state) for {args.steps} steps", flush=True)
    rc = train.main(
        ["--config", f"cpu_pi05_{TASK}", "--no-progress", f"data.dataset={data}",
         *RECIPE, f"num_train_steps={args.steps}",
         f"optimizer.decay_steps={args.steps}", f"save_every={args.steps}", "log_every=500",
         f"checkpoint_dir={out / 'train'}", "overwrite=true", *args.override]
    )  # fmt: skip
    if rc:
        return rc
    print("== 4/4 closed-loop evaluation in the plain-MuJoCo twin", flush=True)
    flags = ["--checkpoint", str(out / "train"), "--task", TASK, "--envs", "15",
             "--backend", "twin", "--video-envs", "3", "--out", str(out / "eval")]  # fmt: skip
    if args.trials is not None:
        flags += ["--trials", str(args.trials)]
    rc = evaluate.main(flags)
    if rc:
        return rc
    (result,) = json.loads((out / "eval" / "results.json").read_text())
    first = result["overall"]["stage_names"][0]
    rate = result["overall"]["stage_rate"][first]
    print(EXPLAIN)
    print(f"First stage ({first}) completed in {100 * rate:.0f}% of the trials.")
    print(f"demo finished in {time.time() - t0:.0f} s; outputs in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
