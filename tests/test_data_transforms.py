"""Transforms between frames and model inputs: chunks, relative actions, normalisation, images."""

import numpy as np
import pytest

from data_pipeline.stats import summarize
from data_pipeline.transforms import (
    AugmentConfig,
    InputTransform,
    NormStats,
    OutputTransform,
    chunk_actions,
    color_jitter,
    crop_rotate,
    pad_last,
    quantile_normalize,
    quantile_unnormalize,
    resize_with_pad,
)
from panovla_jax import embodiment


def _stats(rng, n=500):
    state = rng.normal(size=(n, 17)).astype(np.float32)
    actions = rng.normal(size=(n, 17)).astype(np.float32)
    state[:, embodiment.STATE.gripper] = rng.integers(0, 2, (n, 2))
    actions[:, embodiment.ACTION.gripper] = rng.integers(0, 2, (n, 2))
    return {
        "state": summarize(state, embodiment.BINARY_MASK),
        "actions": summarize(actions, embodiment.BINARY_MASK),
    }


def test_chunk_pads_by_repeating_the_last_action_with_a_mask():
    actions = np.arange(10 * 17, dtype=np.float32).reshape(10, 17)
    chunk, valid = chunk_actions(actions, 0, 4)
    assert np.array_equal(chunk, actions[:4]) and valid.all()
    chunk, valid = chunk_actions(actions, 7, 5)
    assert np.array_equal(chunk[:3], actions[7:10])
    assert np.array_equal(chunk[3:], np.stack([actions[9]] * 2))
    assert valid.tolist() == [True, True, True, False, False]
    chunk, valid = chunk_actions(actions, 9, 32)
    assert chunk.shape == (32, 17) and valid.sum() == 1 and (chunk == actions[9]).all()
    with pytest.raises(IndexError):
        chunk_actions(actions, 10, 4)


def test_relative_and_absolute_invert_and_touch_only_the_arm():
    rng = np.random.default_rng(0)
    actions = rng.normal(size=(3, 32, 17)).astype(np.float32)
    state = rng.normal(size=(3, 17)).astype(np.float32)
    rel = embodiment.to_relative(actions, state)
    assert np.allclose(
        rel[..., embodiment.ACTION.arm], actions[..., embodiment.ACTION.arm] - state[:, None, :12]
    )
    keep = ~embodiment.RELATIVE_ACTION_MASK
    assert np.array_equal(rel[..., keep], actions[..., keep])
    assert np.allclose(embodiment.to_absolute(rel, state), actions, atol=1e-6)


def test_quantile_normalisation_inverts_and_maps_grippers_to_plus_minus_one():
    rng = np.random.default_rng(1)
    stats = _stats(rng)["actions"]
    x = rng.normal(size=(64, 17)).astype(np.float32)
    x[:, embodiment.ACTION.gripper] = rng.integers(0, 2, (64, 2))
    y = quantile_normalize(x, stats)
    assert np.allclose(quantile_unnormalize(y, stats), x, atol=1e-5)
    g = y[:, embodiment.ACTION.gripper]
    assert np.allclose(np.abs(g), 1.0, atol=1e-5)
    # The quantiles themselves land on -1 and 1.
    assert np.allclose(quantile_normalize(stats.q01, stats), -1, atol=1e-5)
    assert np.allclose(quantile_normalize(stats.q99, stats), 1, atol=1e-4)


def test_degenerate_range_is_widened():
    x = np.zeros((100, 17), np.float32)
    x[:, 0] = 0.25  # a constant dim
    st = summarize(x, embodiment.BINARY_MASK)
    assert (st.q99 - st.q01 >= 1e-2 - 1e-7).all()
    assert np.allclose(quantile_normalize(x, st)[:, 0], 0.0, atol=1e-3)
    assert (st.std > 0).all()


def test_resize_with_pad_keeps_aspect_and_centres():
    img = np.full((20, 40, 3), 200, np.uint8)
    out = resize_with_pad(img, 32, 32)
    assert out.shape == (32, 32, 3)
    assert (out[8:24] == 200).all() and (out[:8] == 0).all() and (out[24:] == 0).all()


def test_augmentations_are_deterministic_under_a_seed():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
    cfg = AugmentConfig()
    a = crop_rotate(img, np.random.default_rng(7), cfg)
    b = crop_rotate(img, np.random.default_rng(7), cfg)
    c = crop_rotate(img, np.random.default_rng(8), cfg)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    j1 = color_jitter(img, np.random.default_rng(7), cfg)
    assert np.array_equal(j1, color_jitter(img, np.random.default_rng(7), cfg))
    assert not np.array_equal(j1, img)


def _raw(rng, cams=embodiment.LOCAL_CAMERAS):
    return {
        "images": {c: rng.integers(0, 255, (24, 32, 3), dtype=np.uint8) for c in cams},
        "pano": rng.integers(0, 255, (16, 32, 3), dtype=np.uint8),
        "state": rng.normal(size=17).astype(np.float32),
        "actions": rng.normal(size=(8, 17)).astype(np.float32),
        "action_mask": np.array([True] * 6 + [False] * 2),
        "instruction": "pick up the pen",
    }


def test_input_transform_builds_model_sample_and_output_transform_inverts_it():
    rng = np.random.default_rng(3)
    stats = _stats(rng)
    seen = {}

    def tokenizer(text, state_norm):
        seen["args"] = (text, state_norm)
        return np.arange(6, dtype=np.int32), np.array([1, 1, 1, 1, 0, 0], bool)

    tf = InputTransform(
        norm_stats=stats,
        image_size=(32, 32),
        pano_size=(8, 16),
        model_action_dim=32,
        tokenizer=tokenizer,
    )
    raw = _raw(rng, cams=("front", "right_wrist"))
    out = tf(raw)
    obs = out["observation"]
    assert set(obs["images"]) == set(embodiment.LOCAL_CAMERAS)
    assert (
        obs["images"]["front"].shape == (32, 32, 3) and obs["images"]["front"].dtype == np.float32
    )
    assert obs["images"]["front"].min() >= -1 and obs["images"]["front"].max() <= 1
    assert obs["image_masks"] == {"front": True, "left_wrist": False, "right_wrist": True}
    assert (obs["images"]["left_wrist"] == -1).all()
    assert obs["pano"].shape == (8, 16, 3) and obs["pano_mask"]
    assert obs["state"].shape == (32,) and (obs["state"][17:] == 0).all()
    assert seen["args"][0] == "pick up the pen"
    assert np.allclose(seen["args"][1], obs["state"][:17])
    assert obs["tokenized_prompt"].dtype == np.int32 and obs["tokenized_prompt_mask"].dtype == bool
    assert out["actions"].shape == (8, 32) and (out["actions"][:, 17:] == 0).all()
    assert out["action_mask"].tolist() == raw["action_mask"].tolist()
    back = OutputTransform(stats)(out["actions"], raw["state"])
    assert np.allclose(back, raw["actions"], atol=1e-4)

    # Serving: an observation without actions yields only the observation.
    served = tf({k: v for k, v in raw.items() if k not in ("actions", "action_mask")})
    assert set(served) == {"observation"}
    assert np.array_equal(served["observation"]["state"], obs["state"])


def test_hidden_state_dims_never_reach_the_model_but_the_actions_stay_true():
    rng = np.random.default_rng(6)
    stats = _stats(rng)
    prompts = []

    def tokenizer(text, state_norm):
        prompts.append(np.array(state_norm))
        return np.zeros(4, np.int32), np.ones(4, bool)

    hidden = ("base_x", "base_y", "base_theta")
    tf = InputTransform(norm_stats=stats, image_size=(16, 16), pano_size=(8, 16),
                        tokenizer=tokenizer, hidden_state=hidden)  # fmt: skip
    raw = _raw(rng)
    moved = dict(raw, state=raw["state"].copy())
    moved["state"][embodiment.STATE.base] += np.array([0.7, -0.4, 0.3], np.float32)
    a, b = tf(raw), tf(moved)
    # The odometry is invisible to the model: the same state vector and the same prompt.
    assert np.array_equal(a["observation"]["state"], b["observation"]["state"])
    assert (a["observation"]["state"][embodiment.STATE.base] == 0).all()
    assert np.array_equal(prompts[0], prompts[1])
    # The visible dims are as without hiding, and the actions are converted with the true state.
    plain = InputTransform(norm_stats=stats, image_size=(16, 16), pano_size=(8, 16))(raw)
    arm = embodiment.STATE.arm
    assert np.array_equal(a["observation"]["state"][arm], plain["observation"]["state"][arm])
    assert np.array_equal(a["actions"], plain["actions"])
    back = OutputTransform(stats)(a["actions"], raw["state"])
    assert np.allclose(back, raw["actions"], atol=1e-4)
    with pytest.raises(ValueError, match="'odometry'.*not state dims"):
        InputTransform(norm_stats=stats, hidden_state=("odometry",))


def test_hidden_cameras_reach_the_model_as_missing_views_whatever_they_show():
    rng = np.random.default_rng(8)
    stats = _stats(rng)
    hidden = ("front", "right_wrist")
    tf = InputTransform(norm_stats=stats, image_size=(16, 16), pano_size=(8, 16),
                        hidden_cameras=hidden)  # fmt: skip
    raw = _raw(rng)
    other = dict(raw, images={c: 255 - v for c, v in raw["images"].items()})
    a, b = tf(raw)["observation"], tf(other)["observation"]
    for cam in hidden:
        # Masked out of attention and filled as a camera that was never recorded.
        assert not a["image_masks"][cam]
        assert (a["images"][cam] == -1).all() and (b["images"][cam] == -1).all()
    # The visible wrist view is the plain transform's.
    plain = InputTransform(norm_stats=stats, image_size=(16, 16), pano_size=(8, 16))(raw)
    assert a["image_masks"]["left_wrist"]
    assert np.array_equal(a["images"]["left_wrist"], plain["observation"]["images"]["left_wrist"])
    assert not np.array_equal(a["images"]["left_wrist"], b["images"]["left_wrist"])
    with pytest.raises(ValueError, match="'wrist'.*not local cameras"):
        InputTransform(norm_stats=stats, hidden_cameras=("wrist",))


def test_privileged_positions_fill_the_padding_in_units_of_the_scale():
    rng = np.random.default_rng(7)
    stats = _stats(rng)
    raw = dict(_raw(rng), privileged=np.array([0.527, -0.148, 0.8], np.float32))
    kw = dict(norm_stats=stats, image_size=(16, 16), pano_size=(8, 16))
    metres = InputTransform(**kw)(raw)["observation"]["state"]
    deci = InputTransform(**kw, privileged_scale=0.1)(raw)["observation"]["state"]
    d = embodiment.STATE_DIM
    assert np.allclose(metres[d : d + 3], raw["privileged"])
    assert np.allclose(deci[d : d + 3], raw["privileged"] * 10)
    # The robot's own state and everything past the positions are untouched.
    assert np.array_equal(deci[:d], metres[:d]) and (deci[d + 3 :] == 0).all()
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="privileged_scale must be > 0"):
            InputTransform(**kw, privileged_scale=bad)


def test_augmented_transform_leaves_geometry_of_wrist_and_pano_alone():
    rng = np.random.default_rng(4)
    stats = _stats(rng)
    raw = _raw(rng)
    plain = InputTransform(norm_stats=stats, image_size=(32, 32), pano_size=(16, 32))
    aug = InputTransform(
        norm_stats=stats, image_size=(32, 32), pano_size=(16, 32), augment=AugmentConfig()
    )
    a = aug(raw, np.random.default_rng(0))
    assert np.array_equal(
        a["observation"]["images"]["front"],
        aug(raw, np.random.default_rng(0))["observation"]["images"]["front"],
    )
    p = plain(raw)

    # Colour jitter keeps where bright and dark pixels are; crop/rotate does not.
    def rank_corr(x, y):
        x, y = x.mean(-1).ravel(), y.mean(-1).ravel()
        return np.corrcoef(np.argsort(np.argsort(x)), np.argsort(np.argsort(y)))[0, 1]

    for key in ("left_wrist", "right_wrist"):
        assert rank_corr(a["observation"]["images"][key], p["observation"]["images"][key]) > 0.95
    assert rank_corr(a["observation"]["pano"], p["observation"]["pano"]) > 0.95
    assert rank_corr(a["observation"]["images"]["front"], p["observation"]["images"]["front"]) < 0.9


def test_config_errors_are_messages():
    rng = np.random.default_rng(5)
    with pytest.raises(ValueError, match=r"\(H, 2H\)"):
        InputTransform(norm_stats=_stats(rng), pano_size=(16, 16))
    with pytest.raises(ValueError, match="'actions'"):
        InputTransform(norm_stats={"state": _stats(rng)["state"]})
    with pytest.raises(ValueError, match="pad a 17-D"):
        pad_last(np.zeros(17), 8)
    with pytest.raises(ValueError, match="missing field 'q99'"):
        NormStats.from_json({"mean": [0], "std": [1], "q01": [0]})


def test_decode_reduction_never_goes_below_the_model_resolution():
    from data_pipeline.transforms import decode_reduction

    assert decode_reduction((480, 640), (224, 224), keep_aspect=True) == 2  # fits 168x224
    assert decode_reduction((1080, 1920), (224, 224), keep_aspect=True) == 8
    assert decode_reduction((512, 1024), (224, 448), keep_aspect=False) == 2
    assert decode_reduction((256, 512), (224, 448), keep_aspect=False) == 1
    assert decode_reduction((32, 32), (224, 224), keep_aspect=True) == 1
