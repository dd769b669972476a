"""SR, SCR, stage curves and Wilson intervals on hand-made outcomes."""

import json

import numpy as np
import pytest

from sim.metrics import evaluate, evaluate_by_group, wilson_interval

STAGES = ("a", "b", "c")


def test_sr_scr_and_curves_on_hand_made_outcomes():
    completed = np.array([[1, 1, 1], [1, 1, 0], [1, 0, 0], [0, 0, 0]], bool)
    r = evaluate(completed, STAGES)
    assert r.num_trials == 4
    assert r.sr == pytest.approx(1 / 4)
    # Per trial: 3/3, 2/3, 1/3, 0/3 -> mean 0.5.
    assert r.scr == pytest.approx(0.5)
    assert r.stage_rate == pytest.approx((0.75, 0.5, 0.25))
    assert r.cumulative == pytest.approx((0.75, 0.5, 0.25))


def test_paper_move_pen_row_is_reproduced():
    # 15 trials of 3 stages: 13 complete, 2 stop after stage 2 -> the paper's PanoVLA Move Pen
    # row (SCR 95.6%, SR 86.7%).
    completed = np.ones((15, 3), bool)
    completed[:2, 2] = False
    r = evaluate(completed, STAGES)
    assert round(100 * r.sr, 1) == 86.7
    assert round(100 * r.scr, 1) == 95.6


def test_cumulative_differs_from_stage_rate_when_stages_skip():
    # A trial that "completes" a later stage without an earlier one counts for that stage's
    # bar but not for the cumulative success curve.
    completed = np.array([[0, 1, 1], [1, 1, 1]], bool)
    r = evaluate(completed, STAGES)
    assert r.stage_rate == pytest.approx((0.5, 1.0, 1.0))
    assert r.cumulative == pytest.approx((0.5, 0.5, 0.5))
    assert r.sr == pytest.approx(0.5)
    assert r.scr == pytest.approx((2 / 3 + 1) / 2)


def test_applicable_stages():
    completed = np.array([[1, 1, 0], [1, 0, 0]], bool)
    applicable = np.array([[1, 1, 0], [1, 1, 1]], bool)
    r = evaluate(completed, STAGES, applicable)
    # Trial 0 completes both of its 2 stages (success); trial 1 completes 1 of 3.
    assert r.sr == pytest.approx(0.5)
    assert r.scr == pytest.approx((1.0 + 1 / 3) / 2)
    # Stage c applies to one trial only, which did not complete it.
    assert r.stage_rate == pytest.approx((1.0, 0.5, 0.0))
    assert r.cumulative == pytest.approx((1.0, 0.5, 0.5))


def test_wilson_interval_known_values():
    # Reference values of the Wilson score interval (z = 1.96), e.g. Newcombe (1998), Table I.
    assert wilson_interval(81, 263) == pytest.approx((0.2553, 0.3662), abs=5e-5)
    assert wilson_interval(15, 148) == pytest.approx((0.0624, 0.1605), abs=5e-5)
    assert wilson_interval(0, 20) == pytest.approx((0.0, 0.1611), abs=5e-5)
    assert wilson_interval(1, 29) == pytest.approx((0.0061, 0.1718), abs=5e-5)
    lo, hi = wilson_interval(10, 10)
    assert (lo, hi) == pytest.approx((0.7225, 1.0), abs=5e-5)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(3, 2)


def test_result_intervals_and_dict():
    completed = np.array([[1, 1, 1]] * 9 + [[1, 0, 0]], bool)
    r = evaluate(completed, STAGES)
    assert r.sr_ci == pytest.approx(wilson_interval(9, 10))
    assert r.stage_ci[0] == pytest.approx(wilson_interval(10, 10))
    assert r.cumulative_ci[2] == pytest.approx(wilson_interval(9, 10))
    d = json.loads(json.dumps(r.to_dict()))
    assert d["sr"] == pytest.approx(0.9)
    assert d["stage_rate"] == pytest.approx({"a": 1.0, "b": 0.9, "c": 0.9})
    assert d["num_trials"] == 10


def test_by_group():
    completed = np.array([[1, 1, 1], [0, 0, 0], [1, 1, 0]], bool)
    out = evaluate_by_group(completed, STAGES, ["left", "right", "left"])
    assert set(out) == {"left", "right", "all"}
    assert out["left"].num_trials == 2 and out["left"].sr == pytest.approx(0.5)
    assert out["right"].scr == pytest.approx(0.0)
    assert out["all"].scr == pytest.approx((1 + 0 + 2 / 3) / 3)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="stage names"):
        evaluate(np.zeros((2, 3), bool), ("a", "b"))
    with pytest.raises(ValueError, match="trials, stages"):
        evaluate(np.zeros(3, bool), STAGES)
    with pytest.raises(ValueError, match="no applicable stage"):
        evaluate(np.zeros((1, 3), bool), STAGES, np.zeros((1, 3), bool))
    with pytest.raises(ValueError, match="at least one trial"):
        evaluate(np.zeros((0, 3), bool), STAGES)


def test_trial_plan_protocols():
    from sim.metrics import trial_plan

    assert trial_plan(("front", "left", "right")) == {"front": 5, "left": 5, "right": 5}
    assert trial_plan(("left", "right")) == {"left": 8, "right": 7}
    assert trial_plan(("long_table",)) == {"long_table": 15}
    assert sum(trial_plan(("a", "b", "c", "d"), "paper", 15).values()) == 15
    assert trial_plan(("left", "right"), "wide") == {"left": 100, "right": 100}
    with pytest.raises(ValueError, match="at least 100"):
        trial_plan(("left",), "wide", 30)
    with pytest.raises(ValueError, match="unknown protocol"):
        trial_plan(("left",), "narrow")
