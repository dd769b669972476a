"""The policy: raw observations are checked before anything runs, with errors that name the
problem; chunks are absolute 17-D, deterministic per observation, computed by one compiled
sampler per batch size; a policy loaded from a checkpoint answers like the one it was saved
from; transforms or params that do not fit the model are refused."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from data_pipeline.records import roundtrip_image
from experiments import policies
from experiments.policies import ServingInputTransform, build_transforms
from panovla_jax import embodiment
from panovla_jax.models.panovla import PanoVLAModel
from panovla_jax.policy import ObservationError, Policy, PolicyError, load_policy

sys.path.insert(0, str(Path(__file__).parent))
import serving_support as support  # noqa: E402

H = support.MODEL.action_horizon


class Recorder:
    """Wraps a transform and keeps its calls."""

    def __init__(self, fn):
        self.fn, self.calls = fn, []

    def __call__(self, *args):
        self.calls.append(args)
        return self.fn(*args)


@pytest.fixture(scope="module")
def tokenizer(tmp_path_factory):
    return support.make_tokenizer(tmp_path_factory.mktemp("tok"))


@pytest.fixture(scope="module")
def transforms(tokenizer):
    return build_transforms(support.norm_stats(), support.MODEL, tokenizer)


def _policy(transforms, *, params=None, seed=0, noise_scale=1.0):
    input_t, output_t = transforms
    return Policy(
        PanoVLAModel(support.MODEL),
        support.random_params(support.MODEL) if params is None else params,
        input_transform=Recorder(input_t),
        output_transform=Recorder(output_t),
        seed=seed,
        noise_scale=noise_scale,
    )


@pytest.fixture(scope="module")
def policy(transforms):
    pol = _policy(transforms)
    pol.warmup(batch_sizes=(1, 2))
    return pol


def _bad(obs_edit):
    obs = support.raw_observation(0)
    obs["images"] = dict(obs["images"])
    obs_edit(obs)
    return obs


def _nan_state(obs):
    obs["state"] = obs["state"].copy()
    obs["state"][embodiment.STATE.index("right_joint3")] = np.inf


BAD = [
    ("missing key", lambda o: o.pop("prompt"), ["missing", "'prompt'"]),
    ("unknown key", lambda o: o.update(actions=np.zeros(3)), ["unknown", "'actions'"]),
    ("missing camera", lambda o: o["images"].pop("front"), ["'front'", "missing"]),
    ("unknown camera", lambda o: o["images"].update(rear=o["images"]["front"]), ["'rear'"]),
    ("image dtype", lambda o: o["images"].update(front=o["images"]["front"] / 255),
     ["images['front']", "uint8", "float64"]),
    ("image shape", lambda o: o["images"].update(left_wrist=o["images"]["left_wrist"][..., 0]),
     ["images['left_wrist']", "[h, w, 3]"]),
    ("image not array", lambda o: o["images"].update(front=[[1, 2, 3]]),
     ["images['front']", "list"]),
    ("pano aspect", lambda o: o.update(pano=np.zeros((20, 30, 3), np.uint8)),
     ["'pano'", "(20, 30, 3)"]),
    ("state length", lambda o: o.update(state=np.zeros(18, np.float32)), ["'state'", "(18,)"]),
    ("state ints", lambda o: o.update(state=np.zeros(17, np.int64)), ["'state'", "int64"]),
    ("state inf", _nan_state, ["non-finite", "right_joint3", "inf"]),
    ("empty prompt", lambda o: o.update(prompt="  "), ["'prompt'", "non-empty"]),
]  # fmt: skip


@pytest.mark.parametrize("name, edit, expected", BAD, ids=[b[0] for b in BAD])
def test_bad_observations_are_refused_before_anything_runs(transforms, name, edit, expected):
    pol = _policy(transforms)
    with pytest.raises(ObservationError) as err:
        pol.infer(_bad(edit))
    for part in expected:
        assert part in str(err.value), (name, str(err.value))
    assert pol._input_transform.calls == [] and pol._output_transform.calls == []


def test_a_bad_member_of_a_batch_is_named_by_index(transforms):
    pol = _policy(transforms)
    good = support.raw_observation(0)
    with pytest.raises(ObservationError, match=r"^observation 1: .*'state'"):
        pol.infer_batch([good, _bad(lambda o: o.pop("state")), good])
    assert pol._input_transform.calls == []


def test_chunks_are_absolute_deterministic_and_compiled_once(policy):
    obs = support.raw_observation(0)
    compiled = policy.num_compilations
    first = policy.infer(obs)
    actions = first["actions"]
    assert actions.dtype == np.float32 and actions.shape == (H, embodiment.ACTION_DIM)
    assert set(first["policy_timing"]) == {"infer_ms", "input_ms", "sample_ms", "output_ms"}

    # The output transform got the model's padded chunk and the RAW state; its result is sent.
    model_actions, state = policy._output_transform.calls[-1]
    assert model_actions.shape == (1, H, support.MODEL.action_dim)
    np.testing.assert_array_equal(state[0], obs["state"])
    # ... clamped into the robot's limits by the embodiment's one clip.
    sent = embodiment.clip_action(policy._output_transform.fn(model_actions, state)[0])
    np.testing.assert_array_equal(sent, actions)

    # Same observation, same chunk: the noise is fixed per request, not advanced per call.
    other = policy.infer(support.raw_observation(1))["actions"]
    np.testing.assert_array_equal(policy.infer(obs)["actions"], actions)
    assert not np.allclose(other, actions)
    # Any raw image size maps onto the model's: no new compilation.
    policy.infer(support.raw_observation(2, image_hw=(90, 120), pano_h=40))
    assert policy.num_compilations == compiled

    batch = policy.infer_batch([obs, support.raw_observation(1)])["actions"]
    assert batch.shape == (2, H, embodiment.ACTION_DIM)
    np.testing.assert_allclose(batch[0], actions, rtol=1e-4, atol=1e-4)
    assert policy.num_compilations == compiled


def test_the_seed_picks_the_noise(policy, transforms):
    obs = support.raw_observation(0)
    reseeded = _policy(transforms, seed=1)
    assert not np.allclose(reseeded.infer(obs)["actions"], policy.infer(obs)["actions"])


def test_zero_noise_scale_gives_the_same_chunk_whatever_the_seed(policy, transforms):
    obs = support.raw_observation(0)
    params = policy._params
    a, b = (_policy(transforms, params=params, seed=s, noise_scale=0.0) for s in (0, 1))
    centre = a.infer(obs)["actions"]
    np.testing.assert_array_equal(b.infer(obs)["actions"], centre)
    assert a.metadata["noise_scale"] == 0.0
    # ... and it is not the sampled chunk: the temperature reaches the sampler.
    assert not np.allclose(centre, policy.infer(obs)["actions"])
    with pytest.raises(ValueError, match="noise_scale"):
        _policy(transforms, params=params, noise_scale=-0.5)


def test_non_finite_model_output_is_never_returned(transforms):
    params = support.random_params(support.MODEL)
    broken = dict(params)
    broken["action_out_proj"] = {
        "kernel": np.full_like(params["action_out_proj"]["kernel"], np.nan),
        "bias": params["action_out_proj"]["bias"],
    }
    with pytest.raises(PolicyError, match="non-finite"):
        _policy(transforms, params=broken).infer(support.raw_observation(0))


def test_pixels_mapped_on_the_device_answer_as_pixels_mapped_on_the_host(policy, transforms):
    """The policy sends uint8 pixels to the device and maps them there; the loader's float
    pixels (mapped on the host) give the same chunk and the same position reading."""
    input_t, output_t = transforms
    assert input_t.transform.model_range is False
    host_t = ServingInputTransform(dataclasses.replace(input_t.transform, model_range=True))
    on_host = _policy((host_t, output_t))
    obs = support.raw_observation(4)
    batch, _ = policy.prepare_batch([obs])
    host_batch, _ = on_host.prepare_batch([obs])
    assert batch.pano.dtype == np.uint8 and host_batch.pano.dtype == np.float32
    assert {x.dtype for x in batch.images.values()} == {np.dtype(np.uint8)}
    np.testing.assert_allclose(policy.infer(obs)["actions"], on_host.infer(obs)["actions"],
                               rtol=1e-5, atol=1e-5)  # fmt: skip
    # a masked-out camera is black in either range
    blind = {**obs, "images": {c: v for c, v in obs["images"].items() if c != "front"}}
    got, want = input_t(blind)["images"]["front"], host_t(blind)["images"]["front"]
    np.testing.assert_array_equal(got, np.zeros_like(got))
    np.testing.assert_array_equal(want, np.full_like(want, -1.0))


def test_transforms_that_do_not_fit_the_model_are_refused(tokenizer):
    wrong = dataclasses.replace(support.MODEL, image_size=(32, 32))
    input_t, output_t = build_transforms(support.norm_stats(), wrong, tokenizer)
    pol = Policy(PanoVLAModel(support.MODEL), support.random_params(support.MODEL),
                 input_transform=input_t, output_transform=output_t)  # fmt: skip
    with pytest.raises(PolicyError, match=r"images/front .*\(32, 32, 3\).*\(28, 28, 3\)"):
        pol.infer(support.raw_observation(0))


def test_a_loaded_checkpoint_answers_like_the_policy_it_was_saved_from(policy, tokenizer, tmp_path):
    run = support.write_checkpoint(
        tmp_path / "run", support.train_config(tokenizer=tokenizer),
        support.random_params(support.MODEL), support.norm_stats(), step=3,
    )  # fmt: skip
    loaded = policies.load_policy(str(run))
    assert loaded.metadata["step"] == 3 and loaded.metadata["norm_stats_source"] == "checkpoint"
    assert loaded.metadata["tokenizer_source"] == str(tokenizer)
    obs = support.raw_observation(0)
    np.testing.assert_allclose(loaded.infer(obs)["actions"], policy.infer(obs)["actions"],
                               rtol=1e-6, atol=1e-6)  # fmt: skip


def test_params_of_another_model_are_refused_naming_the_leaf(tokenizer, tmp_path):
    small = dataclasses.replace(support.MODEL, action_horizon=4, adapter_hidden=16)
    run = support.write_checkpoint(
        tmp_path / "run", support.train_config(tokenizer=tokenizer),
        support.random_params(small), support.norm_stats(),
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"pano_adapter/.*has shape"):
        load_policy(run, lambda meta, cfg: (None, None))


def _f64_overflow(obs):
    obs["state"] = obs["state"].astype(np.float64)
    obs["state"][embodiment.STATE.index("base_x")] = 1e300


CAST_AND_PROMPT = [
    ("float64 overflowing float32", _f64_overflow, ["'state'", "float32", "base_x", "1e+300"]),
    ("prompt bytes", lambda o: o.update(prompt="x" * 5_000_000), ["'prompt'", "5000000 bytes"]),
]  # fmt: skip


@pytest.mark.parametrize(
    "name, edit, expected", CAST_AND_PROMPT, ids=[b[0] for b in CAST_AND_PROMPT]
)
def test_state_is_checked_after_the_cast_and_long_prompts_are_refused(
    transforms, name, edit, expected
):
    pol = _policy(transforms)
    with pytest.raises(ObservationError) as err:
        pol.infer(_bad(edit))
    for part in expected:
        assert part in str(err.value), (name, str(err.value))
    assert pol._input_transform.calls == []


def test_a_prompt_over_the_token_cap_is_an_observation_error(transforms, tokenizer, caplog):
    from data_pipeline.transforms import load_prompt_tokenizer
    from experiments.policies import ServingInputTransform

    strict = load_prompt_tokenizer(tokenizer, support.MODEL.max_token_len, strict=True)
    input_t, output_t = transforms
    input_t = ServingInputTransform(dataclasses.replace(input_t.transform, tokenizer=strict))
    pol = Policy(PanoVLAModel(support.MODEL), support.random_params(support.MODEL),
                 input_transform=input_t, output_transform=output_t)  # fmt: skip
    secret = "wipe " * 300  # under the byte cap, far over 128 tokens
    with pytest.raises(ObservationError, match=r"'prompt': prompt is \d+ tokens .* at most 128"):
        pol.infer({**support.raw_observation(0), "prompt": secret})
    assert "wipe wipe" not in caplog.text


class _Wild:
    """An output transform returning actions outside every limit."""

    def __call__(self, actions, state):
        out = np.zeros((actions.shape[0], H, embodiment.ACTION_DIM), np.float32)
        out[..., 0] = 5.0  # left_joint1 beyond +2.618
        out[..., 2] = 1.0  # left_joint3 beyond 0
        out[..., embodiment.ACTION.gripper] = (-0.52, 0.7)
        out[..., embodiment.ACTION.base] = (0.1, -9.0, 0.2)
        return out


def test_served_actions_are_clamped_into_the_limits_and_counted(transforms):
    input_t, _ = transforms
    pol = Policy(PanoVLAModel(support.MODEL), support.random_params(support.MODEL),
                 input_transform=input_t, output_transform=_Wild())  # fmt: skip
    out = pol.infer(support.raw_observation(0))
    a = out["actions"]
    assert np.all(a >= embodiment.ACTION_LOWER) and np.all(a <= embodiment.ACTION_UPPER)
    np.testing.assert_array_equal(a[:, embodiment.ACTION.gripper], [[0.0, 1.0]] * H)
    assert a[0, 0] == pytest.approx(2.618) and a[0, 2] == 0.0
    assert a[0, embodiment.ACTION.base].tolist() == pytest.approx([0.1, -1.5, 0.2])
    # joint1, joint3, both grippers, v_y: 5 values per step were changed by the clamp.
    assert out["clamped_values"] == 5 * H
    limits = pol.metadata["action_limits"]
    assert limits["lower"][embodiment.ACTION.index("base_vy")] == -1.5
    assert limits["upper"][embodiment.ACTION.index("left_gripper_cmd")] == 1.0
    assert "clip_action" in limits["clamp"] and "{0, 1}" in limits["clamp"]


def test_a_dual_fisheye_pano_is_reprojected_to_the_models_erp(policy):
    from panovla_jax import spherical

    rng = np.random.default_rng(7)
    obs = support.raw_observation(0)
    pair = rng.integers(0, 256, (2, 24, 24, 3), dtype=np.uint8)
    h, w = support.MODEL.pano_size
    erp = np.clip(np.rint(spherical.dual_fisheye_to_erp(pair, h, w)), 0, 255).astype(np.uint8)
    from_pair = policy.infer({**obs, "pano": pair})["actions"]
    from_erp = policy.infer({**obs, "pano": erp})["actions"]
    np.testing.assert_array_equal(from_pair, from_erp)
    assert policy.metadata["pano_inputs"] == ["erp", "dual_fisheye"]
    assert policy.metadata["fisheye_fov_deg"] == pytest.approx(200.0)
    for bad, message in (
        (np.zeros((2, 24, 20, 3), np.uint8), r"dual fisheye must have shape \[2, S, S, 3\]"),
        (np.zeros((3, 24, 24, 3), np.uint8), r"\(3, 24, 24, 3\)"),
        (pair.astype(np.float32), "dtype uint8"),
    ):
        with pytest.raises(ObservationError, match=message):
            policy.infer({**obs, "pano": bad})


def test_checkpoints_from_before_direction_tokens_load_as_they_were_trained():
    # A run saved before ModelConfig.pano_token_directions existed has an adapter without the
    # three direction channels; its config must rebuild that adapter, not today's default.
    from panovla_jax.policy import model_config_from_meta

    model = dataclasses.asdict(support.MODEL)
    assert model.pop("pano_token_directions") is True
    old = model_config_from_meta({"config": {"model": model}})
    assert old.pano_token_directions is False
    new = model_config_from_meta({"config": {"model": dataclasses.asdict(support.MODEL)}})
    assert new == support.MODEL


def test_a_run_serves_with_its_own_state_inputs(tokenizer, tmp_path):
    # What the run's data config did to the state in training (hidden dims, the privileged
    # positions' scale) is what the loaded policy does in serving.
    base = support.train_config(tokenizer=tokenizer)
    data = dataclasses.replace(
        base.data, hidden_state=("base_x",), privileged_scale=0.1, hidden_cameras=("front",)
    )
    run = support.write_checkpoint(
        tmp_path / "run", dataclasses.replace(base, data=data),
        support.random_params(support.MODEL), support.norm_stats(), step=1,
    )  # fmt: skip
    loaded = policies.load_policy(str(run))
    assert loaded._input_transform.transform.hidden_state == ("base_x",)
    assert loaded._input_transform.transform.privileged_scale == 0.1
    assert loaded._input_transform.transform.hidden_cameras == ("front",)
    assert loaded.metadata["hidden_state"] == ["base_x"]
    assert loaded.metadata["hidden_cameras"] == ["front"]


def _load_a_run_of(model, tokenizer, tmp_path):
    """The policy served from a one-step checkpoint of `model` (random weights)."""
    base = support.train_config(tokenizer=tokenizer)
    run = support.write_checkpoint(
        tmp_path / "run", dataclasses.replace(base, model=model),
        support.random_params(model), support.norm_stats(), step=1,
    )  # fmt: skip
    return policies.load_policy(str(run))


def test_a_run_trained_without_the_state_in_its_prompt_serves_without_it(tokenizer, tmp_path):
    model = dataclasses.replace(support.MODEL, prompt_state=False, state_token=True)
    loaded = _load_a_run_of(model, tokenizer, tmp_path)
    prompt = loaded._input_transform.transform.tokenizer
    assert prompt.with_state is False
    ids_a, mask_a = prompt("move the pen", np.full(embodiment.STATE_DIM, -0.5, np.float32))
    ids_b, _ = prompt("move the pen", np.full(embodiment.STATE_DIM, 0.5, np.float32))
    np.testing.assert_array_equal(ids_a, ids_b)
    # ... and the tokenizer training builds from the same model config writes the same prompt.
    from data_pipeline.transforms import load_prompt_tokenizer

    train_prompt = load_prompt_tokenizer(
        tokenizer, model.max_token_len, with_state=model.prompt_state
    )
    state = np.zeros(embodiment.STATE_DIM, np.float32)
    np.testing.assert_array_equal(train_prompt("move the pen", state)[0], ids_a)
    assert mask_a.sum() < model.max_token_len


@pytest.mark.parametrize("method", ["pi05_pano", "pi05_stacked_pano"])
def test_a_run_with_its_own_panorama_size_loads_and_acts(tokenizer, tmp_path, method):
    # run.json and the checkpoint's meta store model.pano_image_size as a JSON list; loaded as
    # a list the ModelConfig is unhashable and the sampler's jit refused it (found evaluating a
    # kp_pi05_pano run: every such checkpoint failed to load).
    rows, cols = support.MODEL.pano_size
    model = dataclasses.replace(
        support.MODEL, method=method, siglip_variant="kp6x8d1", pano_image_size=(rows, cols)
    )
    loaded = _load_a_run_of(model, tokenizer, tmp_path)
    assert loaded.model.config.pano_image_size == (rows, cols)
    actions = loaded.infer(support.raw_observation(0))["actions"]
    assert actions.shape == (H, embodiment.ACTION_DIM) and np.all(np.isfinite(actions))


def test_a_privileged_run_refuses_an_observation_without_its_positions(tokenizer, tmp_path):
    # A privileged-state run fed no positions would see zeros there and act as if blind;
    # a run trained without them never learned those dims, so positions sent to it change
    # nothing.
    base = support.train_config(
        dataclasses.replace(support.MODEL, state_token=True), tokenizer=tokenizer
    )
    runs = {}
    for name, privileged in (("privileged", True), ("plain", False)):
        cfg = dataclasses.replace(
            base, data=dataclasses.replace(base.data, privileged_state=privileged)
        )
        runs[name] = policies.load_policy(
            str(support.write_checkpoint(
                tmp_path / name, cfg, support.random_params(cfg.model), support.norm_stats()
            ))
        )  # fmt: skip
    obs = support.raw_observation(0)
    pos = {**obs, "privileged": np.array([0.5, -0.2, 0.7, 0.1, 0.3, 0.7], np.float32)}
    with pytest.raises(ObservationError, match="'privileged' is missing"):
        runs["privileged"].infer(obs)
    assert np.isfinite(runs["privileged"].infer(pos)["actions"]).all()
    np.testing.assert_array_equal(
        runs["plain"].infer(pos)["actions"], runs["plain"].infer(obs)["actions"]
    )


def test_a_run_serves_images_as_its_training_set_stored_them(tokenizer, tmp_path):
    # A tiny policy trained on decoded JPEG frames read raw renders of the same scene
    # differently (a position estimate moved by up to 90 cm): serving stores each raw image
    # as the training set did and reads it back before the transforms.
    run = support.write_checkpoint(
        tmp_path / "run", support.train_config(tokenizer=tokenizer),
        support.random_params(support.MODEL), support.norm_stats(), step=1,
    )  # fmt: skip
    plain = policies.load_policy(str(run))  # its config names no dataset: images as they come
    assert plain.metadata["image_codec"] is None
    codec_file = run / policies.ASSETS / policies.IMAGE_CODEC_NAME
    codec_file.parent.mkdir(exist_ok=True)
    codec_file.write_text('{"image_format": "jpeg", "jpeg_quality": 50}')
    coded = policies.load_policy(str(run))
    # a codec file without a chroma sampling was written when every dataset was 4:2:0
    legacy = {"image_format": "jpeg", "jpeg_quality": 50, "jpeg_chroma": "420"}
    assert coded.metadata["image_codec"] == legacy
    assert coded.metadata["image_codec_source"] == str(codec_file)
    obs = support.raw_observation(0)
    stored = {
        **obs,
        "images": {c: roundtrip_image(v, "jpeg", 50, "420") for c, v in obs["images"].items()},
        "pano": roundtrip_image(obs["pano"], "jpeg", 50, "420"),
    }
    got = coded._input_transform(obs)
    want = plain._input_transform(stored)
    raw = plain._input_transform(obs)
    for c in obs["images"]:
        np.testing.assert_array_equal(got["images"][c], want["images"][c])
        assert not np.array_equal(got["images"][c], raw["images"][c])
    np.testing.assert_array_equal(got["pano"], want["pano"])
    # a lossless training set changes nothing
    codec_file.write_text('{"image_format": "png", "jpeg_quality": 95}')
    lossless = policies.load_policy(str(run))._input_transform(obs)
    for c in obs["images"]:
        np.testing.assert_array_equal(lossless["images"][c], raw["images"][c])
    # frames read back from a dataset (offline evaluation) are not stored a second time
    codec_file.write_text('{"image_format": "jpeg", "jpeg_quality": 50}')
    offline = policies.load_policy(str(run), images_as_stored=True)
    assert offline.metadata["image_codec"] is None
    for c in obs["images"]:
        np.testing.assert_array_equal(offline._input_transform(obs)["images"][c], raw["images"][c])
    codec_file.write_text('{"image_format": "jpeg", "jpeg_quality": 50, "jpeg_chroma": "444"}')
    full = policies.load_policy(str(run))._input_transform(obs)
    stored444 = {c: roundtrip_image(v, "jpeg", 50, "444") for c, v in obs["images"].items()}
    want = plain._input_transform({**obs, "images": stored444})
    for c in obs["images"]:
        np.testing.assert_array_equal(full["images"][c], want["images"][c])
        assert not np.array_equal(full["images"][c], got["images"][c])  # 4:4:4 is not 4:2:0
    codec_file.write_text('{"image_format": "jpeg", "jpeg_quality": 50, "jpeg_chroma": "411"}')
    with pytest.raises(policies.PolicyError, match=r"jpeg_chroma '411' unknown"):
        policies.load_policy(str(run))
    codec_file.write_text('{"image_format": "webp", "jpeg_quality": 95}')
    with pytest.raises(policies.PolicyError, match=r"image_codec.json: image_format 'webp'"):
        policies.load_policy(str(run))
