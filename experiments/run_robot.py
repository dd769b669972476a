"""Drive a robot at 25 Hz from a policy server's action chunks.

    python -m experiments.run_robot --server ws://HOST:PORT --sim TASK [--steps-per-chunk 8]
                                    [--max-steps N] [--setting S] [--seed K]
    python -m experiments.run_robot --server ws://HOST:PORT --dry-run [--max-steps N]

Every ``--steps-per-chunk`` control steps the robot's observation (three local views, the
panorama, the state, the prompt) goes to the server; the first ``--steps-per-chunk`` actions of
the returned chunk are executed, one per 25 Hz tick, as openpi's ActionChunkBroker does. Ticks
are paced to the wall clock unless ``--no-realtime``; a tick whose work overran the 40 ms period
(usually one that waited for a chunk) is counted as late.

``--sim TASK`` runs the plain-MuJoCo simulator of the task (``sim.env.MujocoEnv``; cameras from
``sim.render`` at the model's image sizes) and reports the episode's stages. ``--dry-run`` runs
the hardware adapter (``panovla_jax.serving.robot_adapter``) with logging base and arm drivers:
every command a real run would send is printed where the real drivers plug in.

The client is openpi's ``WebsocketClientPolicy`` when ``openpi_client`` is importable (it pins
numpy < 2, so usually it is not in this venv), else ``panovla_jax.serving.client.PolicyClient``
(the same wire format); ``--client`` picks one explicitly.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

import numpy as np
from tqdm import tqdm

from panovla_jax import embodiment
from panovla_jax.serving.client import ActionChunker, PolicyClient, ServerError
from panovla_jax.serving.robot_adapter import dry_run_adapter


class SimAdapter:
    """The robot adapter of one simulated episode (``sim.env.MujocoEnv`` + ray-cast cameras)."""

    def __init__(
        self,
        task: str,
        *,
        setting: str | None,
        seed: int,
        max_steps: int | None,
        image_size: int,
        pano_height: int,
    ):
        from sim.cameras import Cameras
        from sim.env import MujocoEnv

        self.env = MujocoEnv(task, setting=setting, max_steps=max_steps)
        self._setting, self._seed = setting, seed
        self.cameras = Cameras(self.env.model, self.env.sim.geom_class, image_size, pano_height)

    def reset(self) -> str:
        """Start the episode; returns its instruction."""
        self.env.reset(self._seed, self._setting)
        return self.env.instruction

    def read_observation(self) -> dict:
        images, pano = self.cameras.capture(self.env.data)
        return {"images": images, "pano": pano, "state": self.env.obs()["state"]}

    def apply(self, action: np.ndarray) -> None:
        self.env.step(action)  # clips into the robot's limits itself

    @property
    def done(self) -> bool:
        return self.env.done

    @property
    def max_steps(self) -> int:
        return self.env.sim.max_steps

    def stages(self) -> list[dict]:
        out = []
        for name, done, frame in zip(self.env.task.stages, self.env.stages, self.env.stage_frames):
            step = int(frame) if done else None
            seconds = None if step is None else step * embodiment.CONTROL_DT
            out.append({"stage": name, "done": bool(done), "step": step, "time_s": seconds})
        return out


def make_client(uri: str, which: str):
    """(client, its name): openpi's WebsocketClientPolicy or ours, per ``which``."""
    if which in ("auto", "openpi"):
        try:
            from openpi_client.websocket_client_policy import WebsocketClientPolicy
        except ImportError:
            if which == "openpi":
                raise
        else:
            return WebsocketClientPolicy(host=uri), "openpi_client.WebsocketClientPolicy"
    return PolicyClient(uri), "panovla_jax.serving.client.PolicyClient"


def run_episode(adapter, client, *, prompt: str, steps_per_chunk: int, max_steps: int,
                realtime: bool, progress: bool) -> dict:  # fmt: skip
    """The 25 Hz loop; returns counts and timings (stages are the adapter's business)."""
    chunker = ActionChunker(client, steps_per_chunk)
    latencies, late, steps = [], 0, 0
    bar = tqdm(total=max_steps, desc="run_robot", unit="step", disable=not progress)
    try:
        for _ in range(max_steps):
            tick = time.perf_counter()
            if chunker.needs_observation:
                obs = adapter.read_observation()
                obs["prompt"] = prompt
                t0 = time.perf_counter()
                action = chunker.next_action(obs)
                latencies.append((time.perf_counter() - t0) * 1000.0)
            else:
                action = chunker.next_action(None)
            adapter.apply(np.asarray(action, np.float32))
            steps += 1
            bar.update(1)
            if getattr(adapter, "done", False):
                break
            spare = embodiment.CONTROL_DT - (time.perf_counter() - tick)
            if spare < 0:
                late += 1
            elif realtime:
                time.sleep(spare)
    finally:
        bar.close()
    return {
        "steps": steps,
        "robot_time_s": steps * embodiment.CONTROL_DT,
        "chunks": len(latencies),
        "request_ms_p50": float(np.percentile(latencies, 50)) if latencies else None,
        "request_ms_max": float(np.max(latencies)) if latencies else None,
        "late_ticks": late,
    }


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--server", required=True, help="ws://HOST:PORT of experiments.serve")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--sim", metavar="TASK", help="simulated task (sim.tasks.TASKS)")
    mode.add_argument("--dry-run", action="store_true", help="hardware adapter, logging drivers")
    p.add_argument("--steps-per-chunk", type=int, default=8, help="actions executed per chunk")
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="episode limit in 25 Hz steps (default: the task's; dry run: 250)",
    )
    p.add_argument("--setting", default=None, help="spatial setting of the task")
    p.add_argument("--seed", type=int, default=0, help="episode reset seed")
    p.add_argument("--prompt", default=None, help="instruction (default: the task's)")
    p.add_argument(
        "--image-size",
        type=int,
        default=None,
        help="side of the rendered local views (default: the model's)",
    )
    p.add_argument(
        "--pano-height", type=int, default=None, help="rendered ERP height (default: the model's)"
    )
    p.add_argument("--client", choices=("auto", "openpi", "builtin"), default="auto")
    p.add_argument("--no-realtime", action="store_true", help="do not pace ticks to 25 Hz")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json-out", default=None, help="write the report as JSON here")
    args = p.parse_args(argv)  # fmt: skip
    if args.steps_per_chunk < 1:
        p.error("--steps-per-chunk must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        p.error("--max-steps must be >= 1")
    if args.dry_run and args.setting:
        p.error("--setting applies to --sim only")
    if args.dry_run and not args.prompt:
        p.error("--dry-run needs --prompt (the instruction the policy is given)")
    if args.sim is not None:
        from sim.tasks import TASKS

        if args.sim not in TASKS:
            p.error(f"unknown task {args.sim!r}; known: {', '.join(TASKS)}")
    return args


def _print_report(report: dict) -> None:
    ep = report["episode"]
    where = f"{ep['task']} (setting {ep['setting']!r})" if ep.get("task") else "dry run"
    print(f"episode: {where}: {ep['prompt']!r}; client {report['client']}")
    r = report["loop"]
    lat = (
        ""
        if r["chunks"] == 0
        else (f", request p50 {r['request_ms_p50']:.1f} ms, max {r['request_ms_max']:.1f} ms")
    )
    print(f"  {r['steps']} steps ({r['robot_time_s']:.2f} s at {embodiment.CONTROL_HZ} Hz), "
          f"{r['chunks']} chunks of {report['steps_per_chunk']} steps{lat}, "
          f"{r['late_ticks']} late ticks")  # fmt: skip
    if "stages" in report:
        for i, s in enumerate(report["stages"], 1):
            status = (
                f"done at step {s['step']} ({s['time_s']:.2f} s)" if s["done"] else "not reached"
            )
            print(f"  stage {i}/{len(report['stages'])} {s['stage']}: {status}")
        print(f"  success: {'yes' if report['success'] else 'no'}")
    else:
        print(f"  commands sent: {report['commands']}")


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    try:
        client, client_name = make_client(args.server, args.client)
    except ImportError as e:
        print(f"error: --client openpi: openpi_client is not importable here ({e}); it pins "
              "numpy < 2, see `make openpi-client-venv`; or use --client builtin",
              file=sys.stderr)  # fmt: skip
        return 2
    except (ConnectionError, OSError) as e:
        print(f"error: cannot reach the policy server at {args.server}: {e}", file=sys.stderr)
        return 1
    meta = client.get_server_metadata()
    horizon = int(meta["action_horizon"])
    if args.steps_per_chunk > horizon:
        print(f"error: --steps-per-chunk {args.steps_per_chunk} exceeds the server's chunk "
              f"length {horizon}", file=sys.stderr)  # fmt: skip
        return 2
    image_size = args.image_size or max(meta["image_size"])
    pano_height = args.pano_height or int(meta["pano_size"][0])

    report: dict = {"client": client_name, "server": args.server,
                    "steps_per_chunk": args.steps_per_chunk}  # fmt: skip
    if args.sim:
        adapter = SimAdapter(
            args.sim,
            setting=args.setting,
            seed=args.seed,
            max_steps=args.max_steps,
            image_size=image_size,
            pano_height=pano_height,
        )
        instruction = adapter.reset()
        max_steps = adapter.max_steps
        report["episode"] = {"task": args.sim, "setting": adapter.env.setting,
                             "seed": args.seed}  # fmt: skip
    else:
        dry_log = logging.getLogger("run_robot.dry_run")
        dry_log.setLevel(logging.INFO)
        adapter = dry_run_adapter((image_size, image_size), pano_height, dry_log)
        instruction = args.prompt
        max_steps = args.max_steps or 250
        report["episode"] = {}
    prompt = args.prompt or instruction
    report["episode"]["prompt"] = prompt
    try:
        report["loop"] = run_episode(
            adapter, client, prompt=prompt, steps_per_chunk=args.steps_per_chunk,
            max_steps=max_steps, realtime=not args.no_realtime, progress=not args.no_progress,
        )  # fmt: skip
    except RuntimeError as e:  # ours: ServerError; openpi's client: a plain RuntimeError
        if not isinstance(e, ServerError) and "inference server" not in str(e):
            raise
        print(f"error: the policy server refused a request: {e}", file=sys.stderr)
        return 1
    finally:
        if hasattr(client, "close"):
            client.close()
    if args.sim:
        report["stages"] = adapter.stages()
        report["success"] = bool(adapter.env.success)
    else:
        report["commands"] = {
            "base": len(adapter.base.commands),
            "arm_targets": len(adapter.arms.joint_targets),
            "gripper": len(adapter.arms.gripper_commands),
        }
    _print_report(report)
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(report, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
