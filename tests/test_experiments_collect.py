"""``experiments.collect`` killed (SIGKILL) mid-run keeps every episode it finished; rerunning
into the same directory is refused with one line, and ``--append`` adds to it. Plain MuJoCo,
tiny renders; the expert is cut short so every attempt is a failure kept in --failures-out."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from data_pipeline.manifest import MANIFEST_NAME, read_manifest
from data_pipeline.reader import Dataset

REPO = Path(__file__).parent.parent
ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONUNBUFFERED": "1"}
# 16 control steps per attempt: the expert never finishes, so each attempt is a failure.
FLAGS = ["--task", "move_pen", "--image-size", "8", "--pano-height", "8", "--max-steps", "16"]


def _collect(tmp_path, *extra) -> list[str]:
    return [sys.executable, "-m", "experiments.collect", *FLAGS, "--out", str(tmp_path / "ok"),
            "--failures-out", str(tmp_path / "failed"), *extra]  # fmt: skip


def _episodes(root: Path) -> int:
    try:
        return read_manifest(root)["num_episodes"] if (root / MANIFEST_NAME).exists() else 0
    except Exception:  # noqa: BLE001 - the manifest is replaced atomically; retry
        return 0


@pytest.mark.slow  # moved out of make test for its 10-minute bound (2026-12-23: 720 s); CI runs it
def test_killed_collect_keeps_finished_episodes_and_reruns_refuse_or_append(tmp_path):
    proc = subprocess.Popen(
        _collect(tmp_path, "--episodes", "200"), cwd=REPO, env=ENV,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while _episodes(tmp_path / "failed") < 3:
            assert proc.poll() is None, "collect ended before it was killed"
            assert time.monotonic() < deadline, "collect wrote no episodes"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    failed = Dataset(tmp_path / "failed")
    kept = failed.num_episodes
    assert kept >= 3
    for i in range(kept):  # every listed episode reads back whole
        ep = failed.episode(i)
        assert ep.state.shape[0] == ep.action.shape[0] > 0 and np.isfinite(ep.state).all()
    failed.close()

    # A plain rerun into the same directories is one line and exit 1; nothing is touched.
    before = (tmp_path / "failed" / MANIFEST_NAME).read_bytes()
    rerun = subprocess.run(
        _collect(tmp_path, "--episodes", "1"), cwd=REPO, env=ENV, capture_output=True, text=True,
        timeout=240,
    )  # fmt: skip
    assert rerun.returncode == 1, rerun.stderr
    err = rerun.stderr.strip().splitlines()
    assert err[-1].startswith("error: ") and "already holds a dataset" in err[-1]
    assert "Traceback" not in rerun.stderr
    assert (tmp_path / "failed" / MANIFEST_NAME).read_bytes() == before

    # --append resumes: the killed run's episodes stay, one more is added.
    appended = subprocess.run(
        _collect(tmp_path, "--episodes", "1", "--append"), cwd=REPO, env=ENV,
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert appended.returncode == 0, appended.stderr
    assert Dataset(tmp_path / "failed").num_episodes == kept + 1


def test_an_out_path_that_is_a_file_is_one_line(tmp_path):
    (tmp_path / "ok").write_text("not a dataset")
    proc = subprocess.run(
        _collect(tmp_path, "--episodes", "1"), cwd=REPO, env=ENV, capture_output=True, text=True,
        timeout=240,
    )  # fmt: skip
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and "Traceback" not in proc.stderr


def test_collect_can_keep_the_raw_dual_fisheye_pair(tmp_path):
    from experiments import collect
    from sim.render import fisheye_size_for

    out = tmp_path / "data"
    argv = ["--task", "move_pen", "--episodes", "1", "--out", str(out), "--image-size", "8",
            "--pano-height", "8", "--keep-fisheye"]  # fmt: skip
    assert collect.main(argv) == 0
    ep = Dataset(out).episode(0)
    s = fisheye_size_for(8)
    assert ep.extras["pano_fisheye"].shape == (ep.num_frames, 2, s, s, 3)
    assert ep.extras["pano_fisheye"].dtype == np.uint8 and ep.extras["pano_fisheye"].any()
    with pytest.raises(SystemExit):
        collect.main([*argv[:-1], "--keep-fisheye", "--pano-source", "direct"])


def test_shift_target_moves_only_the_shown_pen_before_its_grasp():
    import jax

    from experiments import collect

    key = jax.random.key(3)
    plain = collect.Collector("move_pen", image_size=8, pano_height=8)
    shifted = collect.Collector("move_pen", image_size=8, pano_height=8, shift_target=0.1)
    a, b = plain.attempt(key, "front"), shifted.attempt(key, "front")
    # The episode itself is the real one: same states, actions and stages.
    assert a["success"] and b["success"]
    np.testing.assert_array_equal(a["states"], b["states"])
    np.testing.assert_array_equal(a["actions"], b["actions"])
    np.testing.assert_array_equal(a["stage_frames"], b["stage_frames"])
    grasp = int(a["stage_frames"][list(plain.task.stages).index("grasp_pen")])
    pen_a = np.stack([p[:3] for _, p in a["frames"]])  # the pen's position, base frame
    pen_b = np.stack([p[:3] for _, p in b["frames"]])
    moved = np.linalg.norm(pen_b[:, :2] - pen_a[:, :2], axis=1)
    assert (moved[:grasp] > 0).all() and moved[:grasp].max() <= 0.1 * np.sqrt(2) + 1e-5
    # The physics is never touched: from the grasp on, and everywhere but the pen's x and y,
    # the frames are the plain episode's bit for bit.
    np.testing.assert_array_equal(pen_b[grasp:], pen_a[grasp:])
    np.testing.assert_array_equal(pen_b[:, 2], pen_a[:, 2])  # heights stay the table's
    np.testing.assert_array_equal(  # the holder is where it is
        np.stack([p[3:] for _, p in b["frames"]]), np.stack([p[3:] for _, p in a["frames"]])
    )
    model = plain.env.model
    pen_geoms = np.flatnonzero(model.geom_bodyid == model.body("pen").id)
    poses_a, poses_b = a["frames"][0][0], b["frames"][0][0]
    # the renderer is shown the pen elsewhere, as far as its position moved, and nothing else
    shown = poses_b.geom_xpos[pen_geoms] - poses_a.geom_xpos[pen_geoms]  # [g, 3] world
    np.testing.assert_allclose(shown, np.broadcast_to(shown[0], shown.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(shown[0]), moved[0], atol=1e-5)
    assert moved[0] > 0
    others = np.setdiff1d(np.arange(model.ngeom), pen_geoms)
    np.testing.assert_array_equal(poses_b.geom_xpos[others], poses_a.geom_xpos[others])
    np.testing.assert_array_equal(poses_b.cam_xpos, poses_a.cam_xpos)
    with pytest.raises(SystemExit):
        collect.parse_args(["--task", "move_block", "--episodes", "1", "--out", "x",
                            "--shift-target", "0.1"])  # fmt: skip


def test_workers_write_the_same_dataset_as_one_process(tmp_path):
    from experiments import collect

    def run(name, workers):
        root = tmp_path / name
        argv = [*FLAGS, "--episodes", "3", "--out", str(root / "ok"),
                "--failures-out", str(root / "failed"), "--workers", str(workers)]  # fmt: skip
        assert collect.main(argv) == 0
        return Dataset(root / "failed")

    one, two = run("one", 1), run("two", 2)
    assert one.num_episodes == two.num_episodes == 3
    for i in range(3):
        a, b = one.episode(i), two.episode(i)
        assert a.spatial_setting == b.spatial_setting
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.pano, b.pano)
        for cam, img in a.images.items():
            np.testing.assert_array_equal(img, b.images[cam])
    with pytest.raises(SystemExit):
        collect.main([*FLAGS, "--episodes", "1", "--out", str(tmp_path / "x"), "--workers", "0"])
