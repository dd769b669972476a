"""Replaying synthetic recordings into the simulated robot, and recording episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from data_pipeline.reader import Dataset
from data_pipeline.schema import Episode
from data_pipeline.writer import DatasetWriter
from experiments import retarget as replay_cli
from panovla_jax import embodiment
from panovla_jax.teleop import synthetic
from panovla_jax.teleop.base_modes import MODE_ORDER
from panovla_jax.teleop.controller import EpisodeRecorder

TRACKING_TOLERANCE_M = 0.03  # median gripper-to-target distance the replay must achieve


@pytest.fixture(scope="module")
def walk_reach():
    rec = synthetic.generate(
        "calibrate+ready+walk+reach+grasp+ready+release+turn_left+sidestep_left+stand",
        seed=7,
        noise=0.002,
    )
    return rec, replay_cli.replay(rec)


def test_grippers_track_the_scaled_hand_targets(walk_reach):
    _, log = walk_reach
    err = replay_cli.tracking_error(log)
    assert err.shape[0] > 200  # most of the replay is judged
    assert np.median(err) < TRACKING_TOLERANCE_M
    assert np.percentile(err, 90) < 2 * TRACKING_TOLERANCE_M


def test_replay_follows_the_operator_and_the_triggers(walk_reach):
    rec, log = walk_reach
    seg = {name: (a, b) for name, a, b in rec.meta["segments"]}
    # Walk 1.2 m forward (+x), turn left 90° (now facing +y), side-step 0.5 m to the new left
    # (−x): the base follows, in the episode's start frame.
    final = log.state[-1, embodiment.STATE.base]
    np.testing.assert_allclose(final, [0.7, 0.0, np.pi / 2], atol=0.05)
    # Grippers close while the triggers are pulled and open after release.
    grip = log.action[:, embodiment.ACTION.gripper]
    at = lambda t: int(np.argmin(np.abs(log.time - t)))  # noqa: E731
    assert grip[at(seg["grasp"][1])].tolist() == [1.0, 1.0]
    assert grip[at(seg["release"][1] + 0.2)].tolist() == [0.0, 0.0]
    # Turning in place ran in spin mode, the side step in crab mode.
    modes = [MODE_ORDER[m].value for m in log.mode]
    assert modes[at(np.mean(seg["turn_left"]))] == "spin"
    assert modes[at(np.mean(seg["sidestep_left"]))] == "crab"


def test_dropout_during_replay_holds_and_recovers(walk_reach):
    rec, _ = walk_reach
    faults = [synthetic.Fault("dropout", 5.0, 0.3, device="left_controller")]
    bad = synthetic.generate(rec.meta["script"], seed=7, noise=0.002, faults=faults)
    log = replay_cli.replay(bad)
    hold = (log.time > 5.05) & (log.time < 5.3)
    assert not log.operating[hold].any()
    np.testing.assert_array_equal(log.action[hold][:, embodiment.ACTION.base], 0.0)
    assert log.operating[log.time > 6.0].all()
    assert np.median(replay_cli.tracking_error(log)) < TRACKING_TOLERANCE_M


class _Camera:
    """A camera source whose images encode the frame they were taken at (checks alignment)."""

    def __init__(self):
        self.k = 0

    def capture(self, data):
        del data
        self.k += 1
        value = self.k % 256
        images = {c: np.full((8, 12, 3), value, np.uint8) for c in embodiment.LOCAL_CAMERAS}
        return images, np.full((6, 12, 3), value, np.uint8)


def test_recorder_writes_the_episode_through_the_data_pipeline(tmp_path):
    rec = synthetic.generate("calibrate+ready+reach+grasp+stand", seed=8)
    with DatasetWriter(tmp_path / "ds", image_format="png") as writer:
        recorder = EpisodeRecorder(writer, Episode)
        recorder.start(instruction="reach and grasp", task="teleop_test", spatial_setting="front")
        log = replay_cli.replay(rec, recorder=recorder, cameras=_Camera())
        n = recorder.num_frames
        assert recorder.finish() == 0
    ds = Dataset(tmp_path / "ds")
    ep = ds.episode(0)
    first = int(np.argmax(log.operating))
    assert ep.num_frames == n == len(log.time) - first
    np.testing.assert_allclose(ep.action, log.action[first:], atol=1e-6)
    # State recorded is the one the action was computed from (before the action ran).
    np.testing.assert_allclose(ep.state[1:], log.state[first:-1], atol=1e-6)
    np.testing.assert_allclose(ep.timestamp, log.time[first:] - log.time[first], atol=1e-9)
    frame_values = ep.images["front"][:, 0, 0, 0]
    np.testing.assert_array_equal(frame_values, (np.arange(n) + 1) % 256)
    assert ep.pano.shape == (n, 6, 12, 3)
    np.testing.assert_array_equal(ep.extras["teleop_operating"].reshape(-1), log.operating[first:])
    assert ep.instruction == "reach and grasp"
    assert ep.action[:, embodiment.ACTION.gripper].max() == 1.0


def test_recorder_rejects_misuse():
    recorder = EpisodeRecorder(sink=None, make_episode=dict)
    with pytest.raises(RuntimeError, match="before start"):
        recorder.append(None, np.zeros(17), {}, np.zeros((2, 4, 3)))
    with pytest.raises(ValueError, match="unknown camera"):
        EpisodeRecorder(sink=None, make_episode=dict, cameras=("front", "top"))


def test_cli_generates_replays_and_writes_views(tmp_path):
    tracks = tmp_path / "tracks.jsonl.gz"
    rc = replay_cli.main(
        [
            "--input",
            str(tracks),
            "--out",
            str(tmp_path / "out"),
            "--generate",
            "calibrate+ready+reach+stand",
            "--no-record",
            "--video",
            "--video-stride",
            "15",
        ]
    )
    assert rc == 0 and tracks.is_file()
    summary = json.loads((tmp_path / "out" / "replay_summary.json").read_text())
    assert summary["tracking_error_m"]["median"] < TRACKING_TOLERANCE_M
    assert summary["operating_cycles"] > 50
    for name in ("replay.png", "replay.mp4"):
        assert (tmp_path / "out" / name).stat().st_size > 10_000
    assert replay_cli.main(["--input", str(tmp_path / "none.jsonl"), "--out", str(tmp_path)]) == 2
    bad = ["--input", str(tracks), "--out", str(tmp_path), "--generate", "moonwalk"]
    assert replay_cli.main(bad) == 2
