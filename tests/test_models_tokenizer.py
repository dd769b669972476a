import logging
import re

import numpy as np
import pytest

from panovla_jax import embodiment
from panovla_jax.models import tokenizer as tok

SENTENCES = [
    "Task: move the pen into the box, State: 12 255 0 128 7 99;\nAction: ",
    "Task: pick up the red cup and place it on the shelf, State: 3 4 5;\nAction: ",
    "open the drawer on the left",
    "drive to the kitchen table and grasp the bottle",
] * 10


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return tok.train_tiny_sentencepiece(tmp_path_factory.mktemp("sp") / "tiny", SENTENCES)


def test_discretize_state_edges():
    edges = np.linspace(-1, 1, 257)[:-1]
    state = np.array([-1.5, -1.0, -1.0 + 1e-9, -0.5, 0.0, 1e-9, 0.999, 1.0, 2.0])
    expected = np.clip(np.digitize(state, edges) - 1, 0, 255)
    got = tok.discretize_state(state)
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(got, [0, 0, 0, 64, 128, 128, 255, 255, 255])
    assert tok.discretize_state(np.zeros((2, 3, 17))).shape == (2, 3, 17)
    with pytest.raises(ValueError, match="non-finite"):
        tok.discretize_state(np.array([0.0, np.nan]))


def test_format_prompt_exact():
    prompt = tok.format_prompt("  pick_up the cup\nnow  ", [0, 17, 255])
    assert prompt == "Task: pick up the cup now, State: 0 17 255;\nAction: "


def test_tokenize_bos_padding_and_mask(model_path):
    tokenizer = tok.PromptTokenizer(model_path, max_len=200)
    state = np.linspace(-1, 1, embodiment.STATE_DIM)
    ids, mask = tokenizer.tokenize("move the pen into the box", state)
    assert ids.shape == (200,) and ids.dtype == np.int32
    assert mask.shape == (200,) and mask.dtype == bool
    n = int(mask.sum())
    assert ids[0] == tokenizer.bos_id == 2
    assert np.all(mask[:n]) and not np.any(mask[n:])  # a prefix of valid tokens
    assert np.all(ids[n:] == 0)
    expected_text = tok.format_prompt("move the pen into the box", tok.discretize_state(state))
    assert tokenizer.encode(expected_text) == ids[:n].tolist()
    assert tokenizer.decode(ids[1:n]) == expected_text  # identity normalisation keeps "\n"


def test_a_prompt_without_the_state_is_the_instruction_alone(model_path):
    assert tok.format_prompt(" move_the pen ", None) == "Task: move the pen;\nAction: "
    plain = tok.PromptTokenizer(model_path, max_len=64, with_state=False)
    with_state = tok.PromptTokenizer(model_path, max_len=64)
    a = plain.tokenize("move the pen into the box", np.full(embodiment.STATE_DIM, -0.9))
    b = plain.tokenize("move the pen into the box", np.full(embodiment.STATE_DIM, 0.7))
    # The state no longer reaches the text: two states, one prompt, and far fewer tokens.
    np.testing.assert_array_equal(a[0], b[0])
    full = with_state.tokenize("move the pen into the box", np.full(embodiment.STATE_DIM, 0.7))
    assert a[1].sum() + embodiment.STATE_DIM <= full[1].sum()
    assert plain.decode(a[0][1 : a[1].sum()]) == "Task: move the pen into the box;\nAction: "
    with pytest.raises(ValueError, match="state must be"):
        plain.tokenize("move the pen", np.zeros((2, 3)))


def test_strict_refusal_says_whether_the_state_was_counted(model_path):
    plain = tok.PromptTokenizer(model_path, max_len=4, strict=True, with_state=False)
    with pytest.raises(tok.PromptTooLong) as err:
        plain.tokenize("move the pen into the box", np.zeros(embodiment.STATE_DIM))
    assert "with the state" not in str(err.value) and "at most 4" in str(err.value)


def test_tokenize_truncates_with_warning(model_path, caplog):
    tokenizer = tok.PromptTokenizer(model_path, max_len=12)
    state = np.zeros(embodiment.STATE_DIM)
    full = tokenizer.encode(tok.format_prompt("move the pen", tok.discretize_state(state)))
    assert len(full) > 12
    with caplog.at_level(logging.WARNING, logger=tok.__name__):
        ids, mask = tokenizer.tokenize("move the pen", state)
    assert "truncating" in caplog.text
    assert mask.all() and ids.tolist() == full[:12]


def test_tokenize_batch(model_path):
    tokenizer = tok.PromptTokenizer(model_path, max_len=64)
    states = np.array([[0.1, -0.2], [0.9, 0.3]])
    ids, mask = tokenizer.tokenize_batch(["open the drawer", "grasp the bottle"], states)
    assert ids.shape == (2, 64) and mask.shape == (2, 64)
    for row, (text, state) in enumerate(zip(["open the drawer", "grasp the bottle"], states)):
        one_ids, one_mask = tokenizer.tokenize(text, state)
        np.testing.assert_array_equal(ids[row], one_ids)
        np.testing.assert_array_equal(mask[row], one_mask)
    with pytest.raises(ValueError, match="instructions need states"):
        tokenizer.tokenize_batch(["a"], states)


def test_missing_model_names_path(tmp_path):
    missing = tmp_path / "nope" / "tokenizer.model"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        tok.PromptTokenizer(missing)
