"""LeRobot export → import round trips without the lerobot package (v3.0 and v2.1 layouts)."""

import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from data_pipeline import Dataset, DatasetWriter, EpisodeError
from data_pipeline.lerobot_io import (
    LeRobotFormatError,
    LeRobotMapping,
    export_lerobot,
    import_lerobot,
)
from data_pipeline.synthetic import synthetic_episode
from panovla_jax import embodiment


@pytest.fixture(scope="module")
def ours(tmp_path_factory):
    rng = np.random.default_rng(4)
    root = tmp_path_factory.mktemp("lr") / "ds"
    eps = [
        synthetic_episode(rng, num_frames=n, task=t)
        for n, t in ((20, "move_pen"), (13, "wipe_table"), (17, "open_curtain"))
    ]
    eps[1].timestamp = eps[1].timestamp + 0.0013 * np.arange(13)  # jittered clock, kept exactly
    with DatasetWriter(root, image_format="png") as w:
        for ep in eps:
            w.add_episode(ep)
    return root, eps


def _assert_same(back: Dataset, eps, image_tol=6.0):
    assert back.num_episodes == len(eps)
    for e, ep in enumerate(eps):
        got = back.episode(e)
        for field in ("state", "action", "timestamp"):
            assert np.array_equal(getattr(got, field), getattr(ep, field)), (e, field)
        assert (got.instruction, got.task, got.spatial_setting) == (
            ep.instruction,
            ep.task,
            ep.spatial_setting,
        )
        assert got.stages == ep.stages and got.stage_frames == ep.stage_frames
        for cam in embodiment.LOCAL_CAMERAS:
            assert got.images[cam].shape == ep.images[cam].shape
            err = np.abs(got.images[cam].astype(float) - ep.images[cam]).mean()
            assert err < image_tol, (e, cam, err)
        assert np.abs(got.pano.astype(float) - ep.pano).mean() < image_tol


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_export_then_import_round_trip(ours, tmp_path, version):
    root, eps = ours
    out = export_lerobot(
        root, tmp_path / "lr", codebase_version=version, max_frames_per_file=35, progress=False
    )
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == version and info["fps"] == 25
    assert info["total_frames"] == 50 and info["total_episodes"] == 3
    if version == "v3.0":
        # Episodes share files: 20 + 13 frames in file 0, the third episode rolls to file 1.
        assert sorted(p.name for p in (out / "data/chunk-000").iterdir()) == [
            "file-000.parquet",
            "file-001.parquet",
        ]
        table = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
        assert table[1]["videos/observation.images.front/from_timestamp"] == pytest.approx(20 / 25)
    else:
        assert (out / "videos/chunk-000/observation.images.pano/episode_000002.mp4").is_file()
    import_lerobot(out, tmp_path / "back", progress=False)
    _assert_same(Dataset(tmp_path / "back"), eps)


def test_import_appends_and_selects_episodes(ours, tmp_path):
    root, eps = ours
    out = export_lerobot(root, tmp_path / "lr", progress=False)
    with DatasetWriter(tmp_path / "back") as w:
        w.add_episode(eps[0])
    assert import_lerobot(out, tmp_path / "back", episodes=[2, 1], append=True, progress=False) == [
        1,
        2,
    ]
    back = Dataset(tmp_path / "back")
    assert np.array_equal(back.episode(1).action, eps[2].action)
    assert np.array_equal(back.episode(2).state, eps[1].state)


def test_custom_mapping_image_features_and_wider_vectors(ours, tmp_path):
    """A foreign layout: one camera stored as parquet images, a 20-D state in another order."""
    root, eps = ours
    out = export_lerobot(root, tmp_path / "lr", progress=False)
    info = json.loads((out / "meta/info.json").read_text())
    perm = np.random.default_rng(0).permutation(20)  # our dim i sits at column where(perm == i)
    info["features"]["observation.images.cam_high"] = {
        "dtype": "image",
        "shape": [32, 32, 3],
        "names": None,
    }
    info["features"]["observation.joints"] = {"dtype": "float32", "shape": [20], "names": None}
    (out / "meta/info.json").write_text(json.dumps(info))
    start = 0
    for path in sorted((out / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        cells, wide = [], []
        for e, t in zip(
            table.column("episode_index").to_pylist(), table.column("frame_index").to_pylist()
        ):
            img = cv2.cvtColor(eps[e].images["front"][t], cv2.COLOR_RGB2BGR)
            cells.append({"bytes": cv2.imencode(".png", img)[1].tobytes(), "path": None})
            row = np.zeros(20, np.float32)
            row[:17] = eps[e].state[t]
            wide.append(row[perm])
            start += 1
        table = table.append_column("observation.images.cam_high", pa.array(cells))
        flat = pa.array(np.stack(wide).ravel())
        table = table.append_column(
            "observation.joints", pa.FixedSizeListArray.from_arrays(flat, 20)
        )
        pq.write_table(table, path)
    inverse = tuple(int(np.where(perm == i)[0][0]) for i in range(17))
    mapping = LeRobotMapping(
        cameras={"front": "observation.images.cam_high"},
        state="observation.joints",
        state_indices=inverse,
        task="imported",
    )
    import_lerobot(out, tmp_path / "back", mapping=mapping, image_format="png", progress=False)
    back = Dataset(tmp_path / "back")
    assert back.cameras == ("front",)
    got = back.episode(0)
    assert np.array_equal(got.images["front"], eps[0].images["front"])  # PNG: lossless
    assert np.array_equal(got.state, eps[0].state)
    assert got.task == "imported"


def test_missing_key_and_bad_layouts_are_clear_errors(ours, tmp_path):
    root, _ = ours
    out = export_lerobot(root, tmp_path / "lr", progress=False)
    with pytest.raises(
        LeRobotFormatError,
        match=r"info.json: feature 'observation.images.top' \(mapped to camera 'front'\) not found",
    ):
        import_lerobot(
            out, tmp_path / "a", mapping=LeRobotMapping(cameras={"front": "observation.images.top"})
        )
    with pytest.raises(
        LeRobotFormatError, match=r"'observation.images.pano' is 1536-D; map 17 dims"
    ):
        import_lerobot(out, tmp_path / "b", mapping=LeRobotMapping(state="observation.images.pano"))
    with pytest.raises(ValueError, match="unknown cameras"):
        LeRobotMapping(cameras={"top": "observation.images.top"})
    info = json.loads((out / "meta/info.json").read_text())
    info["fps"] = 30
    (out / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match="fps 30.*25 Hz"):
        import_lerobot(out, tmp_path / "c")
    with pytest.raises(LeRobotFormatError, match="is .* a LeRobot dataset"):
        import_lerobot(tmp_path / "nothing", tmp_path / "d")


def _without_pano(out):
    """A LeRobot dataset as most are: no 360° camera feature, no panorama videos."""
    import shutil

    info = json.loads((out / "meta/info.json").read_text())
    del info["features"]["observation.images.pano"]
    (out / "meta/info.json").write_text(json.dumps(info))
    shutil.rmtree(out / "videos/observation.images.pano")
    return out


def test_import_without_a_panorama_masks_it_and_only_pi05_may_train(ours, tmp_path):
    from data_pipeline.loader import FrameSource, require_panorama
    from data_pipeline.manifest import DatasetError
    from data_pipeline.transforms import InputTransform, NormStats

    root, eps = ours
    out = _without_pano(export_lerobot(root, tmp_path / "lr", progress=False))
    import_lerobot(out, tmp_path / "back", progress=False)
    back = Dataset(tmp_path / "back")
    assert not back.has_pano and back.num_episodes == 3
    ep = back.episode(1)
    assert not ep.has_pano and ep.pano.shape == (13, 16, 32, 3) and not ep.pano.any()
    np.testing.assert_array_equal(ep.state, eps[1].state)
    with pytest.raises(DatasetError, match=r"back: has no 360° panorama .* 'panovla' needs it"):
        require_panorama(back, "panovla")
    for method in ("pi05_pano", "pi05_stacked_pano", "panovla_siglip"):
        with pytest.raises(DatasetError, match=method):
            require_panorama(back, method)
    require_panorama(back, "pi05")
    # The model sees the panorama masked out, as a missing camera.
    raw = FrameSource(back.root, action_horizon=4)[5]
    assert raw["pano_mask"] is False
    d = embodiment.STATE_DIM
    one = NormStats(np.zeros(d), np.ones(d), -np.ones(d), np.ones(d))
    stats = {"state": one, "actions": one}
    t = InputTransform(norm_stats=stats, image_size=(16, 16), pano_size=(8, 16),
                       model_action_dim=32, tokenizer=None, augment=None)  # fmt: skip
    obs = t(raw)["observation"]
    assert obs["pano_mask"] == np.False_ and np.all(obs["pano"] == -1.0)
    # Mixing episodes with and without a panorama in one dataset is refused.
    with pytest.raises(EpisodeError, match="episode 3, field 'has_pano': the episode has a pano"):
        with DatasetWriter(tmp_path / "back", append=True) as w:
            w.add_episode(eps[0])
    # An explicitly named panorama key that is absent stays an error.
    with pytest.raises(LeRobotFormatError, match=r"'observation.images.top360' \(mapped to pano\)"):
        import_lerobot(
            out, tmp_path / "x", mapping=LeRobotMapping(pano="observation.images.top360")
        )
    # And a dataset without a panorama exports without one.
    again = export_lerobot(tmp_path / "back", tmp_path / "again", progress=False)
    info = json.loads((again / "meta/info.json").read_text())
    assert "observation.images.pano" not in info["features"]


def test_export_stats_cover_images_and_indices(ours, tmp_path):
    root, eps = ours
    out = export_lerobot(root, tmp_path / "lr", progress=False)
    stats = json.loads((out / "meta/stats.json").read_text())
    for cam in (*embodiment.LOCAL_CAMERAS, "pano"):
        st = stats[f"observation.images.{cam}"]
        assert np.shape(st["mean"]) == (3, 1, 1) and st["count"] == [50]
        assert 0.0 <= np.min(st["min"]) <= np.max(st["max"]) <= 1.0
    front = np.concatenate([e.images["front"] for e in eps])[:, ::4, ::4] / 255.0
    np.testing.assert_allclose(
        np.ravel(stats["observation.images.front"]["mean"]), front.reshape(-1, 3).mean(0), atol=1e-9
    )
    assert stats["index"]["min"] == [0] and stats["index"]["max"] == [49]
    assert stats["episode_index"]["max"] == [2] and stats["frame_index"]["max"] == [19]
    assert stats["timestamp"]["max"] == [pytest.approx(19 / 25)]
    assert stats["task_index"]["count"] == [50]
    all_state = np.concatenate([e.state for e in eps]).astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], all_state.mean(0), atol=1e-9)
    np.testing.assert_allclose(stats["observation.state"]["std"], all_state.std(0), atol=1e-6)
