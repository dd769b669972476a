"""Collect scripted-expert demonstrations of a task into a dataset.

    python -m experiments.collect --task move_pen --episodes 100 --out runs/data/move_pen

Each attempt resets the plain-MuJoCo env from its own key (``fold_in(key(seed), attempt)``), runs
the task's scripted expert until success or ``--max-steps``, then renders every frame's three
local views and ERP panorama with ``sim.render`` (per frame from the recorded body, geom and
camera poses: on the CPU this beats both ``mjx.put_data`` per frame and vmapping frames in
batches) and writes the episode — absolute actions, stage annotations, the spatial setting and
the panorama's ground-truth depth and segmentation as extras ``pano_depth`` / ``pano_seg`` —
with ``data_pipeline.writer.DatasetWriter``. Failed attempts are dropped unless
``--failures-out`` names a second dataset for them (their unfinished stages have frame -1).
Without ``--setting`` the attempts cycle through the task's spatial settings.

Every finished episode is committed to its dataset at once (shard and manifest, atomically), so
a killed run keeps all the episodes it finished, in both datasets; rerunning into the same
directory is refused with a message unless ``--append``, which adds to what is there (the
unfinished episode's shard files, if any, are ignored).

``--shift-target M`` records frames that break the tie between the robot's pose and the
target's position on an expert's path (which a views estimator otherwise learns in place of
the target: experiments/RESULTS.md): each frame before the grasp shows the target moved by
U(±M) in world x and y, and its privileged state says where it was shown. Only what the cameras
and the privileged state read is moved (``sim.body_shift``), never the physics, so the episode
(states, actions, stage annotations, every other body) is the unshifted one bit for bit: these
frames are for the estimator, not for imitation, and a replay from the reset key reproduces
the motion but not the shown positions.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import sys
import time

import jax
import numpy as np
from tqdm import tqdm

from data_pipeline.manifest import DatasetError
from data_pipeline.records import JPEG_CHROMAS
from data_pipeline.replay import EXECUTED_ACTION_EXTRA, RESET_KEY_EXTRA
from data_pipeline.schema import Episode
from data_pipeline.transforms import PRIVILEGED_EXTRA
from data_pipeline.writer import DatasetWriter
from panovla_jax import embodiment
from sim.body_shift import MAX_SHIFT, TARGETS, FreeBodyShift
from sim.cameras import Cameras, frame_poses
from sim.env import FISHEYE_CAMERA, MujocoEnv
from sim.experts import (
    DETOUR_LABELS,
    GRASP_DWELL,
    MAX_DETOUR,
    MAX_GRASP_DWELL,
    MAX_INSET,
    MAX_STANDOFF,
    ActionNoise,
    ArmIK,
    make_expert,
    run_episode,
)
from sim.render import PANO_SOURCES
from sim.tasks import TASKS, get_task


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help=f"one of: {', '.join(TASKS)}")
    p.add_argument("--episodes", type=int, required=True, help="number of expert attempts")
    p.add_argument("--out", required=True, help="dataset root for the successful episodes")
    p.add_argument("--setting", default=None, help="spatial setting (default: cycle all)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the reset keys")
    p.add_argument("--image-size", type=int, default=224, help="side of the local views (px)")
    p.add_argument("--pano-height", type=int, default=128, help="ERP height H ([H, 2H])")
    p.add_argument(
        "--pano-source", choices=PANO_SOURCES, default="fisheye",
        help="fisheye: the ERP stitched from the dual-fisheye pair, as on the robot; direct: "
        "ray-cast ERP",
    )  # fmt: skip
    p.add_argument(
        "--keep-fisheye", action="store_true",
        help="also store the raw dual-fisheye pair per frame (extra pano_fisheye; fisheye source)",
    )  # fmt: skip
    p.add_argument("--max-steps", type=int, default=None, help="episode limit (25 Hz steps)")
    p.add_argument(
        "--action-noise", default=None, metavar="ARM,LINEAR,ANGULAR",
        help="DART: execute the expert's commands plus Gaussian noise of these stds (rad, m/s, "
        "rad/s; e.g. 0.02,0.02,0.1), record the expert's own; the executed commands go to the "
        f"extra {EXECUTED_ACTION_EXTRA!r}. Keyed form: arm=,linear=,angular= as before, "
        "relative= (linear noise per unit of speed) and tau= (s, correlation time), e.g. "
        "relative=0.3,tau=0.5",
    )  # fmt: skip
    p.add_argument(
        "--standoff", type=float, default=0.0, metavar="M",
        help="move each pick/place drive goal by up to M metres forward and sideways (uniform; "
        "max 0.08), so that the arm reaches from varied base poses",
    )  # fmt: skip
    p.add_argument(
        "--inset", type=float, default=0.0, metavar="M",
        help=f"stop with the target M metres inside the working arm's mount line, toward the "
        f"robot's centreline (max {MAX_INSET:g}: between the arms), where the front camera sees it "
        "past the arm rather than through it",
    )  # fmt: skip
    p.add_argument(
        "--grasp-dwell", type=int, default=GRASP_DWELL, metavar="N",
        help=f"control steps a top-down pick holds at the grasp pose before the gripper closes "
        f"(default {GRASP_DWELL}; max {MAX_GRASP_DWELL})",
    )  # fmt: skip
    p.add_argument(
        "--detour", type=float, default=0.0, metavar="M",
        help=f"each drive first settles on a decoy goal up to M metres off its goal (uniform in "
        f"x and y; max {MAX_DETOUR}) while the recorded base commands already aim at the goal: "
        "demonstrations of the correction from a base that stopped off",
    )  # fmt: skip
    p.add_argument(
        "--detour-labels", choices=DETOUR_LABELS, default="goal",
        help="goal: record the commands toward the real goal during the detour (DART's split; "
        "executed ones in the extra); executed: record the detour as driven",
    )  # fmt: skip
    p.add_argument(
        "--shift-target", type=float, default=0.0, metavar="M",
        help="render each frame before the grasp with the target moved by up to M metres in x "
        "and y (uniform; the robot's motion and the actions untouched) and record that position in "
        f"{PRIVILEGED_EXTRA!r}: frames in which the robot's pose does not say where the target "
        f"is, for a position estimator (tasks: {', '.join(TARGETS)}; max {MAX_SHIFT})",
    )  # fmt: skip
    p.add_argument("--failures-out", default=None, help="dataset root for failed attempts")
    p.add_argument("--shard-size", type=int, default=1000, help="frames per shard")
    p.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality 1..100")
    p.add_argument(
        "--jpeg-chroma", choices=JPEG_CHROMAS, default=None,
        help="JPEG chroma sampling: 444 (a new dataset's default) keeps colour at full "
        "resolution; 420 halves it, which erases the colour of a target a few pixels wide. "
        "With --append: the dataset's own",
    )  # fmt: skip
    p.add_argument("--append", action="store_true", help="add to existing datasets")
    p.add_argument(
        "--workers", type=int, default=1,
        help="processes that run and render attempts (the dataset is the same as with 1: "
        "episodes are written in attempt order)",
    )  # fmt: skip
    args = p.parse_args(argv)
    if args.task not in TASKS:
        p.error(f"unknown task {args.task!r}; known tasks: {', '.join(TASKS)}")
    task = get_task(args.task)
    if args.setting is not None and args.setting not in task.settings:
        p.error(f"task {args.task!r} has no setting {args.setting!r}; known: {task.settings}")
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.workers < 1:
        p.error(f"--workers must be >= 1, got {args.workers}")
    if args.image_size < 8 or args.pano_height < 8:
        p.error("--image-size and --pano-height must be at least 8 pixels")
    if args.keep_fisheye and args.pano_source != "fisheye":
        p.error("--keep-fisheye stores the dual-fisheye pair of --pano-source fisheye")
    if args.max_steps is not None and args.max_steps < 1:
        p.error(f"--max-steps must be >= 1, got {args.max_steps}")
    if not 0.0 <= args.standoff <= MAX_STANDOFF:
        p.error(f"--standoff must be in [0, {MAX_STANDOFF}] m, got {args.standoff}")
    if not 0.0 <= args.inset <= MAX_INSET:
        p.error(f"--inset must be in [0, {MAX_INSET:g}] m, got {args.inset}")
    if not 0 <= args.grasp_dwell <= MAX_GRASP_DWELL:
        p.error(f"--grasp-dwell must be in [0, {MAX_GRASP_DWELL}] steps, got {args.grasp_dwell}")
    if not 0.0 <= args.detour <= MAX_DETOUR:
        p.error(f"--detour must be in [0, {MAX_DETOUR}] m, got {args.detour}")
    if not 0.0 <= args.shift_target <= MAX_SHIFT:
        p.error(f"--shift-target must be in [0, {MAX_SHIFT}] m, got {args.shift_target}")
    if args.shift_target > 0 and args.task not in TARGETS:
        p.error(f"--shift-target applies to {', '.join(TARGETS)}, not {args.task!r}")
    return args


class Collector:
    """Runs expert attempts of one task and turns them into schema episodes."""

    def __init__(
        self, task_name: str, *, image_size: int, pano_height: int, max_steps=None,
        pano_source: str = "direct", keep_fisheye: bool = False,
        noise: ActionNoise | None = None, standoff: float = 0.0, detour: float = 0.0,
        detour_labels: str = "goal", shift_target: float = 0.0, grasp_dwell: int = GRASP_DWELL,
        inset: float = 0.0,
    ):  # fmt: skip
        self.task = get_task(task_name)
        self.noise = noise
        self.shift_target = shift_target
        self.env = MujocoEnv(task_name, max_steps=max_steps)
        self.expert = make_expert(
            self.env, ArmIK(), standoff, detour, detour_labels, grasp_dwell, inset
        )
        self.cameras = Cameras(
            self.env.model, self.env.sim.geom_class, image_size, pano_height,
            pano_source=pano_source, keep_fisheye=keep_fisheye,
        )  # fmt: skip
        if shift_target > 0:
            body, stage = TARGETS[task_name]
            self._shift = FreeBodyShift(self.env.model, body)
            self._shift_until = list(self.task.stages).index(stage)

    def _frame(self, env: MujocoEnv, rng: np.random.Generator | None):
        """A frame's render poses and privileged state; with shift_target, both as if the
        target lay elsewhere (before its grasp); the physics is not touched."""
        if rng is None or env.stages[self._shift_until]:
            return frame_poses(env.data), env.privileged_state()
        with self._shift.moved(env.data, rng.uniform(-self.shift_target, self.shift_target, 2)):
            return frame_poses(env.data), env.privileged_state()

    def attempt(self, key, setting: str) -> dict:
        """One expert rollout (``run_episode``'s record, with the poses of every frame); the
        action noise and the expert's standoff offsets, if any, are drawn from generators seeded
        by the reset key (three streams: a standoff or target shift leaves the noise of a key as
        it was)."""
        seed = [int(v) for v in np.asarray(jax.random.key_data(key), np.uint32).ravel()]
        shift_rng = np.random.default_rng([*seed, 2]) if self.shift_target > 0 else None
        return run_episode(
            self.env, self.expert, key, setting=setting, record=True,
            frame_hook=lambda env: self._frame(env, shift_rng),
            noise=self.noise, noise_rng=np.random.default_rng(seed),
            expert_rng=np.random.default_rng([*seed, 1]),
        )  # fmt: skip

    def episode(self, rollout: dict, setting: str, key) -> Episode:
        """Render every frame and assemble the schema episode (``key``: its env reset key)."""
        images = {cam: [] for cam in embodiment.LOCAL_CAMERAS}
        pano, depth, seg, fisheye = [], [], [], []
        poses = [f for f, _ in rollout["frames"]]
        for frame in poses:
            out = self.cameras.render(frame)
            for cam in embodiment.LOCAL_CAMERAS:
                images[cam].append(out[cam]["rgb"])
            p = out[embodiment.PANO_CAMERA]
            pano.append(p["rgb"])
            depth.append(p["depth"])
            seg.append(p["seg"].astype(np.uint8))
            if FISHEYE_CAMERA in out:
                fisheye.append(out[FISHEYE_CAMERA]["rgb"])
        t = len(poses)
        return Episode(
            images={cam: np.stack(v) for cam, v in images.items()},
            pano=np.stack(pano),
            state=rollout["states"],
            action=rollout["actions"],
            timestamp=np.arange(t, dtype=np.float64) * embodiment.CONTROL_DT,
            instruction=self.task.instruction(setting),
            task=self.task.name,
            spatial_setting=setting,
            stages=self.task.stages,
            stage_frames=tuple(int(f) for f in rollout["stage_frames"]),
            extras={
                "pano_depth": np.stack(depth).astype(np.float32),
                "pano_seg": np.stack(seg),
                PRIVILEGED_EXTRA: np.stack([p for _, p in rollout["frames"]]),
                RESET_KEY_EXTRA: np.tile(np.asarray(jax.random.key_data(key), np.uint32), (t, 1)),
                # The raw dual-fisheye pair [t, 2, S, S, 3] the ERP was stitched from.
                **({FISHEYE_CAMERA: np.stack(fisheye)} if fisheye else {}),
                **({EXECUTED_ACTION_EXTRA: rollout["executed"]} if "executed" in rollout else {}),
            },
        )


def _collector_options(args: argparse.Namespace, noise: ActionNoise | None) -> dict:
    return dict(
        task_name=args.task,
        image_size=args.image_size,
        pano_height=args.pano_height,
        max_steps=args.max_steps,
        pano_source=args.pano_source,
        keep_fisheye=args.keep_fisheye,
        noise=noise,
        standoff=args.standoff,
        detour=args.detour,
        detour_labels=args.detour_labels,
        shift_target=args.shift_target,
        grasp_dwell=args.grasp_dwell,
        inset=args.inset,
    )


def _attempt(collector: Collector, seed: int, i: int, setting: str, render_failures: bool):
    """Attempt ``i``: (success, its Episode or None, rollout seconds, render seconds). A failed
    attempt is rendered only for a failures dataset."""
    t0 = time.perf_counter()
    key = jax.random.fold_in(jax.random.key(seed), i)
    rollout = collector.attempt(key, setting)
    t1 = time.perf_counter()
    ok = bool(rollout["success"])
    episode = collector.episode(rollout, setting, key) if ok or render_failures else None
    return ok, episode, t1 - t0, time.perf_counter() - t1


# One Collector per worker process, built by _start_worker.
_worker_collector: Collector | None = None


def _start_worker(options: dict) -> None:
    global _worker_collector
    # A worker only steps MuJoCo and renders on the host: on a GPU machine, JAX initialising the
    # card in every worker would claim its memory (data_pipeline.loader's workers, likewise).
    jax.config.update("jax_platforms", "cpu")
    _worker_collector = Collector(**options)


def _worker_attempt(job: tuple) -> tuple:
    return _attempt(_worker_collector, *job)


def _attempts(args, options: dict, settings: list[str]):
    """Yields (setting, attempt's result) in attempt order, from this process or a pool."""
    jobs = [
        (args.seed, i, settings[i % len(settings)], args.failures_out is not None)
        for i in range(args.episodes)
    ]
    if args.workers == 1:
        collector = Collector(**options)
        for job in jobs:
            yield job[2], _attempt(collector, *job)
        return
    # spawn: a forked child would inherit the parent's JAX and MuJoCo state.
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(args.workers, initializer=_start_worker, initargs=(options,)) as pool:
        for job, result in zip(jobs, pool.imap(_worker_attempt, jobs)):
            yield job[2], result


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        noise = ActionNoise.parse(args.action_noise) if args.action_noise else None
    except ValueError as e:
        print(f"error: --action-noise: {e}", file=sys.stderr)
        return 2
    options = _collector_options(args, noise)
    task = get_task(args.task)
    settings = [args.setting] if args.setting else list(task.settings)
    tally = {s: [0, 0] for s in settings}  # setting -> [successes, attempts]
    frames = 0
    sim_time = render_time = 0.0
    writer_opts = dict(
        shard_size=args.shard_size,
        jpeg_quality=args.jpeg_quality,
        jpeg_chroma=args.jpeg_chroma,
        append=args.append,
    )
    wall = time.perf_counter()
    with contextlib.ExitStack() as stack:
        try:
            writer = stack.enter_context(DatasetWriter(args.out, **writer_opts))
            failures = (
                stack.enter_context(DatasetWriter(args.failures_out, **writer_opts))
                if args.failures_out
                else None
            )
        except (FileExistsError, NotADirectoryError, DatasetError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        # Both writers commit each finished episode (durable); leaving the with, on Ctrl-C
        # too, closes both, so neither dataset loses what it holds. Attempts are written in
        # order whatever the workers, so a dataset does not depend on --workers.
        bar = tqdm(
            _attempts(args, options, settings), total=args.episodes,
            desc=f"collect {args.task}", unit="ep",
        )  # fmt: skip
        for i, (setting, (ok, episode, t_sim, t_render)) in enumerate(bar):
            sim_time += t_sim
            tally[setting][0] += ok
            tally[setting][1] += 1
            target = writer if ok else failures
            if target is not None:
                target.add_episode(episode)
                frames += episode.num_frames
                render_time += t_render
            done = sum(s for s, _ in tally.values())
            bar.set_postfix(success=f"{done}/{i + 1}")
    wall = time.perf_counter() - wall
    print(f"task {args.task}: {args.episodes} attempts")
    for s, (ok, n) in tally.items():
        if n:  # fewer attempts than settings leaves some untried
            print(f"  {s:>12}: {ok}/{n} succeeded ({100.0 * ok / n:.1f}%)")
    total_ok = sum(ok for ok, _ in tally.values())
    print(f"  {'all':>12}: {total_ok}/{args.episodes} ({100.0 * total_ok / args.episodes:.1f}%)")
    print(
        f"expert rollouts {sim_time:.1f} s ({args.episodes / max(sim_time, 1e-9):.2f} episodes/s); "
        f"rendered {frames} frames in {render_time:.1f} s "
        f"({frames / max(render_time, 1e-9):.2f} frames/s); {wall:.1f} s wall with "
        f"{args.workers} worker(s)"
    )
    print(f"wrote {writer.num_episodes} episodes to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
