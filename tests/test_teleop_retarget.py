"""Retargeting with mink: base follows the pelvis, out-of-workspace reaches move the base
(not the arm into its limits), limits hold per cycle, base motion becomes a robot-frame twist."""

from __future__ import annotations

import dataclasses

import mink
import numpy as np
import pytest

from panovla_jax import embodiment
from panovla_jax.robot import robot_model
from panovla_jax.teleop import rotations as fr
from panovla_jax.teleop import stream as st
from panovla_jax.teleop import synthetic
from panovla_jax.teleop.body import BodyEstimator, calibrate
from panovla_jax.teleop.retarget import RetargetConfig, Retargeter

DT = embodiment.CONTROL_DT


@pytest.fixture(scope="module")
def model():
    return robot_model()


def _segments(rec):
    """Segment name → (start, end) of its first occurrence in the script."""
    out = {}
    for name, a, b in rec.meta["segments"]:
        out.setdefault(name, (a, b))
    return out


def _retarget(model, rec, config: RetargetConfig | None = None):
    """Run body state + retargeting over a recording at 25 Hz; anchor when 'ready' ends."""
    config = config or RetargetConfig()
    cal = calibrate([f for f in rec.frames if f.pressed("left_controller", st.BUTTON_PRIMARY)])
    est = BodyEstimator(cal)
    rt = Retargeter(model, cal, config)
    ready_end = _segments(rec)["ready"][1]
    out = []
    for t, frames in st.RecordedSource(rec).ticks(1.0 / DT):
        if not frames:
            continue
        body = est.update(frames[-1])
        if t < ready_end:
            continue
        if rt.anchor_state is None:
            rt.anchor(body, t)
        out.append((t, body, rt.step(body, t)))
    return rt, out


@pytest.fixture(scope="module")
def far_reach(model):
    rec = synthetic.generate("calibrate+ready+stand+reach_far+stand", seed=1)
    return rec, _retarget(model, rec)


def _at_end_of(rec, results, name):
    end = _segments(rec)[name][1]
    return min(results, key=lambda r: abs(r[0] - end))


def _margin(arm_q: np.ndarray) -> float:
    lo, hi = embodiment.ARM_JOINT_LOWER, embodiment.ARM_JOINT_UPPER
    return float(np.min(np.minimum(arm_q - lo, hi - arm_q)))


def test_reach_beyond_the_workspace_moves_the_base(far_reach):
    rec, (rt, results) = far_reach
    before = next(r for t, b, r in results if t >= _segments(rec)["stand"][0] + 0.5)
    t, body, reach = _at_end_of(rec, results, "reach_far")
    # The left hand is beyond what the arm reaches from where the base was...
    shoulder = rt.robot_shoulder[0]
    target_local = (reach.hand_target_pos[0] - [*before.base_pose[:2], 0.0]) @ fr.rot_z(
        before.base_pose[2]
    )
    assert np.linalg.norm(target_local - shoulder) > 0.8  # reach of the PIPER ≈ 0.76 m
    # ... so the base moved towards it, and the gripper got there.
    heading = fr.rot_z(body.facing)[:2, 0]
    advance = float((reach.base_pose[:2] - before.base_pose[:2]) @ heading)
    assert advance > 0.15
    assert reach.position_error[0] < 0.04
    # The operator's pelvis did not move (it was a lean): the base target stayed put.
    np.testing.assert_allclose(reach.base_target[:2], before.base_target[:2], atol=0.02)


def test_joint_limit_proximity_stays_bounded(far_reach):
    _, (rt, results) = far_reach
    margins = [_margin(r.arm_q) for _, _, r in results]
    cfg = rt.config
    # Never inside the hard margin, and the soft zone keeps the arm well clear of it.
    assert min(margins) > cfg.limit_margin
    assert min(margins) > cfg.limit_margin + 0.5 * cfg.limit_zone


def test_with_the_base_pinned_the_arm_strains_instead(model, far_reach):
    """The counterfactual: what the base motion saves the arm (and the tracking)."""
    rec, (_, free) = far_reach
    pinned_cfg = RetargetConfig(base_position_cost=50.0, base_yaw_cost=50.0)
    _, pinned = _retarget(model, rec, pinned_cfg)
    _, _, f = _at_end_of(rec, free, "reach_far")
    _, _, p = _at_end_of(rec, pinned, "reach_far")
    assert p.position_error[0] > f.position_error[0] + 0.05
    assert _margin(p.arm_q) < _margin(f.arm_q)


def test_within_the_workspace_the_arm_reaches_and_the_base_stays(model):
    rec = synthetic.generate("calibrate+ready+stand+reach+stand", seed=2)
    _, results = _retarget(model, rec)
    start = results[0][2].base_pose
    moved = max(np.linalg.norm(r.base_pose[:2] - start[:2]) for _, _, r in results)
    assert moved < 0.03
    _, _, reach = _at_end_of(rec, results, "reach")
    assert np.all(reach.position_error < 0.01)
    assert np.all(reach.orientation_error < 0.05)


def test_walking_and_turning_drive_the_base_through_the_pelvis(model):
    rec = synthetic.generate("calibrate+ready+walk+turn_left+sidestep_left+stand", seed=3)
    rt, results = _retarget(model, rec)
    t, body, last = results[-1]
    a = rt.anchor_state
    # Operator displacement since anchoring, in the anchor's heading frame, equals the base's.
    human = fr.rot_2d(-a.human_yaw) @ (body.pelvis_pos[:2] - a.human_xy)
    robot = fr.rot_2d(-a.robot_yaw) @ (last.base_pose[:2] - a.robot_xy)
    np.testing.assert_allclose(robot, human, atol=0.03)
    assert last.base_pose[2] - a.robot_yaw == pytest.approx(body.facing - a.human_yaw, abs=0.03)
    # The twist is the per-cycle base motion expressed in the robot frame.
    for (_, _, r0), (_, _, r1) in zip(results[:-1], results[1:]):
        d = r1.base_pose - r0.base_pose
        mid = r0.base_pose[2] + 0.5 * d[2]
        np.testing.assert_allclose(
            r1.base_velocity, [*(fr.rot_2d(-mid) @ d[:2] / DT), d[2] / DT], atol=1e-9
        )


def test_velocity_and_configuration_limits_hold_on_an_abrupt_target(model):
    rec = synthetic.generate("calibrate+ready+stand", seed=4)
    cal = calibrate([f for f in rec.frames if f.pressed("left_controller", st.BUTTON_PRIMARY)])
    cfg = RetargetConfig(blend_time=0.0, ramp_time=0.0)
    rt = Retargeter(model, cal, cfg)
    body = BodyEstimator(cal).update(rec.frames[-1])
    rt.anchor(body, 0.0)
    # The hands leap 0.5 m up and sideways: the solve must spread it over many cycles.
    leap = dataclasses.replace(
        body, hand_from_shoulder=body.hand_from_shoulder + [[0.0, 0.5, 0.5], [0.0, -0.5, 0.5]]
    )
    q_prev, base_prev = rt.arm_q, rt.base_pose
    for k in range(25):
        r = rt.step(leap, (k + 1) * DT)
        step = np.abs(r.arm_q - q_prev)
        assert np.all(step <= cfg.joint_velocity * DT + 1e-9)
        assert np.all(
            np.abs(r.base_pose[:2] - base_prev[:2]) <= cfg.base_linear_velocity * DT + 1e-9
        )
        assert abs(r.base_pose[2] - base_prev[2]) <= cfg.base_angular_velocity * DT + 1e-9
        lo = embodiment.ARM_JOINT_LOWER + cfg.limit_margin
        hi = embodiment.ARM_JOINT_UPPER - cfg.limit_margin
        assert np.all(r.arm_q >= lo - 1e-6) and np.all(r.arm_q <= hi + 1e-6)
        q_prev, base_prev = r.arm_q, r.base_pose
    assert np.abs(r.arm_q - rt.ready_arm_q).max() > 0.3  # it did move a lot


def test_limits_are_passed_to_solve_ik_by_keyword(model, monkeypatch):
    rec = synthetic.generate("calibrate+ready", seed=4)
    cal = calibrate([f for f in rec.frames if f.pressed("left_controller", st.BUTTON_PRIMARY)])
    rt = Retargeter(model, cal)
    body = BodyEstimator(cal).update(rec.frames[-1])
    rt.anchor(body, 0.0)
    seen = []
    real = mink.solve_ik

    def spy(*args, **kwargs):
        seen.append((args, kwargs))
        return real(*args, **kwargs)

    monkeypatch.setattr(mink, "solve_ik", spy)
    rt.step(body, DT)
    assert len(seen) == rt.config.iterations
    args, kwargs = seen[0]
    assert len(args) <= 4 and "safety_break" not in kwargs
    kinds = {type(limit) for limit in kwargs["limits"]}
    assert mink.ConfigurationLimit in kinds
    assert any(issubclass(k, mink.VelocityLimit) for k in kinds)
