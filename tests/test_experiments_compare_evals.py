"""experiments.compare_evals: pooled rows equal one evaluation of all their trials."""

import json

import numpy as np
import pytest

from experiments import compare_evals
from sim import metrics

STAGES = ("approach_pen", "grasp_pen", "place_pen")


def _trials(rng, n):
    """[n, 3] in-order stage outcomes (a stage is only done after the one before) and settings."""
    reached = rng.integers(0, 4, n)
    completed = np.arange(3)[None, :] < reached[:, None]
    settings = np.array(["front", "left", "right"])[np.arange(n) % 3]
    return completed, settings


def _write(path, run, completed, settings, task="move_pen"):
    """A results.json as experiments.evaluate writes it, for one checkpoint."""
    by = metrics.evaluate_by_group(completed, STAGES, settings)
    entry = {
        "checkpoint": f"/somewhere/{run}",
        "method": "pi05",
        "task": task,
        "overall": by.pop("all").to_dict(),
        "settings": {s: r.to_dict() for s, r in by.items()},
    }
    path.mkdir(parents=True)
    (path / "results.json").write_text(json.dumps([entry]))


def test_pooled_runs_and_seeds_equal_one_evaluation_of_all_trials(tmp_path, capsys):
    rng = np.random.default_rng(0)
    parts = [_trials(rng, n) for n in (45, 45, 30)]
    _write(tmp_path / "a" / "eval_s0", "a", *parts[0])
    _write(tmp_path / "a" / "eval_s1", "a", *parts[1])
    _write(tmp_path / "b" / "eval_s0", "b", *parts[2])
    out = tmp_path / "cmp"
    argv = [f"m={tmp_path / 'a'},{tmp_path / 'b' / 'eval_s0' / 'results.json'}", "--out", str(out)]
    assert compare_evals.main(argv + ["--no-plot"]) == 0
    pooled = json.loads((out / "compare.json").read_text())["m"]
    completed = np.concatenate([p[0] for p in parts])
    settings = np.concatenate([p[1] for p in parts])
    whole = metrics.evaluate_by_group(completed, STAGES, settings)
    assert pooled["trials"] == 120 and pooled["runs"] == ["a", "b"]
    assert pooled["sr"] == pytest.approx(whole["all"].sr)
    assert pooled["scr"] == pytest.approx(whole["all"].scr)
    assert pooled["sr_ci"] == pytest.approx(list(whole["all"].sr_ci))
    for i, k in enumerate(STAGES):
        assert pooled["cumulative"][k] == round(whole["all"].cumulative[i] * 120)
    for s in ("front", "left", "right"):
        assert pooled["settings"][s]["sr"] == pytest.approx(whole[s].sr)
    assert "| m | a, b | 120 |" in capsys.readouterr().out


def test_offline_turn_figures_join_their_runs(tmp_path):
    rng = np.random.default_rng(1)
    _write(tmp_path / "r1", "r1", *_trials(rng, 30))
    offline = tmp_path / "offline.json"
    side = {"first_turn_queries": 10, "first_turn_agreement": 0.7}
    offline.write_text(json.dumps([{
        "checkpoint": "/elsewhere/r1",
        "panorama_swap": {"pairs": 10, "flip_rate": 0.9},
        "settings": {"front": {"first_turn_queries": 0, "first_turn_agreement": None},
                     "left": side, "right": dict(side, first_turn_agreement=0.5)},
    }]))  # fmt: skip
    out = tmp_path / "cmp"
    argv = [f"x={tmp_path / 'r1'}", "--out", str(out), "--offline", str(offline), "--no-plot"]
    assert compare_evals.main(argv) == 0
    md = (out / "compare.md").read_text()
    assert "12/20 = 60.0%" in md and "9/10 = 90.0%" in md


def test_bad_input_is_one_line_naming_the_file(tmp_path, capsys):
    rng = np.random.default_rng(2)
    _write(tmp_path / "pen", "pen", *_trials(rng, 9))
    _write(tmp_path / "block", "block", *_trials(rng, 9), task="move_block")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "results.json").write_text("{not json")
    cases = [
        ([f"a={tmp_path / 'nothing'}"], "nothing: no results.json there"),
        ([f"a={tmp_path / 'bad'}"], "results.json: not a readable results file"),
        ([f"a={tmp_path / 'pen'},{tmp_path / 'block'}"], "several tasks"),
        ([f"a={tmp_path / 'pen'}", f"b={tmp_path / 'block'}"], "labels are of several tasks"),
        ([str(tmp_path / "pen")], "not of the form LABEL=PATH"),
    ]
    for runs, message in cases:
        assert compare_evals.main(runs + ["--out", str(tmp_path / "o"), "--no-plot"]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()  # nothing written for refused input
