"""`experiments.probe_pano`: the panorama path learns a setting the ERP shows, and bad input is
named."""

import json

import numpy as np
import pytest

from data_pipeline import DatasetWriter
from data_pipeline.synthetic import synthetic_episode
from experiments import probe_pano

SETTINGS = {"front": 16, "left": 8, "right": 24}  # column of the marker in a 16x32 ERP


def _dataset(root, rng, per_setting):
    """Episodes whose ERP shows a bright marker at its setting's column, on noise."""
    with DatasetWriter(root) as w:
        for setting, col in SETTINGS.items():
            for _ in range(per_setting):
                ep = synthetic_episode(rng, num_frames=3, image_size=(16, 16), pano_height=16)
                pano = rng.integers(60, 120, ep.pano.shape, dtype=np.uint8)
                shift = rng.integers(-1, 2)
                pano[:, 6:10, col + shift - 2 : col + shift + 2] = (250, 40, 40)
                ep.pano, ep.spatial_setting = pano, setting
                w.add_episode(ep)


@pytest.mark.slow
def test_the_probe_reads_a_setting_the_panorama_shows(tmp_path, capsys):
    rng = np.random.default_rng(0)
    _dataset(tmp_path / "train", rng, 6)
    _dataset(tmp_path / "held", rng, 3)
    out = tmp_path / "probe.json"
    argv = ["--data", str(tmp_path / "train"), "--heldout", str(tmp_path / "held"),
            "--grid", "2,4", "--frames", "0,1", "--steps", "150", "--out", str(out)]  # fmt: skip
    assert probe_pano.main(argv) == 0
    r = json.loads(out.read_text())
    assert r["erp"] == [16, 32] and r["train_frames"] == 36 and r["heldout_episodes"] == 9
    assert r["heldout_accuracy"]["all"] >= 0.9, r
    assert set(r["heldout_accuracy"]) == {"all", *SETTINGS}
    assert "held-out frame 0" in capsys.readouterr().out


def test_bad_input_gets_one_line_and_exit_2(tmp_path, capsys):
    rng = np.random.default_rng(1)
    _dataset(tmp_path / "train", rng, 1)
    base = ["--data", str(tmp_path / "train"), "--heldout"]
    assert probe_pano.main([*base, str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err
    assert probe_pano.main([*base, str(tmp_path / "train"), "--grid", "4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--grid '4'" in err


# Pretrains, saves and probes an encoder (20 s here): with the slow tests, for make test's bound.
@pytest.mark.slow
def test_a_frozen_pretrained_encoder_is_probed_as_saved(tmp_path):
    """--pretrained: the saved encoder (here random, with an old 4-class head) stays as saved;
    the adapter and head learn on its features."""
    import dataclasses

    import jax

    from panovla_jax.models import encoder_checkpoint, pano_encoder

    rng = np.random.default_rng(2)
    _dataset(tmp_path / "train", rng, 6)
    _dataset(tmp_path / "held", rng, 3)
    old = dataclasses.replace(pano_encoder.get_config("tiny"), seg_classes=4)
    erp = np.zeros((1, 16, 32, 3), np.float32)
    params = pano_encoder.PanoEncoder(old).init(jax.random.PRNGKey(0), erp)["params"]
    encoder_checkpoint.save(tmp_path / "enc", params, {"variant": "tiny"})
    out = tmp_path / "probe.json"
    argv = ["--data", str(tmp_path / "train"), "--heldout", str(tmp_path / "held"),
            "--pretrained", str(tmp_path / "enc"), "--encoder", "base", "--grid", "2,4",
            "--frames", "0,1", "--steps", "150", "--out", str(out)]  # fmt: skip
    assert probe_pano.main(argv) == 0
    r = json.loads(out.read_text())
    assert r["encoder"] == "tiny" and r["pretrained"] == str(tmp_path / "enc")
    assert r["heldout_accuracy"]["all"] >= 0.6, r  # chance is 1/3
    saved, _ = encoder_checkpoint.load(tmp_path / "enc")
    for a, b in zip(jax.tree.leaves(saved), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_a_mean_of_tokens_without_directions_cannot_tell_where_the_marker_is(tmp_path):
    # The same marker at three longitudes gives three token sets that differ only in order; a
    # readout that ignores order (the mean) is at chance on held-out frames, and the choice of
    # readout, directions and pooling is recorded with the result.
    rng = np.random.default_rng(3)
    _dataset(tmp_path / "train", rng, 6)
    _dataset(tmp_path / "held", rng, 3)
    out = tmp_path / "probe.json"
    argv = ["--data", str(tmp_path / "train"), "--heldout", str(tmp_path / "held"),
            "--grid", "2,4", "--frames", "0,1", "--steps", "150", "--readout", "mean",
            "--out", str(out)]  # fmt: skip
    assert probe_pano.main(argv) == 0
    r = json.loads(out.read_text())
    assert (r["readout"], r["directions"], r["pooling"]) == ("mean", False, "mean")
    assert r["heldout_accuracy"]["all"] <= 0.6, r  # chance is 1/3
    argv += ["--readout", "attention", "--directions", "--pooling", "mean_max"]
    assert probe_pano.main(argv) == 0
    r = json.loads(out.read_text())
    assert (r["readout"], r["directions"], r["pooling"]) == ("attention", True, "mean_max")
