"""Panorama-encoder pretraining on collected ERP frames, and loading it into a PanoVLA run."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from experiments import collect, configs, pretrain_pano
from panovla_jax.models import encoder_checkpoint, pano_encoder
from panovla_jax.models.panovla import PanoVLAModel


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("pano") / "data"
    rc = collect.main(
        [
            "--task",
            "move_pen",
            "--episodes",
            "1",
            "--out",
            str(root),
            "--image-size",
            "16",
            "--pano-height",
            "16",
        ]
    )
    assert rc == 0
    return root


# A learning run (20 s here): with the slow tests, for make test's 10-minute bound (2026-12-24).
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_pretraining_learns_and_the_encoder_loads_into_panovla(dataset, tmp_path):
    out = tmp_path / "enc"
    rc = pretrain_pano.main(
        [
            "--data",
            str(dataset),
            "--out",
            str(out),
            "--variant",
            "tiny",
            "--pano-height",
            "16",
            "--steps",
            "40",
            "--batch",
            "4",
            "--lr",
            "3e-3",
            "--max-frames",
            "60",
        ]
    )
    assert rc == 0
    meta = json.loads((out / "encoder.json").read_text())
    first, last = meta["history"][0], meta["history"][-1]
    assert last["seg_loss"] < first["seg_loss"] and last["depth_log_l1"] < first["depth_log_l1"]
    assert (out / "predictions.png").stat().st_size > 0
    # Each class in the held-out frames has its IoU reported, beyond the first four (a head of
    # four classes once left tables and targets unlearned).
    iou = meta["eval"]["class_iou"]
    assert {"floor", "wall", "table"} <= set(iou) and all(0 <= v <= 1 for v in iou.values())

    # What the trainer does with `pano_encoder=DIR`: overlay it onto the model's params.
    shapes = PanoVLAModel(configs.get_config("debug").model).param_shapes()
    params = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    loaded = encoder_checkpoint.overlay_pano(params, out, "tiny")
    saved, _ = encoder_checkpoint.load(out)
    for a, b in zip(jax.tree.leaves(loaded["pano_encoder"]), jax.tree.leaves(saved)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.any(jax.tree.leaves(loaded["action_in_proj"])[0])  # the rest untouched
    with pytest.raises(ValueError, match="variant 'tiny' but the model uses 'base'"):
        encoder_checkpoint.overlay_pano(params, out, "base")


def test_bad_inputs_are_named(tmp_path, dataset, capsys):
    assert pretrain_pano.main(["--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "not a dataset" in capsys.readouterr().err
    assert (
        pretrain_pano.main(
            ["--data", str(dataset), "--out", str(tmp_path / "o"), "--variant", "huge"]
        )
        == 2
    )
    assert "huge" in capsys.readouterr().err
    # A head with fewer classes than the labels would never learn the ones past it.
    with pytest.MonkeyPatch.context() as mp:
        few = dataclasses.replace(pano_encoder.VARIANTS["tiny"], seg_classes=4)
        mp.setitem(pano_encoder.VARIANTS, "tiny4", few)
        argv = ["--data", str(dataset), "--out", str(tmp_path / "o"), "--variant", "tiny4",
                "--pano-height", "16"]  # fmt: skip
        assert pretrain_pano.main(argv) == 2
    err = capsys.readouterr().err
    assert "segmentation label" in err and "4 classes" in err, err
    assert not (tmp_path / "o").exists()
    with pytest.raises(FileNotFoundError, match="encoder.json"):
        encoder_checkpoint.load(tmp_path)


def _pretrain(dataset, out, steps, *extra):
    flags = "--variant tiny --pano-height 16 --batch 4 --lr 3e-3 --max-frames 60 --save-every 3"
    return pretrain_pano.main(
        ["--data", str(dataset), "--out", str(out), "--steps", str(steps), *flags.split(), *extra]
    )


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_an_interrupted_pretraining_resumes_where_it_stopped(dataset, tmp_path, capsys):
    assert _pretrain(dataset, tmp_path / "whole", 8) == 0
    assert _pretrain(dataset, tmp_path / "split", 4) == 0
    assert _pretrain(dataset, tmp_path / "split", 8) == 0  # the same run, trained on
    assert "resumed" in capsys.readouterr().out
    whole, whole_meta = encoder_checkpoint.load(tmp_path / "whole")
    split, split_meta = encoder_checkpoint.load(tmp_path / "split")
    assert split_meta["history"] == whole_meta["history"]
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(split)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # Another run's directory is refused, not overwritten.
    assert _pretrain(dataset, tmp_path / "split", 8, "--seed", "1") == 2
    assert "different run" in capsys.readouterr().err


def test_enet_class_weights_lift_rare_classes_and_skip_invalid_pixels():
    seg = np.zeros((1, 10, 20), np.int32)
    seg[0, 0, :2] = 3  # 1% of the pixels
    seg[0, 5:] = 1  # half
    valid = np.ones_like(seg, bool)
    valid[0, 9] = False
    w = pretrain_pano.enet_class_weights(seg, valid, classes=5)
    assert w.shape == (5,) and w[3] > 10 * w[1] and w[1] < 3.0
    assert w[2] == w[4] == np.float32(1 / np.log(1.02))  # absent classes: the ceiling, ~50
    seg[0, 9] = 3  # relabelling invalid pixels changes nothing
    np.testing.assert_array_equal(pretrain_pano.enet_class_weights(seg, valid, classes=5), w)
