"""Drive a robot at 25 Hz from a policy server's action chunks.

    python -m experiments.run_robot --server ws://HOST:PORT --sim TASK [--steps-per-chunk 8]
                                    [--max-steps N] [--setting S] [--seed K]
    python -m experiments.run_robot --server ws://HOST:PORT --dry-run --prompt TEXT
    python -m experiments.run_robot --server ws://HOST:PORT --robot CONFIG --prompt TEXT
    python -m experiments.run_robot --robot CONFIG --check

Every ``--steps-per-chunk`` control steps the robot's observation (three local views, the
panorama, the state, the prompt) goes to the server; the first ``--steps-per-chunk`` actions of
the returned chunk are executed, one per 25 Hz tick, as openpi's ActionChunkBroker does. Ticks
are paced to the wall clock unless ``--no-realtime``; a tick whose work overran the 40 ms period
(usually one that waited for a chunk) is counted as late. The loop is
``panovla_jax.serving.runtime.run_episode``: every request has a deadline
(``--request-timeout``; default the chunk's unused actions plus 3 control periods); on a lost,
hung or erroring server the robot is stopped (zero base velocity) and its arms held at once,
the reason is logged in one line, the server is retried with backoff, and the robot moves again
only on a fresh chunk. A fault lasting ``--give-up`` seconds ends the episode.

``--sim TASK`` runs the plain-MuJoCo simulator of the task (``sim.env.MujocoEnv``; cameras from
``sim.render`` at the model's image sizes) and reports the episode's stages. ``--dry-run`` runs
the hardware adapter (``panovla_jax.serving.robot_adapter``) with logging base and arm drivers:
every command a real run would send is printed where the real drivers plug in. ``--robot
CONFIG`` runs the real rig of a robot config file (``panovla_jax.robot.rig``: PIPER arms and
RANGER base over CAN, the cameras); a device fault (``RobotFault``: a bus lost, stale feedback,
E-stop) safe-stops the robot and ends the run. ``--check`` reads every device of CONFIG once,
prints what it found and moves nothing.

Exit codes: 0 the episode ran to its end; 3 it ended normally but server faults happened on the
way (the robot was held meanwhile); 4 it ended on a server fault (no fresh chunk within
``--give-up``); 5 it ended on a robot fault; 1 the server or the robot could not be reached at
the start (or ``--check`` found a device failing); 2 a usage error.

The client is openpi's ``WebsocketClientPolicy`` when ``openpi_client`` is importable (it pins
numpy < 2, so usually it is not in this venv), else ``panovla_jax.serving.client.PolicyClient``
(the same wire format); ``--client`` picks one explicitly. openpi's client has no deadline of its
own: its requests are bounded on a helper thread, and a reconnect waits as long as it waits.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys

import numpy as np
from tqdm import tqdm

from panovla_jax import embodiment
from panovla_jax.robot.faults import RobotFault
from panovla_jax.serving import runtime
from panovla_jax.serving.client import PolicyClient
from panovla_jax.serving.robot_adapter import dry_run_adapter, hold_action

EXIT_ROBOT_FAULT = 5  # beside runtime.EXIT_CODES (0, 3, 4): a device fault ended the run
# A reconnect after a fault is one short attempt: the runtime's backoff does the retrying, and
# the robot is held meanwhile.
RECONNECT_TIMEOUT_S = 0.5  # PolicyClient connect_timeout of a reconnect
RECONNECT_OPEN_TIMEOUT_S = 1.0  # its handshake bound (a stopped server accepts, never answers)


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

    def stop(self) -> None:
        """Nothing to do: the simulated base moves only inside ``apply``/``hold`` (no command
        stands between steps)."""

    def hold(self) -> None:
        """One control period at zero base velocity with the arms and grippers where they are:
        the simulated world goes on while the robot waits."""
        self.env.step(hold_action(self.env.obs()["state"]))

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


def make_client(uri: str, which: str, *, connect_timeout: float = 30.0,
                open_timeout: float = 10.0):  # fmt: skip
    """(client, its name): openpi's WebsocketClientPolicy or ours, per ``which``.

    ``connect_timeout``/``open_timeout`` bound our client's connection (openpi's waits for its
    server as long as it takes)."""
    if which in ("auto", "openpi"):
        try:
            from openpi_client.websocket_client_policy import WebsocketClientPolicy
        except ImportError:
            if which == "openpi":
                raise
        else:
            return WebsocketClientPolicy(host=uri), "openpi_client.WebsocketClientPolicy"
    client = PolicyClient(uri, connect_timeout=connect_timeout, open_timeout=open_timeout)
    return client, "panovla_jax.serving.client.PolicyClient"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--server", default=None, help="ws://HOST:PORT of experiments.serve")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--sim", metavar="TASK", help="simulated task (sim.tasks.TASKS)")
    mode.add_argument("--dry-run", action="store_true", help="hardware adapter, logging drivers")
    mode.add_argument("--robot", metavar="CONFIG", help="the real rig of a robot config file")
    p.add_argument(
        "--check", action="store_true", help="with --robot: read every device once and exit"
    )
    p.add_argument("--steps-per-chunk", type=int, default=8, help="actions executed per chunk")
    p.add_argument(
        "--ensemble", type=float, default=None, metavar="DECAY",
        help="execute the temporal ensemble of the overlapping chunks (ACT; as evaluate's)",
    )  # fmt: skip
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="episode limit in 25 Hz steps (default: the task's; dry run and robot: 250)",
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
    p.add_argument(
        "--request-timeout",
        type=float,
        default=None,
        metavar="S",
        help="deadline of a request while a command stands (default: the chunk's unused "
        "actions plus 3 control periods)",
    )
    p.add_argument(
        "--give-up",
        type=float,
        default=30.0,
        metavar="S",
        help="end the episode as a fault after this long without a fresh chunk (default 30)",
    )
    p.add_argument("--client", choices=("auto", "openpi", "builtin"), default="auto")
    p.add_argument(
        "--connect-timeout", type=float, default=30.0, metavar="S",
        help="how long the builtin client waits for the server at start-up (default 30: a "
        "server may still be loading its checkpoint)",
    )  # fmt: skip
    p.add_argument("--no-realtime", action="store_true", help="do not pace ticks to 25 Hz")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json-out", default=None, help="write the report as JSON here")
    args = p.parse_args(argv)  # fmt: skip
    if args.check and not args.robot:
        p.error("--check applies to --robot only")
    if args.server is None and not args.check:
        p.error("--server is required (except for --robot CONFIG --check)")
    if args.steps_per_chunk < 1:
        p.error("--steps-per-chunk must be >= 1")
    if args.ensemble is not None and not math.isfinite(args.ensemble):
        p.error(f"--ensemble must be finite, got {args.ensemble}")
    if args.max_steps is not None and args.max_steps < 1:
        p.error("--max-steps must be >= 1")
    if args.request_timeout is not None and not args.request_timeout > 0:
        p.error(f"--request-timeout must be > 0 s, got {args.request_timeout}")
    if not args.give_up > 0:
        p.error(f"--give-up must be > 0 s, got {args.give_up}")
    if args.setting and not args.sim:
        p.error("--setting applies to --sim only")
    if not args.sim and not args.check and not args.prompt:
        which = "--dry-run" if args.dry_run else "--robot"
        p.error(f"{which} needs --prompt (the instruction the policy is given)")
    if args.sim is not None:
        from sim.tasks import TASKS

        if args.sim not in TASKS:
            p.error(f"unknown task {args.sim!r}; known: {', '.join(TASKS)}")
    return args


def _print_report(report: dict) -> None:
    ep = report["episode"]
    if ep.get("task"):
        where = f"{ep['task']} (setting {ep['setting']!r})"
    else:
        where = "robot" if ep.get("robot") else "dry run"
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
    if r["faults"]:
        print(f"  {len(r['faults'])} failed request(s); held {r['held_s']:.2f} s")
    if "stages" in report:
        for i, s in enumerate(report["stages"], 1):
            status = (
                f"done at step {s['step']} ({s['time_s']:.2f} s)" if s["done"] else "not reached"
            )
            print(f"  stage {i}/{len(report['stages'])} {s['stage']}: {status}")
        print(f"  success: {'yes' if report['success'] else 'no'}")
    elif "commands" in report:
        print(f"  commands sent: {report['commands']}")


def _check(config_path: str) -> int:
    from panovla_jax.robot.rig import check_devices, load_robot_config

    try:
        ok, text = check_devices(load_robot_config(config_path))
    except RobotFault as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(text)
    print("all devices answered" if ok else "some devices failed (FAIL lines above)")
    return 0 if ok else 1


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    if args.check:
        return _check(args.robot)
    try:
        client, client_name = make_client(
            args.server, args.client, connect_timeout=args.connect_timeout
        )
    except ImportError as e:
        print(f"error: --client openpi: openpi_client is not importable here ({e}); it pins "
              "numpy < 2, see `make openpi-client-venv`; or use --client builtin",
              file=sys.stderr)  # fmt: skip
        return 2
    except (ConnectionError, OSError) as e:
        print(f"error: cannot reach the policy server at {args.server}: {e}", file=sys.stderr)
        return 1
    try:
        return _run(args, client, client_name)
    finally:
        # run_episode closes every client it ends with, this one too when it got that far;
        # closing twice is harmless, and a dead connection may fail to close.
        try:
            if hasattr(client, "close"):
                client.close()
        except Exception:  # noqa: BLE001 - dropped either way
            pass


def _run(args, client, client_name: str) -> int:
    meta = client.get_server_metadata()
    horizon = int(meta["action_horizon"])
    if args.steps_per_chunk > horizon:
        print(f"error: --steps-per-chunk {args.steps_per_chunk} exceeds the server's chunk "
              f"length {horizon}", file=sys.stderr)  # fmt: skip
        return 2
    # The rendered (sim, dry-run) views take the model's sizes; a real rig's are its config's.
    image_size = None if args.robot else args.image_size or max(meta["image_size"])
    pano_height = None if args.robot else args.pano_height or int(meta["pano_size"][0])

    report: dict = {"client": client_name, "server": args.server,
                    "steps_per_chunk": args.steps_per_chunk, "ensemble": args.ensemble}  # fmt: skip
    robot = None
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
    elif args.robot:
        from panovla_jax.robot.rig import load_robot

        try:
            robot = load_robot(args.robot)
        except (RobotFault, OSError) as e:  # a config, bus or camera that is not there
            print(f"error: {e}", file=sys.stderr)
            return 1
        adapter = robot
        instruction = args.prompt
        max_steps = args.max_steps or 250
        report["episode"] = {"robot": args.robot}
    else:
        dry_log = logging.getLogger("run_robot.dry_run")
        dry_log.setLevel(logging.INFO)
        adapter = dry_run_adapter((image_size, image_size), pano_height, dry_log)
        instruction = args.prompt
        max_steps = args.max_steps or 250
        report["episode"] = {}
    prompt = args.prompt or instruction
    report["episode"]["prompt"] = prompt
    config = runtime.RuntimeConfig(
        steps_per_chunk=args.steps_per_chunk,
        max_steps=max_steps,
        realtime=not args.no_realtime,
        request_timeout_s=args.request_timeout,
        give_up_s=args.give_up,
        ensemble=args.ensemble,
    )

    def connect():
        return make_client(
            args.server,
            args.client,
            connect_timeout=RECONNECT_TIMEOUT_S,
            open_timeout=RECONNECT_OPEN_TIMEOUT_S,
        )[0]

    bar = tqdm(total=max_steps, desc="run_robot", unit="step", disable=args.no_progress)

    def on_step(steps: int) -> None:
        bar.update(steps - bar.n)

    try:
        if robot is not None:
            robot.begin_episode()
        out = runtime.run_episode(
            adapter, connect, prompt=prompt, config=config, client=client,
            action_horizon=horizon, on_step=on_step,
        )  # fmt: skip
    except RobotFault as e:
        if robot is None:
            raise
        robot.safe_stop()
        print(f"robot fault: {e}", file=sys.stderr)
        return EXIT_ROBOT_FAULT
    finally:
        bar.close()
        if robot is not None:
            robot.close()
    report["loop"] = out.summary()
    if args.sim:
        report["stages"] = adapter.stages()
        report["success"] = bool(adapter.env.success)
    elif robot is None:
        report["commands"] = {
            "base": len(adapter.base.commands),
            "arm_targets": len(adapter.arms.joint_targets),
            "gripper": len(adapter.arms.gripper_commands),
        }
    _print_report(report)
    print(f"{out.status}: {out.reason}")
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(report, f, indent=1)
    return out.exit_code


if __name__ == "__main__":
    sys.exit(main())
