"""Replay a tracker recording through whole-body retargeting into the simulated robot.

    python -m experiments.retarget --input TRACKS --out DIR [--generate SCRIPT] [--video]
    python -m experiments.retarget --live CONFIG --out DIR [--duration S] [--task T]
    python -m experiments.retarget --live CONFIG --check

``--generate SCRIPT`` first writes a synthetic recording to TRACKS (a preset such as
``walk_reach``, ``tour``, ``reach_far``, ``grasp``, ``all``, or "+"-joined segments, see
``panovla_jax.teleop.synthetic``; ``--noise``/``--dropout`` add faults). The recording is replayed
as fast as possible (or ``--realtime``) through the 25 Hz teleoperation loop; each command (the
17-D action) drives plain MuJoCo (``sim.env.MujocoEnv``) — the robot alone on a floor, or a task
scene with ``--task`` — with arm position targets, gripper controls and the robot-frame base
velocity rotated into world rates. The episode (state, action, local camera views and ERP panorama
ray-cast by ``sim.cameras``) is written with the data pipeline's writer to DIR/dataset
(``--no-record`` to skip). Always written: DIR/replay.png (top view of operator and robot paths,
gripper tracking error, base command and mode, joint-limit margins) and DIR/replay_summary.json;
with ``--video``, DIR/replay.mp4: operator skeleton beside the robot, top and side views, with the
scaled hand targets marked — what a person looks at to judge the retargeting.

A malformed recording (truncated or fake gzip, not UTF-8, non-finite or far-future stamps, no
frames) is one ``error: FILE:LINE: what`` line and exit status 2; a usable oddity (a stamp going
back, a long gap) is a ``warning: FILE:LINE: what`` line and the replay goes on.

``--live CONFIG`` reads the headset, controllers and body trackers from a running SteamVR
(``panovla_jax.teleop.openvr_source``; CONFIG names each device by role or serial) at 25 Hz
into the same loop, for ``--duration`` seconds or until Ctrl-C, which ends the session and
keeps what was recorded. ``--check`` prints which SteamVR device plays each part and whether it
tracks. A bad CONFIG or an unreachable SteamVR is one ``error:`` line and exit status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import sys
import time
import typing
from pathlib import Path

import numpy as np
from tqdm import tqdm

from panovla_jax import embodiment
from panovla_jax.robot import mjcf as robot_mjcf
from panovla_jax.teleop import body as body_mod
from panovla_jax.teleop import rotations as fr
from panovla_jax.teleop import stream as st
from panovla_jax.teleop import synthetic
from panovla_jax.teleop.base_modes import MODE_ORDER
from panovla_jax.teleop.controller import (
    EpisodeRecorder,
    Phase,
    TeleopConfig,
    TeleopController,
    WholeBodyCommand,
)

if typing.TYPE_CHECKING:  # the cameras (jax, the ray caster) load only when a replay records
    from sim.cameras import Cameras


class ReplaySim:
    """The simulator the replay drives: ``sim.env.MujocoEnv`` of a task scene, or of the robot
    alone on a floor (``task`` None), with the simulator's action and state semantics."""

    def __init__(self, task: str | None = None, seed: int = 0):
        from sim.env import MujocoEnv

        self.env = MujocoEnv(task)
        self.env.reset(seed)
        self.model, self.data = self.env.model, self.env.data
        self.start_pose = np.asarray(self.env.start_pose, np.float64)
        self.geom_class = self.env.sim.geom_class
        # The recorder's episode fields; a bare-robot replay names itself.
        self.instruction = self.env.instruction or "teleoperation replay"
        self.setting = self.env.setting or "front"

    def step(self, action: np.ndarray) -> None:
        """One control period of the 17-D action (absolute, ``embodiment.ACTION``)."""
        self.env.step(action)

    def state(self) -> np.ndarray:
        """[17] embodiment.STATE: arm joints, applied gripper commands, base pose from start."""
        return np.asarray(self.env.obs()["state"], np.float32)


def episode_frame(sim, points: np.ndarray) -> np.ndarray:
    """World points [..., 3] → the episode frame (robot start pose at the origin)."""
    x0, y0, th0 = sim.start_pose
    out = np.array(points, dtype=np.float64)
    out[..., :2] = (out[..., :2] - [x0, y0]) @ fr.rot_2d(th0)
    return out


@dataclasses.dataclass
class ReplayLog:
    """Per control cycle, what the replay saw (arrays stacked over cycles)."""

    time: np.ndarray  # [n] s, tracker clock
    operating: np.ndarray  # [n] bool
    mode: np.ndarray  # [n] int, index in base_modes.MODE_ORDER
    action: np.ndarray  # [n, 17]
    state: np.ndarray  # [n, 17] after the cycle's action
    target: np.ndarray  # [n, 2, 3] hand targets (episode frame; NaN when not operating)
    site: np.ndarray  # [n, 2, 3] simulated gripper sites after the action (episode frame)
    base_target: np.ndarray  # [n, 3] (NaN when not operating)
    skeleton: np.ndarray  # [n, 15, 3] operator (tracking frame; NaN when unknown)
    facing: np.ndarray  # [n] operator facing (NaN when unknown)
    reasons: list  # [n] safety reasons
    blend_end: np.ndarray  # [n] bool, past the re-anchoring blend (tracking is judged there)
    robot_links: np.ndarray  # [n, 2, 8, 3] arm chain points (episode frame)
    wall: float  # s of wall time


ARM_CHAIN = ("base_link", "link1", "link2", "link3", "link4", "link5", "link6")


def replay(
    recording: st.TrackerRecording | None,
    *,
    live=None,
    duration: float = math.inf,
    config: TeleopConfig | None = None,
    task: str | None = None,
    seed: int = 0,
    realtime: bool = False,
    recorder: EpisodeRecorder | None = None,
    cameras: Cameras | None = None,
    sim=None,
    progress: bool = False,
) -> ReplayLog:
    """Run ``recording`` through the teleoperation loop into the simulator.

    Each cycle: controller.step(frames, t, measured base pose) → sim.step(action). With
    ``recorder`` (started by the caller) every cycle from the first operating one on is
    appended with the state before the action and the cameras' frames. ``live``: a live
    tracker source instead of a recording (``ticks(rate_hz, duration)``, as ``UdpReceiver`` and
    ``OpenVRSource`` have), run for ``duration`` s or until Ctrl-C, which ends it like the end
    of a recording.
    """
    config = config or TeleopConfig()
    sim = sim or ReplaySim(task, seed)
    controller = TeleopController(sim.model, config)
    site_ids = [sim.model.site(s).id for s in embodiment.GRIPPER_SITES]
    link_ids = [[sim.model.body(f"{a}_{n}").id for n in ARM_CHAIN] for a in embodiment.ARMS]
    rows: dict[str, list] = {k: [] for k in ReplayLog.__dataclass_fields__ if k != "wall"}
    started = False
    wall0 = time.perf_counter()
    if live is None:
        source = st.RecordedSource(recording, realtime=realtime)
        total = int(np.ceil((source.end_time - source.start_time) / config.dt)) + 2
        ticks = source.ticks(1.0 / config.dt)
    else:
        total = None if math.isinf(duration) else int(duration / config.dt) + 1
        ticks = live.ticks(1.0 / config.dt, duration)
    try:
        for t, frames in tqdm(ticks, total=total, desc="replay", disable=not progress):
            state_before = sim.state()
            base = state_before[embodiment.STATE.base].astype(np.float64)
            cmd = controller.step(frames, t, base)
            operating = cmd.phase is Phase.OPERATING
            if recorder is not None and (started or operating):
                images, pano = cameras.capture(sim.data) if cameras else ({}, None)
                recorder.append(cmd, state_before, images, pano)
            started = started or operating
            sim.step(cmd.action)
            _log_row(rows, sim, cmd, controller, site_ids, link_ids)
    except KeyboardInterrupt:
        # The operator ends a live session with Ctrl-C: the cycles done so far are kept.
        n = min(len(v) for v in rows.values())  # a cycle cut off mid-log is dropped
        if live is None or n == 0:
            raise
        for v in rows.values():
            del v[n:]
    log = {k: (v if k == "reasons" else np.asarray(v)) for k, v in rows.items()}
    return ReplayLog(**log, wall=time.perf_counter() - wall0)


def _log_row(rows, sim, cmd: WholeBodyCommand, controller, site_ids, link_ids) -> None:
    operating = cmd.phase is Phase.OPERATING
    nan3 = np.full((2, 3), np.nan)
    rows["time"].append(cmd.timestamp)
    rows["operating"].append(operating)
    rows["mode"].append(MODE_ORDER.index(cmd.base.mode))
    rows["action"].append(cmd.action)
    rows["state"].append(sim.state())
    rows["target"].append(cmd.retarget.hand_target_pos if operating else nan3)
    rows["site"].append(episode_frame(sim, sim.data.site_xpos[site_ids]))
    rows["base_target"].append(cmd.retarget.base_target if operating else np.full(3, np.nan))
    body = cmd.body or controller.last_body
    n_joints = len(body_mod.SKELETON_JOINTS)
    rows["skeleton"].append(body.skeleton if body is not None else np.full((n_joints, 3), np.nan))
    rows["facing"].append(body.facing if body is not None else np.nan)
    rows["reasons"].append(list(cmd.status.reasons))
    anchor = controller.retargeter.anchor_state if controller.retargeter else None
    blend = controller.config.retarget.blend_time
    rows["blend_end"].append(
        operating and anchor is not None and cmd.timestamp - anchor.time >= blend
    )
    links = np.array([[sim.data.xpos[b] for b in arm] for arm in link_ids])  # [2, 7, 3]
    sites = sim.data.site_xpos[site_ids][:, None, :]
    rows["robot_links"].append(episode_frame(sim, np.concatenate([links, sites], axis=1)))


def tracking_error(log: ReplayLog) -> np.ndarray:
    """[m, 2] gripper-site distance to its target, over cycles past the re-anchoring blend."""
    keep = log.blend_end
    return np.linalg.norm(log.site[keep] - log.target[keep], axis=-1)


def summarize(log: ReplayLog) -> dict:
    err = tracking_error(log)
    arm = log.state[:, embodiment.STATE.arm]
    margin = np.minimum(arm - embodiment.ARM_JOINT_LOWER, embodiment.ARM_JOINT_UPPER - arm)
    modes = log.mode[log.operating]
    return {
        "cycles": int(len(log.time)),
        "operating_cycles": int(log.operating.sum()),
        "hold_cycles": int((~log.operating).sum()),
        "mode_cycles": {m.value: int((modes == i).sum()) for i, m in enumerate(MODE_ORDER)},
        "mode_switches": int(np.count_nonzero(np.diff(modes))) if len(modes) else 0,
        "tracking_error_m": {
            "median": float(np.median(err)) if err.size else None,
            "p90": float(np.percentile(err, 90)) if err.size else None,
            "max": float(np.max(err)) if err.size else None,
        },
        "min_joint_limit_margin_rad": float(margin.min()),
        "final_base_pose": [float(v) for v in log.state[-1, embodiment.STATE.base]],
        "wall_s": log.wall,
    }


# --- views -----------------------------------------------------------------------------------


def plot_summary(log: ReplayLog, path: Path) -> None:
    """Four panels: paths (top view), tracking error, base command and mode, limit margins."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(12, 9))
    a = ax[0, 0]
    pelvis = log.skeleton[:, 0, :2]
    a.plot(pelvis[:, 0], pelvis[:, 1], "k--", lw=1, label="operator pelvis (tracking frame)")
    base = log.state[:, embodiment.STATE.base]
    a.plot(base[:, 0], base[:, 1], "b-", lw=2, label="robot base")
    a.plot(log.base_target[:, 0], log.base_target[:, 1], "c:", lw=1, label="base target")
    for i, (c, name) in enumerate((("tab:green", "left"), ("tab:red", "right"))):
        a.plot(log.site[:, i, 0], log.site[:, i, 1], color=c, lw=1, label=f"{name} gripper")
        a.plot(log.target[:, i, 0], log.target[:, i, 1], ":", color=c, lw=1)
    a.set_aspect("equal")
    a.set_title("top view (dotted: targets)")
    a.legend(fontsize=7)
    a = ax[0, 1]
    err = np.linalg.norm(log.site - log.target, axis=-1) * 100
    a.plot(log.time, err[:, 0], color="tab:green", label="left")
    a.plot(log.time, err[:, 1], color="tab:red", label="right")
    a.set_ylabel("gripper − target (cm)")
    a.set_title("tracking error")
    a.legend()
    a = ax[1, 0]
    act = log.action[:, embodiment.ACTION.base]
    for k, n in enumerate(("v_x", "v_y", "ω")):
        a.plot(log.time, act[:, k], label=n)
    a2 = a.twinx()
    a2.step(log.time, log.mode, "k", lw=0.7, where="post")
    a2.set_yticks(range(len(MODE_ORDER)), [m.value for m in MODE_ORDER])
    hold = ~log.operating
    a.fill_between(log.time, -1.6, 1.6, where=hold, color="0.85", step="post", label="hold")
    a.set_title("base command (robot frame) and mode")
    a.legend(fontsize=7, loc="upper left")
    a = ax[1, 1]
    arm = log.state[:, embodiment.STATE.arm]
    margin = np.minimum(arm - embodiment.ARM_JOINT_LOWER, embodiment.ARM_JOINT_UPPER - arm)
    for j in range(margin.shape[1]):
        a.plot(log.time, margin[:, j], lw=0.8)
    a.set_title("arm joint distance to limits (rad)")
    a.set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_video(log: ReplayLog, path: Path, stride: int = 2) -> None:
    """Operator skeleton (left) beside the robot (right): top row top views, bottom side views."""
    import imageio.v2 as imageio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(9.6, 8.0), dpi=100)
    fps = max(1, round(1.0 / (embodiment.CONTROL_DT * stride)))
    bones = body_mod.SKELETON_BONES
    half = robot_mjcf.CHASSIS_HALF
    rect = np.array(
        [
            [half[0], half[1]],
            [-half[0], half[1]],
            [-half[0], -half[1]],
            [half[0], -half[1]],
            [half[0], half[1]],
        ]
    )
    with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=16) as writer:
        for k in tqdm(range(0, len(log.time), stride), desc="video"):
            for a in ax.flat:
                a.cla()
            skel, facing = log.skeleton[k], log.facing[k]
            centre = skel[0] if np.isfinite(skel).all() else np.zeros(3)
            # Operator, top view (tracking frame, centred on the pelvis).
            a = ax[0, 0]
            for i, j in bones:
                a.plot(*(skel[[i, j], :2] - centre[:2]).T, "k-", lw=2)
            a.set_title(f"operator top  t={log.time[k]:.2f}s")
            # Operator, side view in its heading frame (forward, up).
            a = ax[1, 0]
            if np.isfinite(facing):
                local = (skel - [centre[0], centre[1], 0.0]) @ fr.rot_z(facing)
                for i, j in bones:
                    a.plot(local[[i, j], 0], local[[i, j], 2], "k-", lw=2)
            a.set_title("operator side (heading frame)")
            # Robot, top view (episode frame, centred on the base).
            base = log.state[k, embodiment.STATE.base].astype(np.float64)
            links, target = log.robot_links[k], log.target[k]
            a = ax[0, 1]
            foot = rect @ fr.rot_2d(base[2]).T
            a.plot(foot[:, 0], foot[:, 1], "b-")
            for arm, c in zip(range(2), ("tab:green", "tab:red")):
                a.plot(*(links[arm, :, :2] - base[:2]).T, "-o", color=c, ms=2)
                if np.isfinite(target[arm]).all():
                    a.plot(*(target[arm, :2] - base[:2]), "x", color=c, ms=10, mew=2)
            mode = MODE_ORDER[log.mode[k]].value
            status = "operating" if log.operating[k] else "HOLD " + ",".join(log.reasons[k])
            a.set_title(f"robot top  {mode}  {status}"[:60])
            # Robot, side view in its heading frame.
            a = ax[1, 1]
            rot = fr.rot_z(base[2])
            for arm, c in zip(range(2), ("tab:green", "tab:red")):
                pts = (links[arm] - [base[0], base[1], 0.0]) @ rot
                a.plot(pts[:, 0], pts[:, 2], "-o", color=c, ms=2)
                if np.isfinite(target[arm]).all():
                    t_local = (target[arm] - [base[0], base[1], 0.0]) @ rot
                    a.plot(t_local[0], t_local[2], "x", color=c, ms=10, mew=2)
            a.plot(
                [-half[0], half[0], half[0], -half[0], -half[0]],
                [0.14, 0.14, robot_mjcf.DECK_Z, robot_mjcf.DECK_Z, 0.14],
                "b-",
            )
            a.set_title("robot side (heading frame); x = scaled hand target")
            # (x range, y range) per panel: top views ±1.2 m, side views from the floor up.
            limits = {
                (0, 0): (1.2, (-1.2, 1.2)),
                (0, 1): (1.2, (-1.2, 1.2)),
                (1, 0): (1.0, (0.0, 2.0)),
                (1, 1): (1.0, (0.0, 1.4)),
            }
            for (r, c), (xr, yr) in limits.items():
                ax[r, c].set_xlim(-xr, xr)
                ax[r, c].set_ylim(*yr)
                ax[r, c].set_aspect("equal")
                ax[r, c].grid(alpha=0.3)
            fig.canvas.draw()
            frame = np.asarray(fig.canvas.buffer_rgba())[..., :3]
            writer.append_data(frame)
    plt.close(fig)


# --- CLI -------------------------------------------------------------------------------------


def _parse(argv):
    p = argparse.ArgumentParser(
        prog="python -m experiments.retarget", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--input", help="tracker recording (.jsonl or .jsonl.gz)")
    p.add_argument(
        "--live",
        metavar="CONFIG",
        help="SteamVR trackers of a tracker config file instead of a recording",
    )
    p.add_argument("--check", action="store_true", help="with --live: list the devices and exit")
    p.add_argument(
        "--duration",
        type=float,
        default=math.inf,
        metavar="S",
        help="with --live: seconds to run (default: until Ctrl-C)",
    )
    p.add_argument("--out", help="output directory")
    p.add_argument("--generate", metavar="SCRIPT", help="first write a synthetic recording")
    p.add_argument("--noise", type=float, default=0.0, help="generated: position noise σ (m)")
    p.add_argument(
        "--dropout",
        type=float,
        action="append",
        default=[],
        metavar="T",
        help="generated: 0.3 s right-controller dropout at T s (repeatable)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", help="replay in a task scene of sim.tasks (default: robot alone)")
    p.add_argument("--realtime", action="store_true", help="pace the replay at wall-clock speed")
    p.add_argument("--no-record", action="store_true", help="do not write the episode dataset")
    p.add_argument("--image-size", type=int, default=64, help="local camera side (pixels)")
    p.add_argument("--pano-height", type=int, default=64, help="ERP panorama height (pixels)")
    p.add_argument("--video", action="store_true", help="write replay.mp4")
    p.add_argument("--video-stride", type=int, default=2, help="cycles per video frame")
    args = p.parse_args(argv)
    if (args.input is None) == (args.live is None):
        p.error("give one of --input TRACKS or --live CONFIG")
    if args.live and args.generate:
        p.error("--generate writes a recording; it does not apply to --live")
    if args.check and not args.live:
        p.error("--check applies to --live only")
    if args.out is None and not args.check:
        p.error("--out is required")
    if not args.duration > 0:
        p.error(f"--duration must be > 0 s, got {args.duration}")
    return args


def _open_live(config: str):
    """(the SteamVR source of a tracker config, None) or (None, one-line error)."""
    from panovla_jax.teleop.openvr_source import OpenVRUnavailable, open_tracker_source

    try:
        return open_tracker_source(config), None
    except (st.StreamFormatError, OpenVRUnavailable) as e:
        return None, str(e)


def main(argv=None) -> int:
    args = _parse(argv)
    live = None
    if args.live:
        live, error = _open_live(args.live)
        if error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        if args.check:
            try:
                print(live.check())
            finally:
                live.close()
            return 0
    try:
        return _run(args, live)
    finally:
        if live is not None:
            live.close()


def _run(args, live) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = None
    if live is None:
        tracks = Path(args.input)
        if args.generate:
            faults = [synthetic.Fault("dropout", t, 0.3) for t in args.dropout]
            try:
                rec = synthetic.generate(
                    args.generate, seed=args.seed, noise=args.noise, faults=faults
                )
            except ValueError as e:
                print(f"error: --generate: {e}", file=sys.stderr)
                return 2
            st.save_recording(tracks, rec)
            print(f"wrote {tracks} ({len(rec.frames)} frames, {rec.duration:.1f} s)")
        try:
            with _quiet(st.log):  # its warnings are printed below, once each
                rec = st.load_recording(tracks)
        except (FileNotFoundError, st.StreamFormatError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        for w in rec.warnings:
            print(f"warning: {w}", file=sys.stderr)
    sim = ReplaySim(args.task, args.seed)
    recorder = cameras = writer = None
    if not args.no_record:
        from data_pipeline.schema import Episode
        from data_pipeline.writer import DatasetWriter

        writer = DatasetWriter(out / "dataset", append=(out / "dataset").exists())
        recorder = EpisodeRecorder(writer, Episode)
        recorder.start(
            instruction=sim.instruction,
            task=args.task or "teleop_replay",
            spatial_setting=sim.setting,
        )
        from sim.cameras import Cameras

        cameras = Cameras(sim.model, sim.geom_class, args.image_size, args.pano_height)
    try:
        log = replay(
            rec, live=live, duration=args.duration, sim=sim, realtime=args.realtime,
            recorder=recorder, cameras=cameras, progress=True,
        )  # fmt: skip
    except KeyboardInterrupt:
        if writer is not None:
            writer.close()
        print("interrupted before the first control cycle; nothing recorded", file=sys.stderr)
        return 130
    summary = summarize(log)
    if recorder is not None and writer is not None:
        if recorder.num_frames:
            summary["episode_index"] = recorder.finish()
            summary["dataset"] = str(out / "dataset")
        writer.close()
    if not log.operating.any():
        print("warning: the operator never engaged (no operating cycle): no episode was "
              "recorded", file=sys.stderr)  # fmt: skip
    plot_summary(log, out / "replay.png")
    if args.video:
        write_video(log, out / "replay.mp4", stride=max(1, args.video_stride))
    (out / "replay_summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


@contextlib.contextmanager
def _quiet(logger: logging.Logger):
    """Hold a logger's warnings back (the CLI prints them itself, as ``warning:`` lines)."""
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


if __name__ == "__main__":
    sys.exit(main())
