"""Scripted-expert Move Pen episodes for the tests of the tools that read recorded data."""

from experiments import collect


def collect_move_pen(tmp_path_factory, name: str, image_size: int, pano_height: int = 8):
    """Three Move Pen episodes (one per setting) under a fresh temporary folder; → the root."""
    root = tmp_path_factory.mktemp(name) / "data"
    argv = ["--task", "move_pen", "--episodes", "3", "--out", str(root),
            "--image-size", str(image_size), "--pano-height", str(pano_height)]  # fmt: skip
    assert collect.main(argv) == 0
    return root
