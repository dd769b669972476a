"""Does a policy's position estimate read the target, or the robot's pose at the table?

    python -m experiments.shift_gain --checkpoint RUN [--frames 12] [--shift 0.1] [--out F.json]

On an expert's path the robot's pose relative to the table says where the target is, because
the expert drives at it; a views estimator can learn that in place of the target's pixels and
still be precise on held-out expert frames (experiments/RESULTS.md, "The views estimate reads
the robot's pose, not the pen"). This test separates the two. The expert runs from fresh keys
(``fold_in(key(seed), i)``; the default seed is disjoint from collect's 0–N) to the first frame
where the target lies within ``--near`` of the base; there the target alone is moved by
±``--shift`` sideways, then forward, in the base frame (``sim.body_shift``), the scene is
rendered again and the policy's auxiliary position head asked again. Per axis the gain is the
change of the estimate along the move per unit of move, the mean of both signs: 1 if the
estimate follows the target, 0 if it reads something else. Reports the median and quartiles
per axis, and the estimate's error on the unmoved frames.

The policy must have the auxiliary head (``model.pano_aux_dim`` > 0, whatever its source);
its images go through the run's own transforms and image codec, as in closed loop.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from data_pipeline.manifest import write_json_atomic
from experiments import policies
from sim.body_shift import MAX_SHIFT, TARGETS, FreeBodyShift, base_to_world
from sim.cameras import Cameras
from sim.env import MujocoEnv
from sim.experts import make_expert
from sim.render import PANO_SOURCES

# An estimator: the env's current state → the target's estimated (x, y) in the base frame [2].
Estimator = Callable[[MujocoEnv], np.ndarray]
AXES = {"sideways": np.array([0.0, 1.0]), "forward": np.array([1.0, 0.0])}  # base frame


def target_slice(env: MujocoEnv) -> slice:
    """Where the task's target's (x, y) lie in ``privileged_state`` and the auxiliary head."""
    body, _ = TARGETS[env.task.name]
    k = list(env.task.tracked_bodies).index(body)
    return slice(3 * k, 3 * k + 2)


def _first_near_frame(env: MujocoEnv, expert, key, setting: str, near) -> bool:
    """Reset from ``key`` and step the expert until the target is within ``near`` (m) of the
    base; False if the episode ended first."""
    env.reset(key, setting)
    expert.reset(None)
    where = target_slice(env)
    while not env.done:
        if near[0] <= np.linalg.norm(env.privileged_state()[where]) < near[1]:
            return True
        env.step(expert.act())
    return False


def shift_gains(
    env: MujocoEnv,
    estimate: Estimator,
    *,
    frames: int,
    shift: float,
    near: tuple[float, float] = (0.5, 0.8),
    seed: int = 7777,
    progress: bool = True,
) -> dict:
    """The gain of ``estimate`` along each axis over ``frames`` expert frames (module
    docstring): {"frames", "skipped", "error_cm": [frames], "gain": {axis: [frames]}}."""
    expert = make_expert(env)
    mover = FreeBodyShift(env.model, TARGETS[env.task.name][0])
    where = target_slice(env)
    base_yaw = env.index.base_qpos[2]
    root = jax.random.key(seed)
    errors, gains, skipped = [], {a: [] for a in AXES}, 0
    settings = list(env.task.settings)
    for i in tqdm(range(frames), desc="shift_gain", disable=not progress):
        key = jax.random.fold_in(root, i)
        if not _first_near_frame(env, expert, key, settings[i % len(settings)], near):
            skipped += 1
            continue
        truth = env.privileged_state()[where]
        guess = np.asarray(estimate(env), np.float64)
        errors.append(float(np.linalg.norm(guess - truth)) * 100)
        yaw = float(env.data.qpos[base_yaw])
        for axis, unit in AXES.items():
            per_sign = []
            for sign in (1.0, -1.0):
                move = sign * shift * unit  # base frame
                with mover.moved(env.data, base_to_world(yaw, move)):
                    moved = env.privileged_state()[where] - truth
                    change = np.asarray(estimate(env), np.float64) - guess
                if not np.allclose(moved, move, atol=1e-4):
                    raise RuntimeError(f"the target moved by {moved}, not {move}")
                per_sign.append(float(change @ move / (move @ move)))
            gains[axis].append(float(np.mean(per_sign)))
    return {"frames": len(errors), "skipped": skipped, "error_cm": errors, "gain": gains}


def _summary(values) -> dict:
    if not values:
        return {"median": None, "q25": None, "q75": None}
    q25, q50, q75 = np.percentile(values, [25, 50, 75])
    return {"median": float(q50), "q25": float(q25), "q75": float(q75)}


def policy_estimator(policy, env: MujocoEnv, pano_source: str) -> Estimator:
    """The policy's auxiliary head as an :data:`Estimator`, on the env's rendered cameras."""
    cfg = policy.config
    cameras = Cameras(
        env.model, env.sim.geom_class, cfg.image_size[0], cfg.pano_size[0], pano_source=pano_source
    )
    where = target_slice(env)

    def estimate(e: MujocoEnv) -> np.ndarray:
        images, pano = cameras.capture(e.data)
        raw = {"images": images, "pano": pano, "state": e.obs()["state"], "prompt": e.instruction}
        if policy.metadata.get("privileged_state"):
            raw["privileged"] = e.privileged_state()
        return policy.auxiliary_positions([raw])[0, where]

    return estimate


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="run directory of a policy with the head")
    p.add_argument("--task", default="move_pen", help=f"one of: {', '.join(TARGETS)}")
    p.add_argument("--frames", type=int, default=12, help="expert frames (settings cycle)")
    p.add_argument("--shift", type=float, default=0.1, help="metres the target is moved")
    p.add_argument(
        "--near", type=float, nargs=2, default=(0.5, 0.8), metavar=("MIN", "MAX"),
        help="the target's distance from the base at the asked frame, metres",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=7777, help="key of the expert episodes")
    p.add_argument(
        "--pano-source", choices=PANO_SOURCES, default="fisheye",
        help="the ERP stitched from the dual fisheye (collect's default) or direct",
    )  # fmt: skip
    p.add_argument("--out", default=None, help="write the report as JSON here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.task not in TARGETS:
        p.error(f"--task: shift_gain knows the target of {', '.join(TARGETS)}, not {args.task!r}")
    if args.frames < 1:
        p.error(f"--frames must be >= 1, got {args.frames}")
    if not 0 < args.shift <= MAX_SHIFT:
        p.error(f"--shift must be in (0, {MAX_SHIFT}] m (the target stays on its table), "
                f"got {args.shift}")  # fmt: skip
    if not 0 <= args.near[0] < args.near[1]:
        p.error(f"--near must be 0 <= MIN < MAX, got {args.near}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        policy = policies.load_policy(args.checkpoint)
    except (policies.PolicyError, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if not policy.config.pano_aux_dim:
        print(f"error: {args.checkpoint}: the model has no auxiliary position head "
              "(model.pano_aux_dim is 0): nothing to ask", file=sys.stderr)  # fmt: skip
        return 1
    env = MujocoEnv(args.task)
    estimate = policy_estimator(policy, env, args.pano_source)
    out = shift_gains(env, estimate, frames=args.frames, shift=args.shift,
                      near=tuple(args.near), seed=args.seed,
                      progress=not args.no_progress)  # fmt: skip
    report = {
        "checkpoint": args.checkpoint,
        "task": args.task,
        "target": TARGETS[args.task][0],
        "shift_m": args.shift,
        "near_m": list(args.near),
        "seed": args.seed,
        "date_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M"),
        **out,
        "summary": {
            "error_cm": _summary(out["error_cm"]),
            **{f"gain_{a}": _summary(v) for a, v in out["gain"].items()},
        },
    }
    s = report["summary"]
    line = f"{args.checkpoint}: {out['frames']} frames ({out['skipped']} episodes ended first)"
    if out["frames"]:
        line += f"; estimate error median {s['error_cm']['median']:.1f} cm"
        for a in AXES:
            g = s[f"gain_{a}"]
            line += f"; {a} gain {g['median']:.2f} (IQR {g['q25']:.2f}–{g['q75']:.2f})"
    print(line)
    print("gain 1: the estimate follows the target; 0: it reads something else")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(args.out), report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
