"""Norm stats: equal to numpy's percentiles of the same (state, relative chunk) data."""

import json

import numpy as np
import pytest

from data_pipeline import Dataset, DatasetWriter
from data_pipeline.stats import compute_norm_stats, main
from data_pipeline.synthetic import synthetic_episode
from data_pipeline.transforms import load_norm_stats
from panovla_jax import embodiment

HORIZON = 6


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    rng = np.random.default_rng(11)
    root = tmp_path_factory.mktemp("stats") / "ds"
    eps = [synthetic_episode(rng, num_frames=int(rng.integers(5, 40))) for _ in range(5)]
    with DatasetWriter(root, shard_size=23) as w:
        for ep in eps:
            w.add_episode(ep)
    return root, eps


def _expected_rows(eps, horizon):
    states, actions = [], []
    for ep in eps:
        t = ep.num_frames
        states.append(ep.state)
        for start in range(t):
            for k in range(horizon):
                if start + k < t:
                    row = ep.action[start + k].copy()
                    row[embodiment.ACTION.arm] -= ep.state[start, embodiment.STATE.arm]
                    actions.append(row)
    return np.concatenate(states), np.stack(actions)


def test_norm_stats_equal_numpy_percentiles(dataset):
    root, eps = dataset
    stats = compute_norm_stats(Dataset(root), action_horizon=HORIZON, progress=False)
    state_rows, action_rows = _expected_rows(eps, HORIZON)
    continuous = ~embodiment.BINARY_MASK
    for key, rows in (("state", state_rows), ("actions", action_rows)):
        st = stats[key]
        q01, q99 = np.percentile(rows, [1, 99], axis=0)
        wide = continuous & (q99 - q01 >= 1e-2)
        assert wide.sum() >= 12, key  # the arm dims at least are genuinely spread
        assert np.allclose(st.q01[wide], q01[wide], rtol=1e-5, atol=1e-6), key
        assert np.allclose(st.q99[wide], q99[wide], rtol=1e-5, atol=1e-6), key
        assert np.allclose(st.mean, rows.mean(0), atol=1e-5), key
        assert np.allclose(st.std, np.maximum(rows.std(0), 1e-6), rtol=1e-4, atol=1e-6), key
        assert (st.q01[embodiment.BINARY_MASK] == 0).all() and (
            st.q99[embodiment.BINARY_MASK] == 1
        ).all()
        narrow = continuous & ~wide
        assert np.allclose(st.q99[narrow] - st.q01[narrow], 1e-2, atol=1e-6)


def test_cli_writes_openpi_layout_beside_the_manifest(dataset, capsys):
    root, _ = dataset
    assert main([str(root), "--action-horizon", str(HORIZON)]) == 0
    obj = json.loads((root / "norm_stats.json").read_text())
    assert set(obj) == {"norm_stats"}
    assert set(obj["norm_stats"]) == {"state", "actions"}
    assert set(obj["norm_stats"]["actions"]) == {"mean", "std", "q01", "q99"}
    loaded = load_norm_stats(root / "norm_stats.json")
    direct = compute_norm_stats(Dataset(root), action_horizon=HORIZON, progress=False)
    assert np.allclose(loaded["actions"].q99, direct["actions"].q99)
    assert "left_joint1_target" in capsys.readouterr().out


def test_cli_error_is_a_message(tmp_path, capsys):
    assert main([str(tmp_path)]) == 1
    assert "no manifest" in capsys.readouterr().err


def test_stats_never_replace_good_statistics_with_non_finite_ones(tmp_path, capsys):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_data_writer import _rewrite_record

    root = tmp_path / "ds"
    with DatasetWriter(root) as w:
        w.add_episode(synthetic_episode(np.random.default_rng(0), num_frames=20))
    assert main([str(root)]) == 0
    good = (root / "norm_stats.json").read_bytes()

    def inf_action(fr):
        fr["action"] = fr["action"].copy()
        fr["action"][embodiment.ACTION.index("base_vx")] = np.inf

    _rewrite_record(root, 3, inf_action)
    capsys.readouterr()
    assert main([str(root)]) == 1
    err = capsys.readouterr().err
    assert "record 3" in err and "base_vx" in err and "Traceback" not in err
    assert (root / "norm_stats.json").read_bytes() == good
