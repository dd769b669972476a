"""Training: freezing, resume, NaN guard, sharding, config errors (tiny pi05 / debug, CPU)."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from experiments import configs, train
from panovla_jax.training import checkpoint, freeze
from panovla_jax.training import trainer as trainer_lib
from panovla_jax.training.config import TrainConfig
from panovla_jax.training.synthetic import SyntheticSource

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cfg(tmp_path, **kw):
    cfg = configs.get_config("debug_pi05")
    fields = dict(
        checkpoint_dir=str(tmp_path / "run"),
        num_train_steps=6,
        save_every=3,
        log_every=3,
        batch_size_per_device=4,
    )
    fields.update(kw)
    return dataclasses.replace(cfg, **fields)


@pytest.fixture(scope="module")
def built():
    cfg = dataclasses.replace(configs.get_config("debug_pi05"), batch_size_per_device=4)
    tr = trainer_lib.build(cfg)
    return cfg, tr


@pytest.mark.slow  # moved out of make test for its 10-minute bound (2026-12-23: 720 s); CI runs it
def test_frozen_params_stay_trainable_ones_move_and_optimizer_holds_only_trainable(built):
    cfg, tr = built
    state = tr.init_state()
    frozen_before = jax.tree.map(np.asarray, state.frozen)
    trainable_before = jax.tree.map(np.asarray, state.trainable)
    data = SyntheticSource(cfg.model, 4, 8, 0)
    for _ in range(2):
        state, metrics = tr.step_fn(state, next(data))
    jax.tree.map(
        np.testing.assert_array_equal, frozen_before, jax.tree.map(np.asarray, state.frozen)
    )
    moved = jax.tree.map(
        lambda a, b: bool(np.any(a != np.asarray(b))), trainable_before, state.trainable
    )
    # Zero-initialised heads and gates keep some gradients at zero at first; the action
    # projections always train.
    assert moved["action_in_proj"]["kernel"] and moved["action_out_proj"]["kernel"]
    gates = moved["PaliGemma"]["llm"]["layers"]["pre_attention_norm_1"]["Dense_0"]["kernel"]
    assert gates, "the action expert's adaRMS modulation should train"
    # The LM (expert 0) is frozen; the optimizer's moments mirror the trainable tree only.
    frozen_paths = freeze.frozen_paths(state.params, cfg.frozen)
    assert frozen_paths and all(freeze.expert_index(p) == 0 for p in frozen_paths)
    mu = state.opt_state[1][0].mu
    assert jax.tree.structure(mu) == jax.tree.structure(state.trainable)


@pytest.mark.slow
def test_kill_and_resume_reproduces_the_uninterrupted_losses(tmp_path):
    whole = train.run(_cfg(tmp_path / "a"), progress=False)["losses"]
    first = train.run(_cfg(tmp_path / "b"), progress=False, max_steps=3)["losses"]
    rest = train.run(_cfg(tmp_path / "b"), progress=False)["losses"]
    assert len(whole) == 6 and len(first) == 3 and len(rest) == 3
    np.testing.assert_allclose(first + rest, whole, rtol=1e-5)


class _PoisonedSource(SyntheticSource):
    """Synthetic batches with NaN in the state from batch `at` on."""

    def __init__(self, *a, at: int, **kw):
        super().__init__(*a, **kw)
        self.at = at

    def __next__(self):
        poison = self.position >= self.at
        batch = super().__next__()
        if poison:
            batch["observation"]["state"][:] = np.nan
            batch["actions"][:] = np.nan
        return batch


def test_nan_stops_training_with_named_error_and_keeps_last_good_checkpoint(tmp_path):
    cfg = _cfg(tmp_path)
    data = _PoisonedSource(cfg.model, 4, 8, 0, at=4)
    with pytest.raises(train.NonFiniteLossError, match=r"step 5.*Last good checkpoint: step 3"):
        train.run(cfg, progress=False, data=data)
    params, meta = checkpoint.load_for_inference(tmp_path / "run" / "checkpoints")
    assert meta["step"] == 3
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(params))


def test_a_different_run_in_the_same_directory_is_refused(tmp_path):
    train.run(_cfg(tmp_path, num_train_steps=3), progress=False)
    other = _cfg(tmp_path, num_train_steps=3, seed=7)
    with pytest.raises(checkpoint.RunMismatchError, match="different run"):
        train.run(other, progress=False)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--config", "no_such_config"], "unknown config 'no_such_config'"),
        (["--config", "debug", "model.no_field=1"], "unknown field 'model.no_field'"),
        (["--config", "debug", "num_train_steps=many"], "num_train_steps: expected int"),
        (["--config", "debug", "model.method=pi7"], "unknown method 'pi7'"),
        (["--config", "debug", "seed"], "not of the form field=value"),
        (["--config", "debug", "data.hidden_cameras=wrist"], "['wrist'] are not among the names"),
        (["--config", "debug", "data.hidden_state=odometry"], "['odometry'] are not among"),
        (
            ["--config", "kp_pi05_move_pen", "image_encoder=/no/kp"],
            "image_encoder=/no/kp: no encoder",
        ),
        (["--config", "debug", "pano_encoder=/no/pano"], "pano_encoder=/no/pano: no encoder.json"),
        (["--config", "debug", "data.close_frames=-2"], "data.close_frames must be >= 0"),
    ],
)
def test_config_errors_are_messages_not_tracebacks(argv, message, capsys):
    assert train.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_an_ablation_cell_without_its_encoder_is_a_message_before_training(tmp_path, capsys):
    from experiments import ablate

    argv = ["--task", "move_pen", "--base-config", "debug", "--experts", "tiny_pano"]
    argv += ["--encoders", "ours", "--out", str(tmp_path), "pano_encoder=/no/pano"]
    assert ablate.main(argv) == 2
    err = capsys.readouterr().err
    assert "pano_encoder=/no/pano: no encoder.json" in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())  # no cell directory was started


def test_overrides_and_json_round_trip():
    cfg = configs.apply_overrides(
        configs.get_config("debug"),
        ["num_train_steps=7", "model.method=pi05", "frozen=lm,siglip", "model.pano_size=32,64"],
    )
    assert cfg.num_train_steps == 7 and cfg.model.method == "pi05"
    assert cfg.frozen == ("lm", "siglip") and cfg.model.pano_size == (32, 64)
    assert TrainConfig.from_json(cfg.to_json()) == cfg


def test_every_registered_config_resolves():
    for name in configs.REGISTRY:
        cfg = configs.get_config(name)
        assert cfg.name == name
        assert cfg.model.method in name or name.startswith("debug")


def test_the_kp_tier_gives_every_method_the_same_panorama_pixels():
    """The kp tier is the four-method comparison at equal panorama pixels (RESULTS.md, point 4):
    the image-route baselines get the panorama as an image of its own, not a 56² letterbox."""
    erp = configs.get_config("kp_panovla_move_pen").model.pano_size
    for method in ("pi05_pano", "pi05_stacked_pano"):
        cfg = configs.get_config(f"kp_{method}_move_pen")
        rows, cols = cfg.model.pano_image_size
        assert cfg.model.pano_size == erp
        assert abs(rows * cols - erp[0] * erp[1]) <= 0.015 * erp[0] * erp[1]
        if method == "pi05_stacked_pano":
            assert cols // 3 == rows  # three square views, as the paper's stacked baseline
        assert TrainConfig.from_json(cfg.to_json()) == cfg
    for method in ("pi05", "panovla"):
        cfg = configs.get_config(f"kp_{method}_move_pen")
        assert cfg.model.pano_image_size is None
        assert (cfg.data.early_frames, cfg.data.early_repeat) == (4, 20)
        assert cfg.model.siglip_variant.startswith("kp") and cfg.image_encoder


SHARDING_SCRIPT = textwrap.dedent(
    """
    import dataclasses, json, jax, numpy as np
    from experiments import configs
    from panovla_jax.training import trainer as trainer_lib
    from panovla_jax.training.synthetic import SyntheticSource
    cfg = dataclasses.replace(configs.get_config("debug_pi05"), batch_size_per_device=1,
                              fsdp_min_bytes=0)
    out = {}
    for name, fsdp, devices in (("one", 1, jax.devices()[:1]), ("mesh", 4, jax.devices())):
        c = dataclasses.replace(cfg, fsdp_devices=fsdp,
                                batch_size_per_device=8 // len(devices))
        tr = trainer_lib.build(c, devices=devices)
        state = tr.init_state()
        batch = next(SyntheticSource(c.model, 8, 8, 0))
        state, metrics = tr.step_fn(state, batch)
        leaves = [np.asarray(x).ravel() for x in jax.tree.leaves(state.trainable)]
        sharded = sum(len(x.sharding.device_set) > 1 and not x.sharding.is_fully_replicated
                      for x in jax.tree.leaves(state.trainable))
        out[name] = dict(loss=float(metrics["loss"]), params=np.concatenate(leaves).tolist(),
                         sharded=int(sharded))
    print(json.dumps(out))
    """
)


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_one_step_on_a_data_fsdp_mesh_of_8_cpu_devices_matches_one_device():
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=8"
    env = dict(os.environ, XLA_FLAGS=flags.strip())
    proc = subprocess.run(
        [sys.executable, "-c", SHARDING_SCRIPT],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=380,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["mesh"]["sharded"] > 0, "FSDP should shard some parameters"
    np.testing.assert_allclose(out["mesh"]["loss"], out["one"]["loss"], rtol=1e-5)
    np.testing.assert_allclose(out["mesh"]["params"], out["one"]["params"], atol=1e-5)


def test_frozen_groups_without_weights_stop_with_the_override_to_pass():
    import dataclasses as dc

    from panovla_jax.models.panovla import ModelConfig
    from panovla_jax.training.config import TrainConfig

    cfg = TrainConfig(name="full", model=ModelConfig(method="panovla"))
    with pytest.raises(ValueError, match=r"pretrained=PATH.*pano_encoder=PATH"):
        cfg.check_frozen_sources()
    with pytest.raises(ValueError, match=r"freezes pano_encoder .*pano_encoder=PATH"):
        dc.replace(cfg, pretrained="pi05_base").check_frozen_sources()
    dc.replace(cfg, pretrained="p", pano_encoder="e").check_frozen_sources()
    dc.replace(cfg, allow_random_frozen=True).check_frozen_sources()
    dc.replace(cfg, frozen=()).check_frozen_sources()
    # Methods without a panorama encoder only need the LM's weights.
    pi05 = TrainConfig(name="pi05", model=ModelConfig(method="pi05"), pretrained="p")
    pi05.check_frozen_sources()
