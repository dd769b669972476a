"""Operator body state: calibration, pelvis/facing/hands, foot cues, SMPL-X joint input."""

from __future__ import annotations

import numpy as np
import pytest

from panovla_jax.teleop import body as bd
from panovla_jax.teleop import rotations as fr
from panovla_jax.teleop import stream as st
from panovla_jax.teleop import synthetic

HEIGHT = 1.62
START_YAW = 2.5  # turning left by 90° from here crosses ±π


@pytest.fixture(scope="module")
def run():
    script = "calibrate+ready+walk+stand+turn_left+stand+reach_far+stand"
    rec = synthetic.generate(script, height=HEIGHT, start_xy=(3.0, -1.0), start_yaw=START_YAW)
    segments = {name: (a, b) for name, a, b in rec.meta["segments"]}
    calib = [f for f in rec.frames if f.pressed("left_controller", st.BUTTON_PRIMARY)]
    cal = bd.calibrate(calib)
    est = bd.BodyEstimator(cal)
    states = [est.update(f) for f in rec.frames]
    return rec, segments, cal, states


def _during(states, segments, name, *, tail=None):
    a, b = segments[name]
    if tail is not None:
        a = b - tail
    return [s for s in states if a <= s.timestamp <= b]


def test_calibration_measures_the_operator(run):
    rec, _, cal, _ = run
    truth = rec.meta["operator"]
    assert cal.height == pytest.approx(truth["height"], abs=0.01)
    np.testing.assert_allclose(cal.arm_length, truth["arm_length"], atol=0.01)
    # Shoulders sit at shoulder height, symmetric about the midline, left on +y of the heading.
    shoulder_z = cal.shoulder_offset[:, 2] + synthetic.WAIST_HEIGHT * HEIGHT
    np.testing.assert_allclose(shoulder_z, synthetic.SHOULDER_HEIGHT * HEIGHT, atol=0.01)
    assert cal.shoulder_offset[0, 1] > 0 > cal.shoulder_offset[1, 1]
    np.testing.assert_allclose(cal.shoulder_offset[:, 0], 0.0, atol=0.01)
    # The waist tracker is worn 12 cm ahead of the midline: the pelvis origin is behind it.
    assert np.linalg.norm(cal.waist_to_pelvis) == pytest.approx(
        synthetic.WAIST_TRACKER_FORWARD, abs=0.005
    )
    restored = bd.Calibration.from_dict(cal.to_dict())
    np.testing.assert_allclose(restored.shoulder_offset, cal.shoulder_offset)


def test_ready_pose_hands_relative_to_shoulders_and_neutral_rotation(run):
    _, segments, _, states = run
    s = _during(states, segments, "ready", tail=0.05)[-1]
    expected = HEIGHT * np.array([[0.20, 0.0, -0.17], [0.20, 0.0, -0.17]])
    np.testing.assert_allclose(s.hand_from_shoulder, expected, atol=0.01)
    # Controllers held pointing forward ≡ the calibrated neutral, whatever their mount rotation.
    for a in range(2):
        assert np.linalg.norm(fr.mat_to_rotvec(s.hand_rot_delta[a])) < 0.01
    assert s.facing == pytest.approx(START_YAW, abs=0.01)


def test_facing_is_continuous_through_the_turn(run):
    _, segments, _, states = run
    turn = _during(states, segments, "turn_left")
    facing = np.array([s.facing for s in turn])
    assert np.all(np.abs(np.diff(facing)) < 0.1)  # no ±2π wrap jumps
    final = [s for s in states if s.timestamp >= segments["turn_left"][1] + 0.5][0]
    assert final.facing == pytest.approx(START_YAW + np.pi / 2, abs=0.02)


def test_foot_cues_separate_walking_from_standing(run):
    _, segments, _, states = run
    walk = _during(states, segments, "walk")
    assert np.mean([s.stepping for s in walk]) > 0.8
    lifted = np.array([~s.foot_contact for s in walk])
    assert lifted[:, 0].any() and lifted[:, 1].any()  # both feet swing
    assert not (lifted[:, 0] & lifted[:, 1]).any()  # never both at once (walking, not running)
    still = _during(states, segments, "stand", tail=0.3)
    assert not any(s.stepping for s in still)
    assert all(s.foot_contact.all() for s in still)
    for s in still:
        np.testing.assert_allclose(s.stance_xy, s.pelvis_pos[:2], atol=0.02)


def test_leaning_reach_extends_beyond_the_arm_from_the_pelvis_fixed_shoulder(run):
    _, segments, cal, states = run
    lean = _during(states, segments, "reach_far", tail=0.05)[-1]
    assert np.linalg.norm(lean.hand_from_shoulder[0]) > 1.15 * cal.arm_length[0]
    assert not lean.stepping  # leaning is not walking: the stance, not the pelvis, is kept
    # The skeleton's own shoulder leans forward with the trunk.
    j = bd.SKELETON_JOINTS.index("left_shoulder")
    heading = fr.rot_z(lean.facing)
    assert ((lean.skeleton[j] - lean.pelvis_pos) @ heading)[0] > 0.15


def test_lost_ankle_degrades_without_nan(run):
    rec, _, cal, _ = run
    est = bd.BodyEstimator(cal)
    f = rec.frames[-1]
    pos, valid = f.position.copy(), f.valid.copy()
    pos[st.LEFT_ANKLE] = np.nan
    valid[st.LEFT_ANKLE] = False
    s = est.update(f.replace(position=pos, valid=valid))
    assert np.isfinite(s.skeleton).all() and np.isfinite(s.stance_xy).all()
    assert s.stepping  # an unknown foot cannot vouch for standing still
    pos[st.WAIST] = np.nan
    with pytest.raises(ValueError, match="needs waist tracked"):
        est.update(f.replace(position=pos))


def test_calibration_rejects_wrong_poses(run):
    rec, segments, _, _ = run
    ready = [
        f for f in rec.frames if segments["walk"][0] - 0.3 <= f.timestamp <= segments["walk"][0]
    ]
    with pytest.raises(bd.CalibrationError, match="T-pose"):
        bd.calibrate(ready)
    calib = [f for f in rec.frames if f.pressed("left_controller", st.BUTTON_PRIMARY)]
    swapped = []
    for f in calib:
        pos, quat = f.position.copy(), f.orientation.copy()
        pos[[st.LEFT_CONTROLLER, st.RIGHT_CONTROLLER]] = pos[
            [st.RIGHT_CONTROLLER, st.LEFT_CONTROLLER]
        ]
        swapped.append(f.replace(position=pos, orientation=quat))
    with pytest.raises(bd.CalibrationError, match="swap the controllers"):
        bd.calibrate(swapped)
    with pytest.raises(bd.CalibrationError, match="≥ 3 frames"):
        bd.calibrate(calib[:2])


def _smplx_joints(left_wrist, right_wrist, hand_dirs) -> np.ndarray:
    """A hand-built SMPL-X joint set (y up, facing +z, left = +x) — no model files needed.

    hand_dirs: per hand (finger direction, thumb-side direction) in the y-up frame.
    """
    j = np.zeros((bd.SMPLX_NUM_JOINTS, 3))
    j[bd.SMPLX_PELVIS] = [0.0, 0.95, 0.0]
    j[list(bd.SMPLX_HIPS)] = [[0.09, 0.9, 0.0], [-0.09, 0.9, 0.0]]
    j[list(bd.SMPLX_ANKLES)] = [[0.1, 0.08, 0.0], [-0.1, 0.08, 0.0]]
    j[bd.SMPLX_NECK] = [0.0, 1.46, 0.0]
    j[bd.SMPLX_HEAD] = [0.0, 1.58, 0.0]
    j[list(bd.SMPLX_EYES)] = [[0.03, 1.64, 0.08], [-0.03, 1.64, 0.08]]
    for a, wrist in enumerate((left_wrist, right_wrist)):
        fingers, thumb_side = (np.asarray(v, float) for v in hand_dirs[a])
        j[bd.SMPLX_WRISTS[a]] = wrist
        j[bd.SMPLX_MIDDLE1[a]] = wrist + 0.09 * fingers
        j[bd.SMPLX_INDEX1[a]] = wrist + 0.085 * fingers + 0.025 * thumb_side
        j[bd.SMPLX_PINKY1[a]] = wrist + 0.075 * fingers - 0.03 * thumb_side
    return j


def test_smplx_joints_drive_the_same_body_state():
    forward = np.array([0.0, 0.0, 1.0])  # SMPL-X canonical facing (y up)
    # T-pose: fingers sideways, palms down (thumb side forward).
    tpose = _smplx_joints(
        [0.72, 1.42, 0.0], [-0.72, 1.42, 0.0], [((1, 0, 0), forward), ((-1, 0, 0), forward)]
    )
    frames = [bd.smplx_to_tracker_frame(tpose, 0.01 * i, seq=i) for i in range(5)]
    cal = bd.calibrate(frames, hand_neutral="identity")
    assert cal.height == pytest.approx(1.64 / 0.936, abs=0.01)
    est = bd.BodyEstimator(cal)
    # Hands in front pointing forward with the thumbs up: the neutral (identity) hold.
    up = np.array([0.0, 1.0, 0.0])
    ready = _smplx_joints([0.2, 1.1, 0.4], [-0.2, 1.1, 0.4], [(forward, up), (forward, up)])
    s = est.update(bd.smplx_to_tracker_frame(ready, 1.0, seq=9, trigger=(1.0, 0.0)))
    assert s.facing == pytest.approx(0.0, abs=1e-6)  # +z (y-up) became +x (z-up)
    for a in range(2):
        assert np.linalg.norm(fr.mat_to_rotvec(s.hand_rot_delta[a])) < 1e-6
    # Left hand is on +y; it is 0.4 m in front of the body and below the shoulder.
    assert s.hand_pos[0, 1] > 0 > s.hand_pos[1, 1]
    assert s.hand_from_shoulder[0, 0] == pytest.approx(0.4 + 0.045, abs=0.01)
    assert s.hand_from_shoulder[0, 2] < -0.2
    assert s.trigger.tolist() == [1.0, 0.0]
    with pytest.raises(ValueError, match="SMPL-X joints must be"):
        bd.smplx_to_tracker_frame(np.zeros((22, 3)), 0.0)


def test_an_smplx_sequence_drives_the_teleoperation_loop():
    forward, up = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    tpose = _smplx_joints(
        [0.72, 1.42, 0.0], [-0.72, 1.42, 0.0], [((1, 0, 0), forward), ((-1, 0, 0), forward)]
    )
    ready = _smplx_joints([0.2, 1.1, 0.4], [-0.2, 1.1, 0.4], [(forward, up), (forward, up)])
    rate = 30.0
    seq = [tpose] * 30  # 1 s T-pose, calibration button held
    seq += [tpose + (ready - tpose) * s for s in np.linspace(0.0, 1.0, 30)]
    seq += [ready] * 30
    seq += [ready + forward * 0.6 * s for s in np.linspace(0.0, 1.0, 60)]  # 0.6 m forward
    seq += [ready + forward * 0.6] * 45
    rec = bd.smplx_recording(np.stack(seq), rate, calibration_frames=30)
    assert rec.meta["hand_neutral"] == "identity"

    from panovla_jax.robot import robot_model
    from panovla_jax.teleop.controller import Phase, TeleopConfig, TeleopController

    ctl = TeleopController(robot_model(), TeleopConfig(hand_neutral="identity"))
    phases = [ctl.step(frames, t).phase for t, frames in st.RecordedSource(rec).ticks(25.0)]
    assert ctl.calibration is not None
    assert ctl.calibration.height == pytest.approx(1.64 / 0.936, abs=0.01)
    assert phases[-1] is Phase.OPERATING
    # SMPL-X +z (forward) is the robot's +x: the base walked 0.6 m forward.
    np.testing.assert_allclose(ctl.base_pose, [0.6, 0.0, 0.0], atol=0.05)
