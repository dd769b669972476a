"""`experiments.pixel_coverage`: the objects' pixel counts per camera and size along recorded
expert episodes, and its refusals of bad input."""

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))
import expert_episodes  # noqa: E402

from experiments import pixel_coverage  # noqa: E402
from panovla_jax import embodiment


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return expert_episodes.collect_move_pen(tmp_path_factory, "cov", image_size=8)


def test_counts_grow_with_resolution_and_the_wrist_sees_the_pen_at_the_reach(data, tmp_path):
    out = tmp_path / "cov.json"
    argv = ["--data", str(data), "--task", "move_pen", "--per-setting", "1", "--sizes", "16,32",
            "--pano-heights", "16,32", "--every", "12", "--out", str(out)]  # fmt: skip
    assert pixel_coverage.main(argv) == 0
    result = json.loads(out.read_text())
    counts = result["counts"]
    assert set(counts) == {"front", "left", "right"}
    cams = [*embodiment.LOCAL_CAMERAS, embodiment.PANO_CAMERA]
    for views in counts.values():
        assert set(views) == {f"{c}@{s}" for c in cams for s in (16, 32)}
        lo, hi = views["right_wrist@16"]["pen"], views["right_wrist@32"]["pen"]
        assert len(lo) == len(hi) > 1  # the same frames at both sizes
        # The right gripper takes the pen, so its camera sees it during the reach, and four
        # times the pixels cover it about four times over.
        assert max(hi) > 0
        assert 2 * sum(lo) <= sum(hi) <= 8 * sum(lo) + 8
    rows = result["rows"]
    assert {r["class"] for r in rows} == {"pen", "holder"}
    assert all(0.0 <= r["visible"] <= 1.0 for r in rows)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--sizes", "16,32", "--pano-heights", "16"], "--pano-heights 1"),
        (["--classes", "pen,cup"], "['cup']"),
    ],
)
def test_bad_arguments_are_one_line_errors(data, extra, message, capsys):
    with pytest.raises(SystemExit) as e:
        pixel_coverage.main(["--data", str(data), "--task", "move_pen", *extra])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_too_few_episodes_is_a_message(data, tmp_path, capsys):
    argv = ["--data", str(data), "--task", "move_pen", "--per-setting", "2"]
    assert pixel_coverage.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "front: 1" in err
    assert pixel_coverage.main(["--data", str(tmp_path / "none"), "--task", "move_pen"]) == 2
    assert "error:" in capsys.readouterr().err
