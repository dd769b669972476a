"""Importing a public π0.5 checkpoint (a tiny one written in the public layout): the result is
a training-layout checkpoint that serve loads, whose shared leaves are the public ones (action
projections permuted by the dim map), with the norm stats picked by the same map; checkpoints
and norm stats that do not fit are refused with the reason."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from flax import traverse_util

from experiments import import_pi05
from experiments.policies import load_policy
from panovla_jax import embodiment
from panovla_jax.models import encoder_checkpoint, pi05_weights
from panovla_jax.training import checkpoint

sys.path.insert(0, str(Path(__file__).parent))
import serving_support as support  # noqa: E402

PUBLIC_DIM = support.MODEL.action_dim
DIM_MAP = tuple(range(15, 32))  # our 17 dims taken from the public dims 15..31


def _stats_json(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-2, 0, n)
    hi = lo + rng.uniform(0.5, 2, n)
    return {"mean": ((lo + hi) / 2).tolist(), "std": (hi - lo).tolist(),
            "q01": lo.tolist(), "q99": hi.tolist()}  # fmt: skip


def _write_norm_stats(path: Path, n: int) -> Path:
    path.write_text(json.dumps({"norm_stats": {"state": _stats_json(n, 1),
                                               "actions": _stats_json(n, 2)}}))  # fmt: skip
    return path


@pytest.fixture(scope="module")
def public(tmp_path_factory):
    """A tiny π0.5 checkpoint (two Gemma experts + SigLIP + projections) in the public layout,
    its 32-D norm stats, a tokenizer, a pretrained panorama encoder and the target config."""
    root = tmp_path_factory.mktemp("public")
    params = support.random_params(dataclasses.replace(support.MODEL, method="pi05"), seed=7)
    pi05_weights.save_params_in_public_layout(root / "params", params)
    encoder = support.random_params(support.MODEL, seed=8)["pano_encoder"]
    encoder_checkpoint.save(root / "encoder", encoder, {"variant": "tiny"})
    cfg = dataclasses.replace(support.train_config(), pano_encoder=str(root / "encoder"))
    (root / "config.json").write_text(cfg.to_json())
    return {
        "root": root,
        "params": params,
        "encoder": encoder,
        "norm_stats": _write_norm_stats(root / "norm_stats.json", PUBLIC_DIM),
        "tokenizer": support.make_tokenizer(root),
        "config": root / "config.json",
    }


def _argv(public, out, **overrides):
    args = {
        "--params": str(public["root"] / "params"),
        "--norm-stats": str(public["norm_stats"]),
        "--config": str(public["config"]),
        "--out": str(out),
        **overrides,
    }
    return [x for kv in args.items() for x in kv]


# With the slow tests (2026-12-24: make test took 652-666 s on the VM, over its 10-minute bound).
@pytest.mark.slow
def test_import_gives_a_servable_checkpoint_of_the_public_weights(public, tmp_path, capsys):
    out = tmp_path / "run"
    spec = f"{DIM_MAP[0]}-{DIM_MAP[-1]}"
    argv = _argv(public, out, **{"--dim-map": spec, "--tokenizer": str(public["tokenizer"])})
    assert import_pi05.main(argv) == 0
    printed = capsys.readouterr().out
    assert "PaliGemma/llm expert 2" in printed and "pano_adapter" in printed

    params, meta = checkpoint.load_for_inference(out / "checkpoints")
    assert meta["step"] == 0 and meta["imported_from"]["dim_map"] == list(DIM_MAP)
    got = traverse_util.flatten_dict(params, sep="/")
    want = traverse_util.flatten_dict(public["params"], sep="/")
    perm = pi05_weights.action_permutation(DIM_MAP, PUBLIC_DIM)
    assert sorted(perm) == list(range(PUBLIC_DIM))
    for path, value in want.items():
        value = np.asarray(value)
        if path == "action_in_proj/kernel":
            value = value[perm]
        elif path == "action_out_proj/kernel":
            value = value[:, perm]
        elif path == "action_out_proj/bias":
            value = value[perm]
        np.testing.assert_array_equal(np.asarray(got[path]), value, err_msg=path)
    # Our dim i is the public dim DIM_MAP[i]: the projection rows say so directly.
    np.testing.assert_array_equal(
        np.asarray(got["action_in_proj/kernel"])[: embodiment.ACTION_DIM],
        np.asarray(public["params"]["action_in_proj"]["kernel"])[list(DIM_MAP)],
    )
    # The pretrained panorama encoder came in; the panorama expert and adapter are fresh.
    for path, value in traverse_util.flatten_dict(public["encoder"], sep="/").items():
        np.testing.assert_array_equal(np.asarray(got[f"pano_encoder/{path}"]), value)
    fresh = meta["imported_from"]["fresh_leaves"]
    assert fresh and all(p.startswith(("PaliGemma/llm", "pano_adapter")) for p in fresh)
    assert all("_2" in p for p in fresh if p.startswith("PaliGemma/llm"))
    assert all(np.isfinite(np.asarray(got[p])).all() for p in fresh)

    stats = json.loads(public["norm_stats"].read_text())["norm_stats"]
    for key in ("state", "actions"):
        for field in ("mean", "std", "q01", "q99"):
            np.testing.assert_allclose(
                meta["norm_stats"][key][field],
                np.asarray(stats[key][field], np.float32)[list(DIM_MAP)],
                rtol=1e-6,
            )
    assert (out / "assets" / "tokenizer.model").is_file()

    # serve's loader finds config, norm stats and tokenizer in the run and answers requests.
    policy = load_policy(str(out))
    assert policy.metadata["tokenizer_source"].endswith("assets/tokenizer.model")
    actions = policy.infer(support.raw_observation(0))["actions"]
    assert actions.shape == (support.MODEL.action_horizon, embodiment.ACTION_DIM)
    assert np.isfinite(actions).all()


def _public_variant(public, root: Path, edit) -> Path:
    params = _copy_tree(public["params"])
    edit(params)
    pi05_weights.save_params_in_public_layout(root / "params", params)
    return root / "params"


def _copy_tree(tree):
    return traverse_util.unflatten_dict(
        {k: np.array(v) for k, v in traverse_util.flatten_dict(tree).items()}
    )


def _narrow_actions(params):
    width = params["action_in_proj"]["kernel"].shape[1]
    params["action_in_proj"]["kernel"] = np.zeros((24, width), np.float32)
    params["action_out_proj"]["kernel"] = np.zeros((width, 24), np.float32)
    params["action_out_proj"]["bias"] = np.zeros(24, np.float32)


def _wrong_leaf(params):
    params["time_mlp_in"]["kernel"] = np.zeros((5, 7), np.float32)


@pytest.mark.parametrize(
    "case, expected",
    [
        ("norm stats too short", ["[state]", "16-D", "--dim-map", "public dim 16"]),
        ("norm stats too long", ["40-D", "longer than", "32-D"]),
        ("24-D checkpoint", ["24-D", "action_dim=32"]),
        ("wrong leaf shape", ["time_mlp_in/kernel", "(5, 7)"]),
        ("dim map of 16", ["16 public dims", "17"]),
        ("dim map repeats", ["repeats", "[3]"]),
        ("dim map outside", ["[40]", "outside"]),
    ],
)
def test_mismatches_are_refused_with_the_reason(public, tmp_path, capsys, case, expected):
    overrides = {}
    if case == "norm stats too short":
        overrides["--norm-stats"] = str(_write_norm_stats(tmp_path / "ns.json", 16))
    elif case == "norm stats too long":
        overrides["--norm-stats"] = str(_write_norm_stats(tmp_path / "ns.json", 40))
    elif case == "24-D checkpoint":
        overrides["--params"] = str(_public_variant(public, tmp_path, _narrow_actions))
    elif case == "wrong leaf shape":
        overrides["--params"] = str(_public_variant(public, tmp_path, _wrong_leaf))
    elif case == "dim map of 16":
        overrides["--dim-map"] = "0-15"
    elif case == "dim map repeats":
        overrides["--dim-map"] = "0-15,3"
    elif case == "dim map outside":
        overrides["--dim-map"] = "0-15,40"
    out = tmp_path / "run"
    assert import_pi05.main(_argv(public, out, **overrides)) == 1
    err = capsys.readouterr().err
    for part in expected:
        assert part in err, (case, err)
    assert not (out / "checkpoints").exists(), "nothing is written for a refused import"
