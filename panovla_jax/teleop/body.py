"""Body state of the operator from sparse tracking: calibration and a kinematic skeleton fit.

This stands in for the paper's SMPL reconstruction (SMPL model files are licensed and are not
shipped). From a reference pose it calibrates the operator (stature, arm lengths, shoulder
positions, tracker-to-body offsets); per frame it gives what retargeting needs — the pelvis
pose from the waist tracker, the facing direction, both hand poses (and their offsets from the
pelvis-fixed shoulders), and foot motion cues from the ankle trackers — plus a full skeleton
(elbows and knees by two-bone IK, trunk lean from the headset) for display.

Reference pose ("T-pose"): standing upright, arms stretched out sideways at shoulder height,
controllers held level pointing forward. Stature comes from the headset (eye) height; the
shoulder centre is the point of the line between the hands closest to the headset; shoulder
joint spacing and limb splits are anthropometric ratios (Drillis & Contini segment table).

Frames: the tracking frame (z up, floor at z = ``BodyConfig.floor_z``); the *heading frame* of
a pose is the tracking frame rotated about z by the operator's facing (x forward, y left).

Einsum axis letters: ``a`` arm (left, right); ``i``, ``j``, ``k``, ``l`` 3-D frame axes.

SMPL-X alternative: a user with the SMPL-X model files computes joint positions with their own
model (e.g. the ``smplx`` package's ``output.joints``, first 55 joints in SMPL-X order) and
passes each frame through :func:`smplx_to_tracker_frame` (or a whole sequence through
:func:`smplx_recording`), which places virtual trackers where the VR devices would be (eyes,
palms, pelvis, ankles); calibrate with ``calibrate(frames, hand_neutral="identity")`` (the
loop: ``TeleopConfig(hand_neutral="identity")``) because SMPL-X hand frames are defined so that
a hand pointing forward with the thumb up is the identity.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from panovla_jax.teleop import rotations as fr
from panovla_jax.teleop import stream as st


class CalibrationError(ValueError):
    """The frames given for calibration do not show a usable reference pose."""


@dataclasses.dataclass(frozen=True)
class BodyConfig:
    """Anthropometric ratios and foot-cue thresholds."""

    floor_z: float = 0.0  # m, floor height in the tracking frame
    eye_height_ratio: float = 0.936  # eye height / stature
    shoulder_height_ratio: float = 0.818  # shoulder height / stature (plausibility check)
    shoulder_spacing_ratio: float = 0.23  # distance between shoulder joint centres / stature
    min_span_ratio: float = 0.75  # hand-to-hand span / stature below which arms aren't stretched
    upper_arm_fraction: float = 0.47  # upper arm / (shoulder → controller grip)
    neck_above_shoulder_ratio: float = 0.05  # neck base above the shoulder line / stature
    hip_spacing_ratio: float = 0.10  # distance between hip joint centres / stature
    hip_height_ratio: float = 0.50  # hip joint height / stature
    contact_height: float = 0.04  # m above standing ankle height: the foot is lifted
    contact_speed: float = 0.35  # m/s horizontal ankle speed above which the foot is moving
    velocity_tau: float = 0.06  # s, low-pass time constant of ankle velocity estimates
    step_memory: float = 0.4  # s a "stepping" cue persists after the last lifted/moving foot
    max_gap: float = 0.25  # s between frames beyond which filters restart (after a dropout)


@dataclasses.dataclass(frozen=True)
class Calibration:
    """The operator, measured once from the reference pose."""

    height: float  # m, stature
    arm_length: np.ndarray  # [2] m, shoulder joint → controller grip (left, right)
    shoulder_offset: np.ndarray  # [2, 3] shoulder joints from the pelvis origin, heading frame
    waist_to_pelvis: np.ndarray  # [3] pelvis origin in the waist tracker's frame
    waist_rot_offset: np.ndarray  # [3, 3] waist tracker frame → pelvis frame rotation
    hand_neutral: np.ndarray  # [2, 3, 3] controller rotations in the heading frame, neutral hold
    head_to_neck: np.ndarray  # [3] neck base in the headset frame
    neck_offset: np.ndarray  # [3] neck base from the pelvis origin, heading frame
    hip_offset: np.ndarray  # [2, 3] hip joints from the pelvis origin, heading frame
    ankle_height: np.ndarray  # [2] m, ankle tracker heights while standing
    stance_offset: np.ndarray  # [2] pelvis origin from the ankle midpoint, heading frame (x, y)
    upper_arm: np.ndarray  # [2] m
    forearm: np.ndarray  # [2] m
    thigh: np.ndarray  # [2] m
    shank: np.ndarray  # [2] m

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats)."""
        return {k: np.asarray(v).tolist() for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in d]
        if missing:
            raise CalibrationError(f"calibration record lacks field(s) {missing}")
        kw = {f.name: np.asarray(d[f.name], dtype=np.float64) for f in dataclasses.fields(cls)}
        kw["height"] = float(kw["height"])
        return cls(**kw)


SKELETON_JOINTS = (
    "pelvis", "neck", "head",
    "left_shoulder", "left_elbow", "left_hand",
    "right_shoulder", "right_elbow", "right_hand",
    "left_hip", "left_knee", "left_ankle",
    "right_hip", "right_knee", "right_ankle",
)  # fmt: skip
_J = {n: i for i, n in enumerate(SKELETON_JOINTS)}
SKELETON_BONES = tuple(
    (_J[a], _J[b])
    for a, b in (
        ("pelvis", "neck"), ("neck", "head"),
        ("neck", "left_shoulder"), ("left_shoulder", "left_elbow"), ("left_elbow", "left_hand"),
        ("neck", "right_shoulder"), ("right_shoulder", "right_elbow"),
        ("right_elbow", "right_hand"),
        ("pelvis", "left_hip"), ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
        ("pelvis", "right_hip"), ("right_hip", "right_knee"), ("right_knee", "right_ankle"),
    )
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class BodyState:
    """The operator at one instant, in the tracking frame."""

    timestamp: float  # s, the tracker frame's timestamp
    pelvis_pos: np.ndarray  # [3] pelvis origin (body midline at waist height)
    pelvis_rot: np.ndarray  # [3, 3] pelvis frame (x forward, y left, z up at calibration)
    facing: float  # rad, pelvis heading, unwrapped (continuous across ±π)
    head_pos: np.ndarray  # [3]
    hand_pos: np.ndarray  # [2, 3] controller grips (left, right)
    hand_rot: np.ndarray  # [2, 3, 3] controller orientations
    hand_from_shoulder: np.ndarray  # [2, 3] grip − pelvis-fixed shoulder, heading frame
    hand_rot_delta: np.ndarray  # [2, 3, 3] grip rotation relative to neutral, heading-frame axes
    foot_pos: np.ndarray  # [2, 3] ankle trackers
    foot_vel: np.ndarray  # [2, 3] m/s, low-passed
    foot_contact: np.ndarray  # [2] bool, foot planted (low and not moving)
    stepping: bool  # a foot was lifted or moving within the last step_memory s
    stance_xy: np.ndarray  # [2] pelvis position implied by the planted feet
    trigger: np.ndarray  # [2] analogue triggers
    buttons: np.ndarray  # [2] button bitmasks
    skeleton: np.ndarray  # [15, 3] SKELETON_JOINTS positions, for display


def _heading_yaw_from_hands(left: np.ndarray, right: np.ndarray) -> float:
    lateral = (left - right)[:2]
    # Forward is the lateral (pointing left) axis turned −90° about z.
    return float(np.arctan2(-lateral[0], lateral[1]))


def _mean_rotation(quats: np.ndarray) -> np.ndarray:
    """Average of rotations given as quats [n, 4] (sign-aligned mean, re-normalised) → (3, 3)."""
    q = np.asarray(quats, dtype=np.float64)
    q = q * np.where((q @ q[0]) < 0, -1.0, 1.0)[:, None]
    return fr.quat_to_mat(q.mean(axis=0))


def calibrate(
    frames: Sequence[st.TrackerFrame],
    config: BodyConfig = BodyConfig(),
    hand_neutral: str = "pose",
) -> Calibration:
    """Calibrate from frames of the reference pose (averaged; invalid frames skipped).

    ``hand_neutral``: "pose" takes the controllers' orientations in the reference pose as the
    neutral hold (controllers pointing forward); "identity" declares the neutral to be the
    identity in the heading frame (for virtual trackers, e.g. from SMPL-X, whose hand frames
    are defined that way). Raises :class:`CalibrationError` naming what is wrong.
    """
    good = [f for f in frames if f.valid.all() and np.isfinite(f.position).all()]
    good = [f for f in good if np.isfinite(f.orientation).all()]
    if len(good) < 3:
        raise CalibrationError(
            f"calibration needs ≥ 3 frames with all six devices tracked, got {len(good)} of "
            f"{len(frames)}"
        )
    pos = np.mean([f.position for f in good], axis=0)  # [6, 3]
    rots = [_mean_rotation(np.array([f.orientation[i] for f in good])) for i in range(6)]
    head = pos[st.HEADSET]
    hands = pos[list(st.HAND_DEVICES)]
    waist = pos[st.WAIST]
    ankles = pos[list(st.ANKLE_DEVICES)]

    height = (head[2] - config.floor_z) / config.eye_height_ratio
    if not 1.0 < height < 2.5:
        raise CalibrationError(
            f"headset at {head[2] - config.floor_z:.2f} m above the floor implies a stature of "
            f"{height:.2f} m; expected 1.0..2.5 m (is floor_z={config.floor_z} right?)"
        )
    span = float(np.linalg.norm(hands[0] - hands[1]))
    if span < config.min_span_ratio * height:
        raise CalibrationError(
            f"hands are {span:.2f} m apart, < {config.min_span_ratio:.2f} × stature "
            f"({height:.2f} m): stretch the arms out sideways (T-pose) to calibrate"
        )
    yaw0 = _heading_yaw_from_hands(hands[0], hands[1])
    forward = np.array([np.cos(yaw0), np.sin(yaw0), 0.0])
    head_forward = rots[st.HEADSET][:, 0]
    head_fwd_xy = head_forward[:2] / max(np.linalg.norm(head_forward[:2]), 1e-9)
    if hand_neutral == "pose" and float(head_fwd_xy @ forward[:2]) < 0.0:
        raise CalibrationError(
            "the left controller is on the operator's right (headset faces away from the "
            "direction the hands imply): swap the controllers or face forward"
        )
    shoulder_z = float(hands[:, 2].mean())
    expected = config.floor_z + config.shoulder_height_ratio * height
    if abs(shoulder_z - expected) > 0.12 * height:
        raise CalibrationError(
            f"hands at {shoulder_z - config.floor_z:.2f} m, expected about "
            f"{expected - config.floor_z:.2f} m (shoulder height): raise the arms to shoulder "
            "height to calibrate"
        )
    # Shoulder centre: the point of the hand line closest to the headset (horizontally).
    lateral = (hands[0] - hands[1]) / span
    lat_xy = lateral[:2] / np.linalg.norm(lateral[:2])
    mid = hands.mean(axis=0)
    centre_xy = mid[:2] + lat_xy * float((head[:2] - mid[:2]) @ lat_xy)
    centre = np.array([centre_xy[0], centre_xy[1], shoulder_z])
    half = 0.5 * config.shoulder_spacing_ratio * height
    left_dir = np.array([lat_xy[0], lat_xy[1], 0.0])
    shoulders = np.stack([centre + half * left_dir, centre - half * left_dir])
    arm_length = np.linalg.norm(hands - shoulders, axis=1)

    pelvis0 = np.array([centre_xy[0], centre_xy[1], waist[2]])
    heading0 = fr.rot_z(yaw0)
    waist_rot = rots[st.WAIST]
    if hand_neutral == "pose":
        neutral = np.stack([heading0.T @ rots[i] for i in st.HAND_DEVICES])
    elif hand_neutral == "identity":
        neutral = np.stack([np.eye(3), np.eye(3)])
    else:
        raise ValueError(f"hand_neutral must be 'pose' or 'identity', got {hand_neutral!r}")

    neck = centre + np.array([0.0, 0.0, config.neck_above_shoulder_ratio * height])
    hip_z = config.floor_z + config.hip_height_ratio * height
    hips = np.stack(
        [
            np.array([pelvis0[0], pelvis0[1], hip_z])
            + s * 0.5 * config.hip_spacing_ratio * height * left_dir
            for s in (1.0, -1.0)
        ]
    )
    legs = np.linalg.norm(ankles - hips, axis=1)
    upper = config.upper_arm_fraction * arm_length
    stance = heading0.T @ (pelvis0 - ankles.mean(axis=0))
    return Calibration(
        height=float(height),
        arm_length=arm_length,
        shoulder_offset=(shoulders - pelvis0) @ heading0,
        waist_to_pelvis=waist_rot.T @ (pelvis0 - waist),
        waist_rot_offset=waist_rot.T @ heading0,
        hand_neutral=neutral,
        head_to_neck=rots[st.HEADSET].T @ (neck - head),
        neck_offset=heading0.T @ (neck - pelvis0),
        hip_offset=(hips - pelvis0) @ heading0,
        ankle_height=ankles[:, 2].copy(),
        stance_offset=stance[:2],
        upper_arm=upper,
        forearm=arm_length - upper,
        thigh=0.5 * legs,
        shank=0.5 * legs,
    )


def _norm(v: np.ndarray) -> float:
    # math.sqrt of a dot product: a small vector's norm without np.linalg's overhead.
    return math.sqrt(float(v @ v))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _two_bone(root, tip, l1, l2, pole) -> np.ndarray:
    """Middle joint (3,) of a two-bone chain root→mid→tip bending towards ``pole`` (3,)."""
    d = tip - root
    dist = _norm(d)
    if dist < 1e-9:
        return root + l1 * pole / max(_norm(pole), 1e-9)
    axis = d / dist
    reach = min(dist, l1 + l2 - 1e-6)
    a = (l1 * l1 - l2 * l2 + reach * reach) / (2.0 * reach)  # along the axis from the root
    h = math.sqrt(max(l1 * l1 - a * a, 0.0))
    perp = pole - axis * float(pole @ axis)
    n = _norm(perp)
    perp = perp / n if n > 1e-9 else np.zeros(3)
    return root + axis * a + perp * h


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation (3, 3) taking direction ``a`` to direction ``b``."""
    a = a / _norm(a)
    b = b / _norm(b)
    v = _cross(a, b)
    s = _norm(v)
    c = float(a @ b)
    if s < 1e-9:
        return np.eye(3) if c > 0 else fr.axis_angle_to_mat(np.array([1.0, 0.0, 0.0]), np.pi)
    return fr.axis_angle_to_mat(v / s, np.arctan2(s, c))


class BodyEstimator:
    """Per-frame body state from tracker frames, given a calibration (keeps filter state)."""

    def __init__(self, calibration: Calibration, config: BodyConfig = BodyConfig()):
        self.calibration = calibration
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Forget filter history (ankle velocities, stepping memory, yaw unwrapping)."""
        self._last_t: float | None = None
        self._last_foot: np.ndarray | None = None
        self._foot_vel = np.zeros((2, 3))
        self._last_step_t = -np.inf
        self._facing: float | None = None

    def update(self, frame: st.TrackerFrame) -> BodyState:
        """Body state from one frame.

        The waist tracker and both controllers must be tracked (ValueError otherwise; the safety
        monitor guarantees it for required devices). A lost headset or ankle tracker degrades
        gracefully: the head is placed above the pelvis, a lost foot below its hip and counted
        as moving (so the pelvis, not the stance, drives the base).
        """
        cal, cfg = self.calibration, self.config
        t = frame.timestamp
        pos = frame.position
        usable = frame.valid & np.isfinite(pos).all(axis=1)
        usable &= np.isfinite(frame.orientation).all(axis=1)
        needed = [st.WAIST, *st.HAND_DEVICES]
        if not usable[needed].all():
            missing = [st.DEVICES[i] for i in needed if not usable[i]]
            raise ValueError(f"body state needs {', '.join(missing)} tracked (frame t={t})")
        quat = np.where(usable[:, None], frame.orientation, [1.0, 0.0, 0.0, 0.0])
        rot = fr.quat_to_mat(quat)  # [6, 3, 3]
        waist_rot = rot[st.WAIST]
        pelvis_rot = waist_rot @ cal.waist_rot_offset
        pelvis = pos[st.WAIST] + waist_rot @ cal.waist_to_pelvis
        yaw = fr.yaw_of(pelvis_rot)
        facing = yaw if self._facing is None else fr.unwrap_to(yaw, self._facing)
        self._facing = facing
        heading = fr.rot_z(facing)

        hands = pos[list(st.HAND_DEVICES)]
        hand_rot = rot[list(st.HAND_DEVICES)]
        shoulders_ref = pelvis + cal.shoulder_offset @ heading.T
        hand_from_shoulder = (hands - shoulders_ref) @ heading
        delta = np.einsum("ij,ajk,alk->ail", heading.T, hand_rot, cal.hand_neutral)

        if usable[st.HEADSET]:
            head, head_rot = pos[st.HEADSET].copy(), rot[st.HEADSET]
        else:
            head_rot = heading
            head = pelvis + heading @ (cal.neck_offset + [0.0, 0.0, 0.1 * cal.height])
        feet_ok = usable[list(st.ANKLE_DEVICES)]
        feet = pos[list(st.ANKLE_DEVICES)].copy()
        for a in np.flatnonzero(~feet_ok):
            below_hip = pelvis + heading @ cal.hip_offset[a]
            feet[a] = [below_hip[0], below_hip[1], cal.ankle_height[a]]
        gap = None if self._last_t is None else t - self._last_t
        if gap is None or not (0.0 < gap <= cfg.max_gap):
            self._foot_vel = np.zeros((2, 3))
            if gap is None or gap > cfg.max_gap or gap < 0:
                self._last_step_t = -np.inf
        else:
            raw = (feet - self._last_foot) / gap
            alpha = gap / (cfg.velocity_tau + gap)
            self._foot_vel = self._foot_vel + alpha * (raw - self._foot_vel)
        self._foot_vel[~feet_ok] = 0.0
        self._last_t, self._last_foot = t, feet.copy()
        lifted = feet[:, 2] - cal.ankle_height > cfg.contact_height
        moving = np.linalg.norm(self._foot_vel[:, :2], axis=1) > cfg.contact_speed
        contact = ~(lifted | moving) & feet_ok
        if not contact.all():
            self._last_step_t = t
        stepping = (t - self._last_step_t) <= cfg.step_memory
        stance = feet[:, :2].mean(axis=0) + heading[:2, :2] @ cal.stance_offset

        skeleton = self._skeleton(head, head_rot, pelvis, heading, hands, feet)
        return BodyState(
            timestamp=t,
            pelvis_pos=pelvis,
            pelvis_rot=pelvis_rot,
            facing=facing,
            head_pos=head,
            hand_pos=hands,
            hand_rot=hand_rot,
            hand_from_shoulder=hand_from_shoulder,
            hand_rot_delta=delta,
            foot_pos=feet,
            foot_vel=self._foot_vel.copy(),
            foot_contact=contact,
            stepping=bool(stepping),
            stance_xy=stance,
            trigger=frame.trigger.copy(),
            buttons=frame.buttons.copy(),
            skeleton=skeleton,
        )

    def _skeleton(self, head, head_rot, pelvis, heading, hands, feet) -> np.ndarray:
        cal = self.calibration
        neck = head + head_rot @ cal.head_to_neck
        # Trunk lean: rotate the calibrated pelvis→neck direction onto the current one.
        lean = _align(heading @ cal.neck_offset, neck - pelvis) @ heading
        shoulders = neck + (cal.shoulder_offset - cal.neck_offset) @ lean.T
        hips = pelvis + cal.hip_offset @ heading.T
        left = heading[:, 1]
        fwd = heading[:, 0]
        down = np.array([0.0, 0.0, -1.0])
        out = np.empty((len(SKELETON_JOINTS), 3))
        out[_J["pelvis"]], out[_J["neck"]], out[_J["head"]] = pelvis, neck, head
        for a, side in ((0, "left"), (1, "right")):
            outward = left if a == 0 else -left
            elbow = _two_bone(
                shoulders[a],
                hands[a],
                cal.upper_arm[a],
                cal.forearm[a],
                down + 0.4 * outward - 0.2 * fwd,
            )
            knee = _two_bone(hips[a], feet[a], cal.thigh[a], cal.shank[a], fwd)
            out[_J[f"{side}_shoulder"]] = shoulders[a]
            out[_J[f"{side}_elbow"]] = elbow
            out[_J[f"{side}_hand"]] = hands[a]
            out[_J[f"{side}_hip"]] = hips[a]
            out[_J[f"{side}_knee"]] = knee
            out[_J[f"{side}_ankle"]] = feet[a]
        return out


# --- SMPL-X joint positions → virtual trackers -------------------------------------------------

# SMPL-X joint order (first 55): body 0..21, jaw 22, eyes 23/24, left hand 25..39, right 40..54.
SMPLX_PELVIS = 0
SMPLX_HIPS = (1, 2)
SMPLX_ANKLES = (7, 8)
SMPLX_NECK = 12
SMPLX_HEAD = 15
SMPLX_WRISTS = (20, 21)
SMPLX_EYES = (23, 24)
SMPLX_INDEX1 = (25, 40)
SMPLX_MIDDLE1 = (28, 43)
SMPLX_PINKY1 = (31, 46)
SMPLX_NUM_JOINTS = 55


def _frame_from_axes(x: np.ndarray, z_hint: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) with x along ``x`` and z as close to ``z_hint`` as orthogonality allows."""
    x = x / np.linalg.norm(x)
    z = z_hint - x * float(z_hint @ x)
    z = z / np.linalg.norm(z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def smplx_to_tracker_frame(
    joints: np.ndarray,
    timestamp: float,
    *,
    up_axis: str = "y",
    seq: int = 0,
    trigger: Sequence[float] = (0.0, 0.0),
    buttons: Sequence[int] = (0, 0),
) -> st.TrackerFrame:
    """Virtual tracker frame from SMPL-X joint positions ``joints`` [≥55, 3] (metres).

    ``up_axis`` "y" for SMPL-X's canonical frame (y up), "z" for z-up data such as AMASS. The
    headset sits at the eyes facing the pelvis heading, the controllers at the palms (halfway
    wrist → middle knuckle; x along the fingers, z from the pinky towards the index knuckle, so
    a hand pointing forward, thumb up, is the identity in the heading frame), the waist tracker
    at the pelvis joint (x forward from the hips, z up), the ankle trackers at the ankles.
    """
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 2 or j.shape[0] < SMPLX_NUM_JOINTS or j.shape[1] != 3:
        raise ValueError(f"SMPL-X joints must be [≥{SMPLX_NUM_JOINTS}, 3], got {j.shape}")
    if up_axis == "y":
        j = j[:, [2, 0, 1]]  # (x, y, z)_y-up → (z, x, y): a proper rotation putting y up on z
    elif up_axis != "z":
        raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")
    up = np.array([0.0, 0.0, 1.0])
    lateral = j[SMPLX_HIPS[0]] - j[SMPLX_HIPS[1]]
    pelvis_rot = _frame_from_axes(np.cross(lateral, up), up)
    pos = np.zeros((st.N_DEVICES, 3))
    rot = np.zeros((st.N_DEVICES, 3, 3))
    pos[st.HEADSET] = j[list(SMPLX_EYES)].mean(axis=0)
    rot[st.HEADSET] = _frame_from_axes(pelvis_rot[:, 0], j[SMPLX_HEAD] - j[SMPLX_NECK])
    pos[st.WAIST], rot[st.WAIST] = j[SMPLX_PELVIS], pelvis_rot
    for a, dev in enumerate(st.HAND_DEVICES):
        wrist, middle = j[SMPLX_WRISTS[a]], j[SMPLX_MIDDLE1[a]]
        pos[dev] = 0.5 * (wrist + middle)
        rot[dev] = _frame_from_axes(middle - wrist, j[SMPLX_INDEX1[a]] - j[SMPLX_PINKY1[a]])
    for a, dev in enumerate(st.ANKLE_DEVICES):
        pos[dev], rot[dev] = j[SMPLX_ANKLES[a]], pelvis_rot
    quat = np.stack([fr.mat_to_quat(r) for r in rot])
    return st.make_frame(timestamp, seq, pos, quat, None, trigger, buttons)


def smplx_recording(
    joints: np.ndarray,
    rate_hz: float,
    *,
    up_axis: str = "y",
    trigger: np.ndarray | None = None,
    calibration_frames: int = 0,
    meta: dict | None = None,
) -> st.TrackerRecording:
    """A tracker recording from an SMPL-X joint sequence ``joints`` [T, ≥55, 3] at ``rate_hz``.

    ``trigger`` [T, 2] gives the grippers (default open). The first ``calibration_frames``
    frames carry the calibration button on both controllers, so the teleoperation loop
    calibrates from them: they must show the T-pose, and the loop must be configured with
    ``TeleopConfig(hand_neutral="identity")``.
    """
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3:
        raise ValueError(f"SMPL-X joint sequence must be [T, ≥55, 3], got {j.shape}")
    if rate_hz <= 0:
        raise ValueError(f"rate must be > 0 Hz, got {rate_hz}")
    trig = np.zeros((len(j), 2)) if trigger is None else np.asarray(trigger, dtype=np.float64)
    if trig.shape != (len(j), 2):
        raise ValueError(f"trigger must be [{len(j)}, 2], got {trig.shape}")
    frames = []
    for i in range(len(j)):
        b = st.BUTTON_PRIMARY if i < calibration_frames else 0
        frames.append(
            smplx_to_tracker_frame(
                j[i], i / rate_hz, up_axis=up_axis, seq=i, trigger=trig[i], buttons=(b, b)
            )
        )
    info = {"source": "smplx", "rate_hz": rate_hz, "hand_neutral": "identity"}
    return st.TrackerRecording(frames, {**info, **(meta or {})})
