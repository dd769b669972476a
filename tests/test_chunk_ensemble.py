"""Temporal ensembling of overlapping chunks: each step's action is the weighted mean of the
live predictions for it, the oldest weighted most."""

import numpy as np
import pytest

from panovla_jax.chunk_ensemble import TemporalEnsemble


def _chunk(value, n=2, h=4, d=3):
    return np.full((n, h, d), value, np.float64)


def test_one_chunk_is_executed_as_it_is():
    ens = TemporalEnsemble(0.01)
    chunk = np.arange(2 * 4 * 3, dtype=np.float64).reshape(2, 4, 3)
    ens.add(10, chunk)
    for j in range(4):
        assert np.array_equal(ens.action(10 + j), chunk[:, j])


def test_overlapping_chunks_are_averaged_oldest_first():
    ens = TemporalEnsemble(np.log(2.0))  # weights 1, 1/2, 1/4 from the oldest
    ens.add(0, _chunk(0.0))
    ens.add(1, _chunk(3.0))
    assert np.allclose(ens.action(0), 0.0)  # only the first chunk covers step 0
    assert np.allclose(ens.action(1), (1 * 0.0 + 0.5 * 3.0) / 1.5)
    ens.add(2, _chunk(7.0))
    assert np.allclose(ens.action(3), (0.0 + 0.5 * 3.0 + 0.25 * 7.0) / 1.75)
    # Step 4 is past the first chunk (steps 0..3): it no longer votes.
    assert np.allclose(ens.action(4), (3.0 + 0.5 * 7.0) / 1.5)
    # Decay 0 is the plain mean; a gripper vote stays in [0, 1] for clip_action to round.
    flat = TemporalEnsemble(0.0)
    flat.add(0, _chunk(1.0))
    flat.add(0, _chunk(0.0))
    assert np.allclose(flat.action(2), 0.5)
    # A negative decay weights the newest most.
    newest = TemporalEnsemble(-np.log(3.0))  # weights 1, 3 from the oldest
    newest.add(0, _chunk(0.0))
    newest.add(1, _chunk(4.0))
    assert np.allclose(newest.action(1), 3.0)


def test_a_step_no_chunk_covers_and_bad_chunks_are_refused():
    ens = TemporalEnsemble(0.01)
    ens.add(0, _chunk(1.0, h=2))
    with pytest.raises(ValueError, match="no chunk predicts step 5"):
        ens.action(5)
    with pytest.raises(ValueError, match=r"\[n, H, d\]"):
        ens.add(6, np.zeros((4, 3)))
    ens.add(6, _chunk(1.0))
    with pytest.raises(ValueError, match="after one for step 6"):
        ens.add(3, _chunk(1.0))
    with pytest.raises(ValueError, match="shape"):
        ens.add(7, _chunk(1.0, n=3))
    with pytest.raises(ValueError, match="decay"):
        TemporalEnsemble(float("nan"))
