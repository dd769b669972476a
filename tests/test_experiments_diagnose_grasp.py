"""`experiments.diagnose_grasp`: the policy and the expert replay from the same recorded
layouts, the gripper's approach measured step by step."""

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))
import serving_support as support  # noqa: E402

from data_pipeline import stats  # noqa: E402
from experiments import collect, diagnose_grasp  # noqa: E402


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("diag")
    data = root / "data"
    argv = ["--task", "move_pen", "--episodes", "3", "--out", str(data), "--image-size", "8",
            "--pano-height", "8"]  # fmt: skip
    assert collect.main(argv) == 0
    assert stats.main([str(data)]) == 0
    cfg = support.train_config(tokenizer=support.make_tokenizer(root))
    run = support.write_checkpoint(
        root / "run", cfg, support.random_params(cfg.model), support.norm_stats()
    )
    return data, run


@pytest.mark.slow  # moved out of make test for its 10-minute bound (2026-12-23: 720 s); CI runs it
@pytest.mark.timeout(400)
def test_the_expert_replay_grasps_where_it_was_recorded(setup, tmp_path, capsys):
    data, run = setup
    out = tmp_path / "d"
    argv = ["--checkpoint", str(run), "--layouts-from", str(data), "--task", "move_pen",
            "--per-setting", "1", "--out", str(out)]  # fmt: skip
    assert diagnose_grasp.main(argv) == 0
    result = json.loads((out / "diagnose.json").read_text())
    assert result["body"] == "pen" and result["grasp_stage"] == "grasp_pen"
    assert sorted(t["setting"] for t in result["trials"]) == ["front", "left", "right"]
    for t in result["trials"]:
        e = t["expert"]
        # The expert's recorded actions, replayed, grasp: the stage is credited, the gripper
        # closes within a few centimetres of the pen, with the pen ahead of the right arm.
        assert e["stages"][1] == 1 and e["close_step"] > 0
        assert e["close_dist"] < 0.04 and e["min_dist_xy"] < 0.01
        x, y = e["close_body_in_base"]
        assert 0.45 < x < 0.6 and -0.25 < y < -0.05
        assert set(t["policy"]) >= {"stages", "min_dist", "close_step", "close_body_in_base"}
    assert (out / "grasp_probe.png").stat().st_size > 0
    assert "| grasp_pen |" in capsys.readouterr().out
    summary = result["summary"]
    assert summary["grasped"]["trials"] + summary["missed"]["trials"] == 3


def _trial(grasped: bool, policy_at_close, expert_at_close=(0.52, -0.15)):
    def side(stages, at):
        return {"stages": stages, "close_step": -1 if at is None else 10,
                "close_body_in_base": [0.0, 0.0] if at is None else list(at)}  # fmt: skip

    return {
        "setting": "front",
        "policy": side([1, int(grasped), 0], policy_at_close),
        "expert": side([1, 1, 1], expert_at_close),
    }


def test_the_summary_separates_the_grasped_from_the_missed_closes():
    """Offsets in cm from the expert's close, per group; a trial whose policy never closed
    counts in its group but has no offset."""
    result = {
        "task": "move_pen",
        "grasp_stage": "grasp_pen",
        "trials": [
            _trial(True, (0.52, -0.14)),  # 1 cm aside
            _trial(True, (0.54, -0.15)),  # 2 cm ahead
            _trial(False, (0.46, -0.15)),  # 6 cm short
            _trial(False, None),  # never closed
        ],
    }
    s = diagnose_grasp.offset_summary(result)
    assert s["grasped"]["trials"] == 2 and s["grasped"]["closed"] == 2
    assert s["grasped"]["offset_cm_median"] == pytest.approx(1.5)
    assert s["missed"]["trials"] == 2 and s["missed"]["closed"] == 1
    assert s["missed"]["offset_cm_median"] == pytest.approx(6.0)
    assert s["missed"]["offset_x_cm_median"] == pytest.approx(-6.0)
    none = diagnose_grasp.offset_summary({**result, "trials": result["trials"][:2]})
    assert none["missed"] == {"trials": 0, "closed": 0, "offset_cm_median": None,
                              "offset_cm_p90": None, "offset_x_cm_median": None}  # fmt: skip
    assert "missed: 0 trials" in diagnose_grasp.summary_lines(none)


def test_bad_input_is_one_line(setup, tmp_path, capsys):
    data, run = setup
    base = ["--checkpoint", str(run), "--layouts-from", str(data), "--task", "move_pen",
            "--out", str(tmp_path / "d")]  # fmt: skip
    assert diagnose_grasp.main([*base, "--body", "nope", "--per-setting", "1"]) == 2
    err = capsys.readouterr().err
    assert "'nope'" in err and "pen_holder" in err
    assert diagnose_grasp.main([*base, "--per-setting", "2"]) == 2
    assert "2 move_pen episodes wanted per setting" in capsys.readouterr().err
    assert not (tmp_path / "d" / "diagnose.json").exists()
