"""Our LeRobot export, read by the real ``lerobot`` package (run by ``make test-lerobot``).

Skipped where lerobot is not installed (the main venv keeps lerobot and torch out).
"""

import numpy as np
import pytest

lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")

from data_pipeline import Dataset, DatasetWriter  # noqa: E402
from data_pipeline.lerobot_io import export_lerobot, import_lerobot, video_key  # noqa: E402
from data_pipeline.synthetic import synthetic_episode  # noqa: E402
from panovla_jax import embodiment  # noqa: E402

LENGTHS = (20, 13, 17)


@pytest.fixture(scope="module")
def ours(tmp_path_factory):
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("ours") / "ds"
    eps = [synthetic_episode(rng, num_frames=n) for n in LENGTHS]
    with DatasetWriter(root, image_format="png") as w:
        for ep in eps:
            w.add_episode(ep)
    return root, eps


def _check_lerobot_view(ds, eps):
    assert ds.num_episodes == len(eps) and len(ds) == sum(LENGTHS)
    assert ds.fps == embodiment.CONTROL_HZ
    start = 0
    for e, ep in enumerate(eps):
        for t in (0, ep.num_frames - 1):
            item = ds[start + t]
            assert int(item["episode_index"]) == e and int(item["frame_index"]) == t
            assert np.array_equal(item["observation.state"].numpy(), ep.state[t])
            assert np.array_equal(item["action"].numpy(), ep.action[t])
            assert item["task"] == ep.instruction
            for cam in embodiment.LOCAL_CAMERAS:
                img = item[video_key(cam)].numpy()  # [3, h, w] float in [0, 1]
                assert img.shape == (3, 32, 32)
                err = np.abs(img.transpose(1, 2, 0) * 255 - ep.images[cam][t].astype(np.float32))
                assert err.mean() < 8.0, (cam, err.mean())
            pano = item[video_key("pano")].numpy()
            assert pano.shape == (3, 16, 32)
        start += ep.num_frames


def test_lerobot_loads_our_v30_export_and_we_read_it_back(ours, tmp_path):
    root, eps = ours
    out = export_lerobot(
        root, tmp_path / "lerobot" / "panovla" / "demo", max_frames_per_file=35, progress=False
    )
    ds = lerobot_dataset.LeRobotDataset("panovla/demo", root=out, video_backend="pyav")
    _check_lerobot_view(ds, eps)
    # And the same files come back into our shards.
    import_lerobot(out, tmp_path / "back", progress=False)
    back = Dataset(tmp_path / "back")
    for e, ep in enumerate(eps):
        got = back.episode(e)
        assert np.array_equal(got.state, ep.state) and np.array_equal(got.action, ep.action)
        assert got.stages == ep.stages and got.task == ep.task


def test_lerobot_converts_our_v21_export_to_v30_and_loads_it(ours, tmp_path):
    from lerobot.datasets.v30.convert_dataset_v21_to_v30 import convert_dataset

    root, eps = ours
    parent = tmp_path / "hub"
    export_lerobot(root, parent / "panovla" / "old", codebase_version="v2.1", progress=False)
    convert_dataset("panovla/old", root=parent, push_to_hub=False)
    ds = lerobot_dataset.LeRobotDataset(
        "panovla/old", root=parent / "panovla" / "old", video_backend="pyav"
    )
    _check_lerobot_view(ds, eps)
    # lerobot's own v3.0 files (concatenated videos, its episode table) import into our shards.
    import_lerobot(parent / "panovla" / "old", tmp_path / "back", progress=False)
    back = Dataset(tmp_path / "back")
    assert back.num_episodes == len(eps)
    assert np.array_equal(back.episode(2).action, eps[2].action)
