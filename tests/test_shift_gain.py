"""shift_gain: an estimate that follows the target has gain 1, one that reads the robot's pose
has gain 0; the CLI asks a run's own auxiliary head, and refuses a run without one by name."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import shift_gain
from sim.env import MujocoEnv

sys.path.insert(0, str(Path(__file__).parent))
import serving_support as support  # noqa: E402


@pytest.fixture(scope="module")
def env():
    return MujocoEnv("move_pen")


def test_a_target_reader_has_gain_one_and_a_pose_reader_gain_zero(env):
    where = shift_gain.target_slice(env)
    reader = shift_gain.shift_gains(
        env, lambda e: e.privileged_state()[where], frames=1, shift=0.1, progress=False
    )
    assert reader["frames"] == 1 and reader["skipped"] == 0
    for axis in shift_gain.AXES:
        np.testing.assert_allclose(reader["gain"][axis], 1.0, atol=1e-3)
    np.testing.assert_allclose(reader["error_cm"], 0.0, atol=1e-3)
    # reads where the robot stands, as the shortcut does: blind to the target's move
    base = env.index.base_qpos[:2]
    pose = shift_gain.shift_gains(
        env, lambda e: np.array(e.data.qpos[base]), frames=1, shift=0.1, progress=False
    )
    for axis in shift_gain.AXES:
        np.testing.assert_allclose(pose["gain"][axis], 0.0, atol=1e-9)
    assert pose["frames"] == reader["frames"]


def test_a_look_with_the_target_moved_leaves_the_state_as_it_was(env):
    import mujoco

    from sim.body_shift import FreeBodyShift
    from sim.cameras import frame_poses

    env.reset(5, "left")
    for _ in range(10):
        env.step(np.zeros(17, np.float32))
    mover = FreeBodyShift(env.model, "pen")
    pen = env.model.body("pen").id
    state = [np.array(getattr(env.data, f)) for f in ("qpos", "qvel", "act", "qacc")]
    poses, pen_at = frame_poses(env.data), env.data.xpos[pen].copy()
    with mover.moved(env.data, np.array([0.05, -0.03])):
        np.testing.assert_allclose(env.data.xpos[pen] - pen_at, [0.05, -0.03, 0.0], atol=1e-12)
    for old, f in zip(state, ("qpos", "qvel", "act", "qacc")):
        np.testing.assert_array_equal(getattr(env.data, f), old)
    for old, new in zip(poses, frame_poses(env.data)):
        np.testing.assert_array_equal(new, old)
    with pytest.raises(ValueError, match="no body 'ghost'"):
        FreeBodyShift(env.model, "ghost")
    fixed = next(
        env.model.body(b).name for b in range(1, env.model.nbody)
        if env.model.body_jntadr[b] < 0 or env.model.jnt_type[env.model.body_jntadr[b]]
        != mujoco.mjtJoint.mjJNT_FREE
    )  # fmt: skip
    with pytest.raises(ValueError, match="no free joint"):
        FreeBodyShift(env.model, fixed)


def test_cli_asks_the_runs_head_and_refuses_a_run_without_one(tmp_path, capsys):
    tok = support.make_tokenizer(tmp_path / "tok")
    plain = support.write_checkpoint(
        tmp_path / "plain", support.train_config(tokenizer=tok),
        support.random_params(support.MODEL), support.norm_stats(),
    )  # fmt: skip
    assert shift_gain.main(["--checkpoint", str(plain), "--frames", "1", "--no-progress"]) == 1
    assert "no auxiliary position head" in capsys.readouterr().err
    headed = dataclasses.replace(support.MODEL, pano_aux_dim=6, pano_aux_source="views",
                                 pano_aux_weight=1.0)  # fmt: skip
    run = support.write_checkpoint(
        tmp_path / "headed", support.train_config(headed, tokenizer=tok),
        support.random_params(headed), support.norm_stats(),
    )  # fmt: skip
    out = tmp_path / "gain.json"
    argv = ["--checkpoint", str(run), "--frames", "1", "--no-progress", "--out", str(out)]
    assert shift_gain.main(argv) == 0
    report = json.loads(out.read_text())
    assert report["frames"] + report["skipped"] == 1 and report["target"] == "pen"
    assert set(report["gain"]) == {"sideways", "forward"}
    assert all(np.isfinite(report["gain"][a]).all() for a in report["gain"])
    assert "gain 1: the estimate follows the target" in capsys.readouterr().out
    for bad in (["--task", "move_block"], ["--shift", "0.5"], ["--near", "0.8", "0.5"]):
        with pytest.raises(SystemExit) as e:
            shift_gain.parse_args(["--checkpoint", str(run), *bad])
        assert e.value.code == 2
