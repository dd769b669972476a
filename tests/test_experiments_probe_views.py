"""`experiments.probe_views`: the local-view localisation probe learns a visible target, reports
its error against the mean predictor, and refuses bad input by name."""

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import expert_episodes  # noqa: E402

from experiments import probe_views  # noqa: E402


def _dots(n, rng):
    """[n, 28, 28, 3] dark images with one bright 3×3 dot; its centre in [-1, 1]² as the target."""
    images = np.full((n, 28, 28, 3), -0.8, np.float32)
    centres = rng.integers(2, 26, size=(n, 2))
    for img, (r, c) in zip(images, centres):
        img[r - 1 : r + 2, c - 1 : c + 2] = 0.9
    return images, (centres / 13.5 - 1.0).astype(np.float32)


@pytest.mark.slow  # a 400-step learning run (16 s): make test-slow and CI
def test_the_probe_locates_a_visible_dot_far_better_than_the_mean():
    rng = np.random.default_rng(0)
    x, y = _dots(768, rng)
    hx, hy = _dots(128, rng)
    predict, _ = probe_views.train_probe(x, y, variant="tiny/14", steps=400, batch=64, lr=3e-3,
                                      seed=0)  # fmt: skip
    pred = predict(hx)
    assert pred.shape == hy.shape
    result = probe_views.errors(pred, hy, ("dot",), ["all"] * len(hy), near=0.5,
                                baseline=y.mean(0))  # fmt: skip
    dot = result["dot"]
    # The mean predictor's error is about 0.8 of the [-1, 1] square; a probe that sees the dot
    # gets well under half of that on images it never trained on.
    assert dot["baseline_rmse_cm"] > 60.0
    assert dot["rmse_cm"] < 0.5 * dot["baseline_rmse_cm"]
    assert dot["frames"] == len(hy)


def test_area_resize_averages_blocks():
    img = np.arange(4 * 4 * 3, dtype=np.uint8).reshape(1, 4, 4, 3)
    out = probe_views.area_resize(img, 2)
    assert out.shape == (1, 2, 2, 3)
    np.testing.assert_allclose(out[0, 0, 0], img[0, :2, :2].reshape(-1, 3).mean(0))
    with pytest.raises(ValueError, match="multiple of --size 3"):
        probe_views.area_resize(img, 3)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return expert_episodes.collect_move_pen(tmp_path_factory, "views", image_size=28)


def test_the_cli_reports_each_body_on_held_out_episodes(data, tmp_path):
    out = tmp_path / "probe.json"
    argv = ["--data", str(data), "--heldout-episodes", "1", "--size", "14", "--every", "8",
            "--steps", "3", "--out", str(out)]  # fmt: skip
    assert probe_views.main(argv) == 0
    result = json.loads(out.read_text())
    assert result["size"] == 14 and result["recorded"] == 28 and result["heldout_episodes"] == 1
    for body in ("pen", "pen_holder"):
        held = result["heldout"][body]
        assert held["frames"] == result["heldout_frames"] > 0
        assert np.isfinite(held["rmse_cm"]) and held["baseline_rmse_cm"] > 0
        assert len(held["settings"]) == 1  # the one held-out episode's setting


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--heldout-episodes", "3"], "need more than --heldout-episodes 3"),
        (["--heldout-episodes", "1", "--size", "12"], "multiple of --size 12"),
        (["--steps", "0"], "--steps 0"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(data, extra, message, capsys):
    assert probe_views.main(["--data", str(data), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") == 1


def test_a_saved_encoder_lays_over_the_policy_all_but_its_head(data, tmp_path):
    """What `image_encoder=DIR frozen=siglip_body` does: the probe's SigLIP replaces the
    policy's local-view encoder leaf for leaf, the fresh head stays and stays trainable."""
    import jax

    from experiments import configs
    from panovla_jax.models import encoder_checkpoint
    from panovla_jax.models.panovla import PanoVLAModel
    from panovla_jax.training import freeze

    enc = tmp_path / "enc"
    argv = ["--data", str(data), "--heldout-episodes", "1", "--every", "8", "--steps", "2",
            "--save-encoder", str(enc)]  # fmt: skip
    assert probe_views.main(argv) == 0
    cfg = configs.apply_overrides(configs.get_config("cpu_pi05"), [])
    assert cfg.model.siglip_variant == "tiny/14" and cfg.model.image_size == (28, 28)
    shapes = PanoVLAModel(cfg.model).param_shapes()
    params = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    loaded = encoder_checkpoint.overlay_image(params, enc, "tiny/14")
    saved, meta = encoder_checkpoint.load(enc)
    assert meta["kind"] == "siglip" and meta["image_size"] == 28
    img = loaded["PaliGemma"]["img"]
    flat = {k: v for k, v in jax.tree_util.tree_leaves_with_path(img)}
    assert len(jax.tree.leaves(saved)) == len(flat) - len(jax.tree.leaves(img["head"]))
    for a, b in zip(jax.tree.leaves({k: v for k, v in img.items() if k != "head"}),
                    jax.tree.leaves(saved)):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not any(np.any(x) for x in jax.tree.leaves(img["head"]))  # the head is not loaded
    frozen = freeze.frozen_paths(loaded, freeze.resolve_filters(["siglip_body"]))
    assert frozen and all(p.startswith("PaliGemma/img/") for p in frozen)
    assert not any(p.startswith("PaliGemma/img/head/") for p in frozen)
    with pytest.raises(ValueError, match="SigLIP 'mini/8'"):
        encoder_checkpoint.overlay_image(params, enc, "mini/8")
    # Freezing the body without weights for it is refused by name.
    bare = configs.apply_overrides(configs.get_config("cpu_pi05"), ["frozen=siglip_body"])
    with pytest.raises(ValueError, match="image_encoder=PATH"):
        bare.check_frozen_sources()
    configs.apply_overrides(bare, [f"image_encoder={enc}"]).check_frozen_sources()


def test_a_frame_file_stands_in_for_the_dataset(data, tmp_path, capsys):
    """Probing from the frame file gives what probing the dataset gives, without the dataset;
    a file recorded with other settings is refused by name."""
    frames = tmp_path / "front.npz"
    common = ["--heldout-episodes", "1", "--every", "8", "--steps", "3", "--size", "14"]
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    assert probe_views.main(["--data", str(data), "--frames", str(frames), *common,
                             "--out", str(first)]) == 0  # fmt: skip
    assert frames.exists()
    assert probe_views.main(["--frames", str(frames), *common, "--out", str(second)]) == 0
    a, b = json.loads(first.read_text()), json.loads(second.read_text())
    a.pop("seconds"), b.pop("seconds")
    assert a == b and a["data"] == str(data)
    capsys.readouterr()
    assert probe_views.main(["--frames", str(frames), "--heldout-episodes", "1", "--every", "4",
                             "--steps", "3"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "every 8" in err and "asked for 4" in err and err.count("\n") == 1
    assert probe_views.main(["--data", str(tmp_path), "--frames", str(frames), *common]) == 2
    assert f"decoded from {data}, not --data {tmp_path}" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    assert probe_views.main(["--frames", str(bad), *common]) == 2
    assert "not a frame file" in capsys.readouterr().err
    assert probe_views.main(["--heldout-episodes", "1"]) == 2
    assert "--data is required" in capsys.readouterr().err


def test_several_datasets_read_as_one_and_training_limited_to_the_first_episodes(data, tmp_path,
                                                                              capsys):  # fmt: skip
    """The same 3 episodes twice, the last held out, training on the first 2: the split of the
    one dataset with its last episode held out, frame for frame."""
    common = ["--heldout-episodes", "1", "--every", "8", "--steps", "3", "--size", "14"]
    one, two = tmp_path / "one.json", tmp_path / "two.json"
    assert probe_views.main(["--data", str(data), *common, "--out", str(one)]) == 0
    assert probe_views.main(["--data", str(data), str(data), "--train-episodes", "2", *common,
                             "--out", str(two)]) == 0  # fmt: skip
    a, b = json.loads(one.read_text()), json.loads(two.read_text())
    assert b["data"] == [str(data), str(data)] and a["train_episodes"] == b["train_episodes"] == 2
    for key in ("train_frames", "heldout_frames", "train", "heldout"):
        assert a[key] == b[key], key
    capsys.readouterr()
    assert probe_views.main(["--data", str(data), str(data), "--train-episodes", "6",
                             *common]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "--train-episodes 6: only 5 episodes" in err and err.count("\n") == 1


def test_the_colour_detector_places_a_blue_pixel_and_falls_back_where_it_sees_none():
    rng = np.random.default_rng(1)

    def views(n):  # a blue pixel on a brown table, the target a smooth function of where it is
        images = np.tile(np.array([150, 110, 80], np.uint8), (n, 28, 28, 1))
        pix = rng.integers(3, 25, size=(n, 2))  # (u, v): column, row
        images[np.arange(n), pix[:, 1], pix[:, 0]] = (40, 60, 200)
        targets = np.stack([1.5 - 0.03 * pix[:, 1], 0.4 - 0.03 * pix[:, 0] + 1e-4 * pix[:, 0] ** 2])
        return images, targets.T.astype(np.float32), pix

    x, y, _ = views(300)
    hx, hy, pix = views(50)
    hx[:5] = (150, 110, 80)  # no pen in view
    uv, seen = probe_views.colour_centroid(hx, "blue")
    assert not seen[:5].any() and seen[5:].all()
    np.testing.assert_allclose(uv[5:], pix[5:] + 0.5, atol=1e-4)  # the pixel's centre
    pred, seen = probe_views.colour_baseline(x, y, hx, "blue")
    err = np.linalg.norm(pred - hy, axis=1) * 100.0
    assert err[5:].max() < 0.5  # cm: the cubic holds the map exactly
    np.testing.assert_allclose(pred[:5], np.repeat(y.mean(0)[None], 5, 0), atol=1e-6)
    with pytest.raises(ValueError, match="green detector fired on 0 training images"):
        probe_views.colour_baseline(x, y, hx, "green")


def test_the_cli_reports_the_colour_baseline(data, tmp_path, capsys):
    out = tmp_path / "probe.json"
    argv = ["--data", str(data), "--heldout-episodes", "1", "--every", "8", "--steps", "2",
            "--colour-baseline", "blue", "--out", str(out)]  # fmt: skip
    assert probe_views.main(argv) == 0
    base = json.loads(out.read_text())["colour_baseline"]
    assert base["channel"] == "blue" and set(base["heldout"]) == {"pen"}
    assert base["heldout"]["pen"]["frames"] > 0


def test_the_keypoint_head_fits_one_body_on_the_near_frames(data, tmp_path):
    out = tmp_path / "kp.json"
    base = ["--data", str(data), "--heldout-episodes", "1", "--every", "4", "--steps", "3",
            "--variant", "kp4x4d1-relu"]  # fmt: skip
    assert probe_views.main([*base, "--out", str(out)]) == 0
    every_frame = json.loads(out.read_text())
    argv = [*base, "--head", "keypoints", "--body", "pen", "--train-near", "--near", "0.9",
            "--out", str(out)]  # fmt: skip
    assert probe_views.main(argv) == 0
    result = json.loads(out.read_text())
    assert result["head"] == "keypoints" and result["bodies"] == ["pen"] and result["train_near"]
    assert set(result["heldout"]) == {"pen"} and result["heldout"]["pen"]["frames"] > 0
    # Only the frames with the pen within 0.9 m were fitted: fewer than all of them, not none.
    assert 0 < result["train_frames"] < every_frame["train_frames"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--head", "keypoints"], "--head keypoints needs a keypoint encoder"),
        (["--body", "cup"], "--body cup: move_pen tracks pen, pen_holder"),
        (["--train-near", "--near", "0.01"], "--train-near: no training frame has pen within"),
    ],
)
def test_bad_probe_options_are_one_line_and_exit_2(data, extra, message, capsys):
    argv = ["--data", str(data), "--heldout-episodes", "1", "--steps", "2", *extra]
    assert probe_views.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") == 1
