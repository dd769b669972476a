"""Synthetic tracker recordings of a scripted operator, for tests and demos.

An operator of a given stature (proportions from the same anthropometric ratios the body fit
uses) performs a script of *segments* — calibration T-pose, walking, turning, side steps,
reaching (within and beyond the robot's workspace: a forward lean with a stretched arm),
grasping with the trigger — from which the six devices' poses are sampled at the tracker rate.
Between segment keyframes, pelvis, hands, lean and triggers move along smoothstep profiles;
feet step procedurally (alternating swings with a lift) whenever the pelvis translates or turns.
Device frames deliberately differ from the body frames (a tilted controller grip, a waist
tracker worn at the front of the belt, rotated), as real trackers do, so calibration has work.

Faults can be injected after the fact: sensor noise, dropouts (``valid = False`` with NaN
poses), single-frame jumps, repeated (stale) timestamps, swapped (out-of-order) frames.

Scripts are "+"-joined segment names, or a preset name from :data:`PRESETS`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from panovla_jax.teleop import rotations as fr
from panovla_jax.teleop import stream as st

# Proportions (fractions of stature) of the synthetic operator.
EYE_HEIGHT = 0.936
SHOULDER_HEIGHT = 0.818
NECK_HEIGHT = 0.858  # base of the neck
SHOULDER_SPACING = 0.23
ARM_LENGTH = 0.38  # shoulder joint → controller grip, arm straight
WAIST_HEIGHT = 0.58
HEAD_FORWARD = 0.05  # eyes ahead of the neck axis
STANCE_WIDTH = 0.11  # half distance between the ankles
ANKLE_TRACKER_HEIGHT = 0.07  # m above the floor
STEP_PERIOD = 0.5  # s per single step (one foot's swing)
STEP_LIFT = 0.07  # m
WAIST_TRACKER_FORWARD = 0.12  # m ahead of the body midline (belt buckle)

# Device mounting rotations: device frame relative to the body part's heading frame.
CONTROLLER_MOUNT = fr.axis_angle_to_mat(np.array([0.0, 1.0, 0.0]), 0.6)  # grip tilted 34°
WAIST_MOUNT = fr.axis_angle_to_mat(np.array([0.0, 1.0, 0.0]), -np.pi / 2)  # tracker z forward
ANKLE_MOUNT = fr.axis_angle_to_mat(np.array([1.0, 0.0, 0.0]), np.pi / 2)


@dataclasses.dataclass(frozen=True)
class OperatorPose:
    """A keyframe of the script."""

    xy: np.ndarray  # [2] pelvis midline position on the floor (tracking frame)
    yaw: float  # facing, rad
    lean: float  # trunk forward lean, rad (rotation about the pelvis' lateral axis)
    arm: np.ndarray  # [2, 3] grip − (leaning) shoulder, heading frame (x fwd, y left, z up)
    hand_rot: np.ndarray  # [2, 3] controller rotation vector relative to neutral, heading frame
    trigger: np.ndarray  # [2] 0..1
    buttons: np.ndarray  # [2] bitmask, held throughout the segment that ends here
    arc: bool = False  # the segment ending here walks a circular arc along the heading


def _pose(pose: OperatorPose, **kw) -> OperatorPose:
    """The next keyframe: ``pose`` with some parts changed and no buttons held."""
    return dataclasses.replace(pose, **{"buttons": np.zeros(2, np.int64), "arc": False, **kw})


def _arc_point(xy0: np.ndarray, yaw0: float, radius: float, turn: float) -> np.ndarray:
    """Where walking a circle of ``radius`` along the heading for a ``turn`` (rad) ends up."""
    if abs(turn) < 1e-9:
        return xy0.copy()
    r = radius * np.sign(turn)  # left turns (turn > 0) curve to the left
    return xy0 + r * np.array(
        [np.sin(yaw0 + turn) - np.sin(yaw0), -np.cos(yaw0 + turn) + np.cos(yaw0)]
    )


def _walk_arc(p: OperatorPose, radius: float, turn: float) -> OperatorPose:
    return _pose(p, xy=_arc_point(p.xy, p.yaw, radius, turn), yaw=p.yaw + turn, arc=True)


def _ready_arm(height: float) -> np.ndarray:
    """Controllers held in front, elbows bent (both arms)."""
    return height * np.array([[0.20, 0.0, -0.17], [0.20, 0.0, -0.17]])


def _heading_move(pose: OperatorPose, forward: float, left: float) -> np.ndarray:
    return pose.xy + fr.rot_2d(pose.yaw) @ np.array([forward, left])


# Segment name → (duration s, function (start pose, stature) → end pose).
def _seg_calibrate(p, h):
    arm = h * np.array([[0.0, ARM_LENGTH, 0.0], [0.0, -ARM_LENGTH, 0.0]])
    both = st.BUTTON_PRIMARY
    return dataclasses.replace(
        p, arm=arm, hand_rot=np.zeros((2, 3)), lean=0.0, buttons=np.array([both, both])
    )


SEGMENTS = {
    "calibrate": (1.2, _seg_calibrate),
    "ready": (1.2, lambda p, h: _pose(p, arm=_ready_arm(h), lean=0.0, hand_rot=np.zeros((2, 3)))),
    "stand": (1.0, lambda p, h: _pose(p)),
    "walk": (3.0, lambda p, h: _pose(p, xy=_heading_move(p, 1.2, 0.0))),
    "back": (2.5, lambda p, h: _pose(p, xy=_heading_move(p, -0.6, 0.0))),
    "turn_left": (2.0, lambda p, h: _pose(p, yaw=p.yaw + np.pi / 2)),
    "turn_right": (2.0, lambda p, h: _pose(p, yaw=p.yaw - np.pi / 2)),
    "sidestep_left": (2.0, lambda p, h: _pose(p, xy=_heading_move(p, 0.0, 0.5))),
    "sidestep_right": (2.0, lambda p, h: _pose(p, xy=_heading_move(p, 0.0, -0.5))),
    "arc": (3.0, lambda p, h: _walk_arc(p, 0.9, np.pi / 2)),  # forward, curving left
    "reach": (1.5, lambda p, h: _pose(
        p, arm=_ready_arm(h) + h * np.array([[0.08, 0.0, 0.06], [0.10, -0.03, 0.03]]),
        hand_rot=np.array([[0.0, 0.3, 0.0], [0.2, 0.0, -0.2]]))),
    "reach_side": (1.5, lambda p, h: _pose(
        p, arm=_ready_arm(h) + h * np.array([[0.0, 0.12, 0.05], [0.05, -0.05, 0.0]]))),
    "reach_far": (2.0, lambda p, h: _pose(
        p, lean=0.55, arm=h * np.array([[0.37, 0.0, -0.08], [0.20, 0.0, -0.17]]))),
    "grasp": (0.8, lambda p, h: _pose(p, trigger=np.array([1.0, 1.0]))),
    "release": (0.8, lambda p, h: _pose(p, trigger=np.array([0.0, 0.0]))),
}  # fmt: skip

PRESETS = {
    "walk_reach": "calibrate+ready+walk+reach+grasp+ready+release+turn_left+reach_far+ready+stand",
    "tour": "calibrate+ready+walk+turn_left+sidestep_right+arc+back+turn_right+stand",
    "reach_far": "calibrate+ready+stand+reach_far+stand+ready+stand",
    "grasp": "calibrate+ready+reach+grasp+ready+release+stand",
    "all": "calibrate+ready+walk+reach+grasp+ready+release+turn_left+sidestep_left+arc+"
    "reach_far+ready+back+turn_right+reach_side+stand",
}


def parse_script(script: str) -> list[str]:
    """Segment names of a preset or a "+"-joined script; unknown names raise ValueError."""
    script = PRESETS.get(script, script)
    names = [s.strip() for s in script.split("+") if s.strip()]
    unknown = [n for n in names if n not in SEGMENTS]
    if unknown or not names:
        raise ValueError(
            f"unknown segment(s) {unknown} in script {script!r}; segments: "
            f"{', '.join(SEGMENTS)}; presets: {', '.join(PRESETS)}"
        )
    return names


@dataclasses.dataclass(frozen=True)
class Fault:
    """An injected tracking fault."""

    kind: str  # "dropout" | "nan" | "jump" | "stale" | "out_of_order"
    time: float  # s from the start of the recording
    duration: float = 0.0  # s (dropout, nan, stale); a jump/out_of_order hits one frame
    device: str = "right_controller"  # affected device (dropout, nan, jump)
    magnitude: float = 0.5  # m, displacement of a jump


FAULT_KINDS = ("dropout", "nan", "jump", "stale", "out_of_order")


def _smooth(s):
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _keyframes(names: Sequence[str], height: float, xy0, yaw0):
    pose = OperatorPose(
        xy=np.asarray(xy0, dtype=np.float64),
        yaw=float(yaw0),
        lean=0.0,
        arm=height * np.array([[0.0, ARM_LENGTH, 0.0], [0.0, -ARM_LENGTH, 0.0]]),  # T-pose
        hand_rot=np.zeros((2, 3)),
        trigger=np.zeros(2),
        buttons=np.zeros(2, np.int64),
    )
    keys = [(0.0, pose)]
    timeline = []
    t = 0.0
    for name in names:
        duration, fn = SEGMENTS[name]
        pose = fn(pose, height)
        timeline.append((name, t, t + duration))
        t += duration
        keys.append((t, pose))
    return keys, timeline


def _interpolate(keys, t: float) -> OperatorPose:
    """Pose at time t: smoothstep between the keyframes around it (held after the last)."""
    k = next((k for k in range(1, len(keys)) if t <= keys[k][0]), len(keys) - 1)
    (t0, p0), (t1, p1) = keys[k - 1], keys[k]
    s = float(_smooth((t - t0) / max(t1 - t0, 1e-9)))
    turn = p1.yaw - p0.yaw
    if p1.arc and abs(turn) > 1e-9:
        # Along the circle through both keyframes that is tangent to the heading.
        radius = float(np.linalg.norm(p1.xy - p0.xy)) / (2.0 * abs(np.sin(turn / 2.0)))
        xy = _arc_point(p0.xy, p0.yaw, radius, s * turn)
    else:
        xy = p0.xy + s * (p1.xy - p0.xy)
    return OperatorPose(
        xy=xy,
        yaw=p0.yaw + s * turn,
        lean=p0.lean + s * (p1.lean - p0.lean),
        arm=p0.arm + s * (p1.arm - p0.arm),
        hand_rot=p0.hand_rot + s * (p1.hand_rot - p0.hand_rot),
        trigger=p0.trigger + s * (p1.trigger - p0.trigger),
        buttons=p1.buttons,
        arc=p1.arc,
    )


def _nominal_foot(pose: OperatorPose, side: float) -> np.ndarray:
    return pose.xy + fr.rot_2d(pose.yaw) @ np.array([0.0, side * STANCE_WIDTH])


def _feet(keys, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ankle positions [T, 2, 3] and yaws [T, 2].

    Feet alternate single steps of STEP_PERIOD while the nominal stance half a step ahead
    differs from where the next foot is planted (the pelvis translates or turns).
    """
    n = len(times)
    pos = np.zeros((n, 2, 3))
    yaw = np.zeros((n, 2))
    p0 = _interpolate(keys, 0.0)
    planted = [_nominal_foot(p0, s) for s in (1.0, -1.0)]
    planted_yaw = [p0.yaw, p0.yaw]
    swing = None  # (foot, t_start, from_xy, to_xy, from_yaw, to_yaw)
    next_foot = 0
    for i, t in enumerate(times):
        if swing is not None and t - swing[1] >= STEP_PERIOD:
            foot = swing[0]
            planted[foot], planted_yaw[foot] = swing[3], swing[5]
            swing = None
            next_foot = 1 - foot
        if swing is None:
            ahead = _interpolate(keys, t + STEP_PERIOD)
            target = _nominal_foot(ahead, 1.0 if next_foot == 0 else -1.0)
            moved = np.linalg.norm(target - planted[next_foot]) > 0.03
            turned = abs(ahead.yaw - planted_yaw[next_foot]) > 0.05
            if moved or turned:
                swing = (
                    next_foot,
                    t,
                    planted[next_foot],
                    target,
                    planted_yaw[next_foot],
                    ahead.yaw,
                )
        for f in (0, 1):
            if swing is not None and swing[0] == f:
                _, ts, a, b, ya, yb = swing
                phase = (t - ts) / STEP_PERIOD
                s = float(_smooth(phase))
                xy = a + s * (b - a)
                z = ANKLE_TRACKER_HEIGHT + STEP_LIFT * np.sin(np.pi * phase)
                pos[i, f] = [xy[0], xy[1], z]
                yaw[i, f] = ya + s * (yb - ya)
            else:
                pos[i, f] = [planted[f][0], planted[f][1], ANKLE_TRACKER_HEIGHT]
                yaw[i, f] = planted_yaw[f]
    return pos, yaw


def operator_frame(pose: OperatorPose, height: float, t: float, seq: int, feet, feet_yaw):
    """Device poses of the operator in ``pose`` (feet given: [2, 3] positions, [2] yaws)."""
    heading = fr.rot_z(pose.yaw)
    pelvis = np.array([pose.xy[0], pose.xy[1], WAIST_HEIGHT * height])
    lean = fr.axis_angle_to_mat(heading[:, 1], pose.lean)  # about the lateral axis, forward
    trunk = lean @ heading
    neck = pelvis + trunk @ np.array([0.0, 0.0, (NECK_HEIGHT - WAIST_HEIGHT) * height])
    head = neck + trunk @ np.array(
        [HEAD_FORWARD * height, 0.0, (EYE_HEIGHT - NECK_HEIGHT) * height]
    )
    half = 0.5 * SHOULDER_SPACING * height
    up = (SHOULDER_HEIGHT - WAIST_HEIGHT) * height
    shoulders = pelvis + np.array([[0.0, half, up], [0.0, -half, up]]) @ trunk.T
    hands = shoulders + pose.arm @ heading.T
    pos = np.zeros((st.N_DEVICES, 3))
    rot = np.zeros((st.N_DEVICES, 3, 3))
    pos[st.HEADSET], rot[st.HEADSET] = head, trunk
    for a, dev in enumerate(st.HAND_DEVICES):
        pos[dev] = hands[a]
        rot[dev] = heading @ fr.rotvec_to_mat(pose.hand_rot[a]) @ CONTROLLER_MOUNT
    pos[st.WAIST] = pelvis + heading @ np.array([WAIST_TRACKER_FORWARD, 0.0, 0.0])
    rot[st.WAIST] = heading @ WAIST_MOUNT
    for a, dev in enumerate(st.ANKLE_DEVICES):
        pos[dev] = feet[a]
        rot[dev] = fr.rot_z(feet_yaw[a]) @ ANKLE_MOUNT
    quat = np.stack([fr.mat_to_quat(r) for r in rot])
    return st.make_frame(t, seq, pos, quat, None, pose.trigger, pose.buttons)


def generate(
    script: str = "walk_reach",
    *,
    height: float = 1.75,
    rate_hz: float = 90.0,
    seed: int = 0,
    noise: float = 0.0,
    rotation_noise: float = 0.0,
    faults: Sequence[Fault] = (),
    start_xy=(0.0, 0.0),
    start_yaw: float = 0.0,
    t0: float = 0.0,
) -> st.TrackerRecording:
    """A recording of the scripted operator.

    ``noise``: position noise σ (m) on every device; ``rotation_noise``: σ (rad) of a random
    rotation per device and frame; ``faults``: injected faults. ``t0`` offsets all timestamps.
    ``meta`` records the script's segment timeline and the operator's true proportions.
    """
    if not 1.0 < height < 2.5:
        raise ValueError(f"operator height must be within 1.0..2.5 m, got {height}")
    if rate_hz <= 0:
        raise ValueError(f"tracker rate must be > 0 Hz, got {rate_hz}")
    names = parse_script(script)
    keys, timeline = _keyframes(names, height, start_xy, start_yaw)
    duration = keys[-1][0]
    times = np.arange(0.0, duration + 1e-9, 1.0 / rate_hz)
    feet, feet_yaw = _feet(keys, times)
    rng = np.random.default_rng(seed)
    frames = []
    for i, t in enumerate(times):
        pose = _interpolate(keys, t)
        f = operator_frame(pose, height, t0 + t, i, feet[i], feet_yaw[i])
        if noise > 0:
            f = f.replace(position=f.position + rng.normal(0.0, noise, f.position.shape))
        if rotation_noise > 0:
            wobble = [fr.rotvec_to_mat(rng.normal(0.0, rotation_noise, 3)) for _ in range(6)]
            rot = fr.quat_to_mat(f.orientation) @ np.stack(wobble)
            f = f.replace(orientation=np.stack([fr.mat_to_quat(r) for r in rot]))
        frames.append(f)
    frames = inject_faults(frames, faults, t0)
    meta = {
        "generator": "panovla_jax.teleop.synthetic",
        "script": "+".join(names),
        "segments": [[n, a, b] for n, a, b in timeline],
        "rate_hz": rate_hz,
        "seed": seed,
        "operator": {
            "height": height,
            "arm_length": ARM_LENGTH * height,
            "shoulder_spacing": SHOULDER_SPACING * height,
        },
        "faults": [dataclasses.asdict(f) for f in faults],
    }
    return st.TrackerRecording(frames, meta)


def inject_faults(
    frames: list[st.TrackerFrame], faults: Sequence[Fault], t0: float = 0.0
) -> list[st.TrackerFrame]:
    """Apply faults to a time-ordered frame list (a new list; ``t0`` = recording start)."""
    frames = list(frames)
    for fault in faults:
        if fault.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {fault.kind!r}; known: {FAULT_KINDS}")
        dev = st.DEVICE_INDEX[fault.device] if fault.kind in ("dropout", "nan", "jump") else 0
        start = t0 + fault.time
        hit = [
            i
            for i, f in enumerate(frames)
            if start <= f.timestamp <= start + max(fault.duration, 0.0)
        ]
        if not hit:
            hit = [int(np.argmin([abs(f.timestamp - start) for f in frames]))]
        if fault.kind in ("jump", "out_of_order"):
            hit = hit[:1]
        if fault.kind == "stale":
            # The sender keeps re-sending the last sample it had (same stamp and content).
            held = frames[hit[0]]
            for i in hit[1:]:
                frames[i] = held
            continue
        if fault.kind == "out_of_order":
            i = hit[0]
            if i + 1 < len(frames):
                frames[i], frames[i + 1] = frames[i + 1], frames[i]
            continue
        for i in hit:
            f = frames[i]
            pos, valid = f.position.copy(), f.valid.copy()
            if fault.kind == "dropout":
                valid[dev] = False
                pos[dev] = np.nan
            elif fault.kind == "nan":
                pos[dev] = np.nan
            else:  # jump
                pos[dev] = pos[dev] + np.array([fault.magnitude, 0.0, 0.0])
            frames[i] = f.replace(position=pos, valid=valid)
    return frames
