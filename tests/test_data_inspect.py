"""The inspect CLI: prints the dataset summary and writes a contact sheet of one episode."""

import numpy as np

from data_pipeline import DatasetWriter
from data_pipeline.inspect import main
from data_pipeline.synthetic import synthetic_episode


def test_inspect_prints_summary_and_writes_contact_sheet(tmp_path, capsys):
    import cv2

    rng = np.random.default_rng(0)
    root = tmp_path / "ds"
    with DatasetWriter(root) as w:
        w.add_episode(synthetic_episode(rng, num_frames=12, task="move_block", extras=True))
        w.add_episode(synthetic_episode(rng, num_frames=9, task="wipe_table", extras=True))
    out = tmp_path / "sheet.png"
    assert main([str(root), "--episode", "1", "--out", str(out), "--columns", "4"]) == 0
    text = capsys.readouterr().out
    assert "episodes  2   frames 21" in text
    assert "move_block: 1, wipe_table: 1" in text
    assert "frame 20 (episode 1" in text
    assert "extra   pano_depth" in text
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 400
    assert main([str(root), "--episode", "5"]) == 2
    assert main([str(tmp_path / "missing")]) == 1
    assert "no manifest" in capsys.readouterr().err
