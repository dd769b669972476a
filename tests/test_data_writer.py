"""Episode schema, writer and reader: round trips, append, rejection, corruption."""

import json
import shutil

import numpy as np
import pytest

from data_pipeline import Dataset, DatasetError, DatasetWriter, EpisodeError
from data_pipeline.manifest import MANIFEST_NAME
from data_pipeline.synthetic import synthetic_episode
from panovla_jax import embodiment


def _episodes(n, seed=0, **kw):
    rng = np.random.default_rng(seed)
    return [synthetic_episode(rng, num_frames=int(rng.integers(12, 30)), **kw) for _ in range(n)]


def _snapshot(root):
    return {p.name: p.read_bytes() for p in sorted(root.iterdir())}


def test_round_trip_arrays_exact_images_within_jpeg_tolerance(tmp_path):
    eps = _episodes(3, extras=True)
    # Not durable: shards are filled across episodes (durable writers end a shard per episode).
    with DatasetWriter(tmp_path / "ds", shard_size=17, durable=False) as w:
        assert [w.add_episode(e) for e in eps] == [0, 1, 2]
    ds = Dataset(tmp_path / "ds")
    assert ds.num_episodes == 3
    assert ds.num_frames == sum(e.num_frames for e in eps)
    assert len(ds.manifest["shards"]) == -(-ds.num_frames // 17)
    for i, ep in enumerate(eps):
        back = ds.episode(i)
        for field in ("state", "action", "timestamp"):
            got, want = getattr(back, field), getattr(ep, field)
            assert got.dtype == want.dtype and np.array_equal(got, want), field
        for name in ep.extras:
            assert np.array_equal(back.extras[name], ep.extras[name]), name
            assert back.extras[name].dtype == ep.extras[name].dtype
        for cam in embodiment.LOCAL_CAMERAS:
            err = np.abs(back.images[cam].astype(int) - ep.images[cam].astype(int))
            assert back.images[cam].shape == ep.images[cam].shape
            assert err.mean() < 3.0 and err.max() < 40, cam
        assert np.abs(back.pano.astype(int) - ep.pano.astype(int)).mean() < 3.0
        assert (back.instruction, back.task, back.spatial_setting) == (
            ep.instruction,
            ep.task,
            ep.spatial_setting,
        )
        assert back.stages == ep.stages and back.stage_frames == ep.stage_frames
    # Random access by global index agrees with the per-episode view.
    g = ds.episodes[2]["start"] + 5
    fr = ds.frame(g)
    assert (fr["episode_index"], fr["frame_index"]) == (2, 5)
    assert np.array_equal(fr["state"], eps[2].state[5])


def test_png_is_lossless_and_manifest_describes_the_dataset(tmp_path):
    (ep,) = _episodes(1)
    with DatasetWriter(tmp_path / "ds", image_format="png") as w:
        w.add_episode(ep)
    ds = Dataset(tmp_path / "ds")
    back = ds.episode(0)
    assert np.array_equal(back.images["front"], ep.images["front"])
    assert np.array_equal(back.pano, ep.pano)
    m = json.loads((tmp_path / "ds" / MANIFEST_NAME).read_text())
    assert m["fps"] == 25 and m["version"] == 1 and m["num_frames"] == ep.num_frames
    assert m["features"]["state"]["shape"] == [17]
    assert m["features"]["pano"]["shape"] == [16, 32, 3]
    assert m["features"]["images"]["left_wrist"]["shape"] == [32, 32, 3]
    assert m["shards"][0]["num_records"] == ep.num_frames
    entry = m["episodes"][0]
    assert entry["start"] == 0 and entry["length"] == ep.num_frames
    assert entry["stage_frames"] == list(ep.stage_frames)


def _is_blue(img):
    rgb = img.astype(int)
    return (rgb[..., 2] > rgb[..., 0] + 40) & (rgb[..., 2] > rgb[..., 1] + 40)


def test_jpeg_keeps_a_thin_targets_colour_and_an_append_keeps_the_datasets_chroma(tmp_path):
    # A blue line one pixel wide on brown, as Move Pen's pen looks in a 28^2 front view:
    # 4:4:4 chroma (the default) keeps it blue; 4:2:0, what datasets used before, does not.
    (ep,) = _episodes(1, image_size=(28, 28))
    ep.images["front"][:] = (120, 80, 50)
    ep.images["front"][:, 10:20, 13] = (30, 40, 200)
    line = np.zeros((28, 28), bool)
    line[10:20, 13] = True
    for chroma, kept in (("444", True), ("420", False)):
        root = tmp_path / chroma
        with DatasetWriter(root, jpeg_chroma=None if chroma == "444" else chroma) as w:
            w.add_episode(ep)
        assert json.loads((root / MANIFEST_NAME).read_text())["jpeg_chroma"] == chroma
        front = Dataset(root).episode(0).images["front"]
        assert _is_blue(front[0])[line].all() == kept, chroma
        assert not _is_blue(front[0])[~line].any()
        # an append keeps the dataset's own sampling; asking for another is refused by name
        with DatasetWriter(root, append=True) as w:
            w.add_episode(ep)
        assert np.array_equal(Dataset(root).episode(1).images["front"], front)
        other = "420" if chroma == "444" else "444"
        with pytest.raises(ValueError, match=f"stores JPEG chroma {chroma}"):
            DatasetWriter(root, append=True, jpeg_chroma=other)
    # a manifest from before the option was written with 4:2:0 and appends as such
    m = json.loads((tmp_path / "420" / MANIFEST_NAME).read_text())
    del m["jpeg_chroma"]
    (tmp_path / "420" / MANIFEST_NAME).write_text(json.dumps(m))
    with DatasetWriter(tmp_path / "420", append=True) as w:
        w.add_episode(ep)
    assert not _is_blue(Dataset(tmp_path / "420").episode(2).images["front"][0])[line].all()
    with pytest.raises(ValueError, match="jpeg_chroma must be one of"):
        DatasetWriter(tmp_path / "x", jpeg_chroma="411")


def test_append_adds_shards_and_episodes(tmp_path):
    root = tmp_path / "ds"
    a, b, c = _episodes(3, seed=1)
    with DatasetWriter(root, shard_size=10) as w:
        w.add_episode(a)
    shards_before = Dataset(root).manifest["shards"]
    with pytest.raises(FileExistsError, match="append=True"):
        DatasetWriter(root)
    with DatasetWriter(root, shard_size=10, append=True) as w:
        assert w.add_episode(b) == 1
        assert w.add_episode(c) == 2
    ds = Dataset(root)
    assert ds.num_episodes == 3
    assert ds.manifest["shards"][: len(shards_before)] == shards_before
    assert ds.episodes[1]["start"] == a.num_frames
    assert np.array_equal(ds.episode(2).action, c.action)
    assert np.array_equal(ds.episode(0).state, a.state)


def _bad(mutate):
    (ep,) = _episodes(1, seed=3)
    mutate(ep)
    return ep


@pytest.mark.parametrize(
    "mutate, pattern",
    [
        (
            lambda e: e.state.__setitem__((7, 3), np.nan),
            r"episode 1, frame 7, field 'state'.*dim 3",
        ),
        (lambda e: e.action.__setitem__((4, 14), np.inf), r"episode 1, frame 4, field 'action'"),
        (lambda e: setattr(e, "state", e.state[:, :16]), r"episode 1, field 'state'.*shape"),
        (lambda e: setattr(e, "action", e.action.astype(np.float64)), r"field 'action'.*float32"),
        (lambda e: setattr(e, "action", e.action[:-1]), r"episode 1, field 'action'.*shape"),
        (lambda e: e.timestamp.__setitem__(5, e.timestamp[4]), r"frame 5, field 'timestamp'"),
        (
            lambda e: e.images.__setitem__("front", e.images["front"][:-2]),
            r"field \"images\['front'\]\".*shape|field 'images\['front'\]'.*shape",
        ),
        (lambda e: setattr(e, "pano", e.pano[:, :, :20]), r"field 'pano'"),
        (lambda e: setattr(e, "stage_frames", (0, 1)), r"field 'stage_frames'"),
        (lambda e: setattr(e, "instruction", ""), r"field 'instruction'"),
    ],
)
def test_bad_episode_is_rejected_and_dataset_unchanged(tmp_path, mutate, pattern):
    root = tmp_path / "ds"
    (good,) = _episodes(1)
    with DatasetWriter(root, shard_size=8) as w:
        w.add_episode(good)
    before = _snapshot(root)
    with DatasetWriter(root, shard_size=8, append=True) as w:
        with pytest.raises(EpisodeError, match=pattern):
            w.add_episode(_bad(mutate))
    assert _snapshot(root) == before
    assert Dataset(root).num_episodes == 1


def test_episode_not_matching_dataset_features_is_rejected(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root) as w:
        w.add_episode(_episodes(1)[0])
        rng = np.random.default_rng(5)
        with pytest.raises(EpisodeError, match=r"episode 1, field 'images\['front'\]'"):
            w.add_episode(synthetic_episode(rng, image_size=(24, 32)))
        with pytest.raises(EpisodeError, match=r"episode 1, field 'images'.*cameras"):
            w.add_episode(synthetic_episode(rng, cameras=("front",)))
    assert Dataset(root).num_episodes == 1


def test_truncated_shard_is_refused_naming_shard_and_record(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, shard_size=20) as w:
        for ep in _episodes(2):
            w.add_episode(ep)
    shard = root / Dataset(root).manifest["shards"][0]["file"]
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    with pytest.raises(
        DatasetError, match=rf"{shard.name}.*holds \d+ records.*lists 20.*index \d+"
    ):
        Dataset(root)


def test_corrupted_record_names_shard_and_record(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, shard_size=20) as w:
        for ep in _episodes(2):
            w.add_episode(ep)
    ds = Dataset(root)
    shard = root / ds.manifest["shards"][0]["file"]
    data = bytearray(shard.read_bytes())
    # Flip bytes inside the 8th record's payload (records are written in order; each one is
    # its own chunk, so the 8th record's bytes lie past the first seven).
    target = ds.record_bytes(7)[100:140]
    pos = bytes(data).find(target)
    assert pos > 0
    data[pos : pos + 8] = bytes(b ^ 0xFF for b in data[pos : pos + 8])
    shard.write_bytes(bytes(data))
    ds = Dataset(root)  # the record count is intact
    ds.frame(6)
    with pytest.raises(DatasetError, match=rf"{shard.name}: record 7"):
        ds.frame(7)
    with pytest.raises(DatasetError, match=rf"{shard.name}: record 7"):
        list(ds.iter_frames())


def test_manifest_disagreeing_with_shards_is_refused(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, shard_size=10) as w:
        for ep in _episodes(2):
            w.add_episode(ep)
    m = json.loads((root / MANIFEST_NAME).read_text())
    m["shards"][1]["num_records"] += 1
    m["num_frames"] += 1
    m["episodes"][-1]["length"] += 1
    (root / MANIFEST_NAME).write_text(json.dumps(m))
    with pytest.raises(
        DatasetError, match=rf"{m['shards'][1]['file']}.*lists {m['shards'][1]['num_records']}"
    ):
        Dataset(root)
    # A shard listed but missing on disk is refused too, naming it.
    m["shards"][1]["num_records"] -= 1
    m["num_frames"] -= 1
    m["episodes"][-1]["length"] -= 1
    (root / MANIFEST_NAME).write_text(json.dumps(m))
    Dataset(root)
    gone = root / m["shards"][2]["file"]
    shutil.move(gone, tmp_path / "moved")
    with pytest.raises(DatasetError, match=rf"{gone.name}.*missing"):
        Dataset(root)


_KILLED_WRITER = """
import sys
import numpy as np
from data_pipeline import DatasetWriter
from data_pipeline.synthetic import synthetic_episode
rng = np.random.default_rng(0)
with DatasetWriter(sys.argv[1], shard_size=1000) as w:
    for i in range(100):
        w.add_episode(synthetic_episode(rng, num_frames=60, image_size=(64, 64), pano_height=32))
        print(i, flush=True)
"""


def test_a_writer_killed_mid_run_keeps_every_finished_episode(tmp_path):
    import subprocess
    import sys

    root = tmp_path / "ds"
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_WRITER, str(root)], stdout=subprocess.PIPE, text=True
    )
    try:
        for _ in range(3):
            assert proc.stdout.readline().strip() != ""
    finally:
        proc.kill()  # SIGKILL, mid-way through the fourth episode at the latest
        proc.wait()
    ds = Dataset(root)
    kept = ds.num_episodes
    assert kept >= 3 and ds.num_frames == 60 * kept
    ds.episode(kept - 1)  # reads back whole
    # The run resumes with append: the new episode follows the kept ones.
    rng = np.random.default_rng(1)
    with DatasetWriter(root, append=True) as w:
        ep = synthetic_episode(rng, num_frames=12, image_size=(64, 64), pano_height=32)
        assert w.add_episode(ep) == kept
    assert Dataset(root).num_episodes == kept + 1
    # A plain rerun is refused with a message that says what to pass.
    with pytest.raises(FileExistsError, match="append=True .*--append"):
        DatasetWriter(root)


def test_shards_without_a_manifest_are_refused_saying_what_to_do(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, durable=False) as w:
        w.add_episode(_episodes(1)[0])
    (root / MANIFEST_NAME).unlink()  # as a non-durable run killed before close leaves it
    for append in (False, True):
        with pytest.raises(FileExistsError, match=r"2 shard file\(s\) but no manifest.*delete"):
            DatasetWriter(root, append=append)


def _rewrite_record(root, index, edit):
    """Replace record ``index`` of shard 0 by an edited copy with a valid checksum (a record
    written around the writer's checks)."""
    from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter

    from data_pipeline.records import decode_frame, encode_frame

    shard = root / Dataset(root).manifest["shards"][0]["file"]
    reader = ArrayRecordReader(str(shard))
    records = reader.read(0, reader.num_records())
    reader.close()
    fr = decode_frame(records[index], decode_images=False)
    edit(fr)
    records[index] = encode_frame(
        episode=fr["episode_index"], frame=fr["frame_index"], timestamp=fr["timestamp"],
        state=fr["state"], action=fr["action"], images=fr["images"], pano=fr["pano"],
        extras=fr["extras"],
    )  # fmt: skip
    writer = ArrayRecordWriter(str(shard), "group_size:1,uncompressed")
    for r in records:
        writer.write(r)
    writer.close()
    return shard


def test_a_non_finite_record_is_refused_naming_it(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root) as w:
        w.add_episode(_episodes(1)[0])

    def nan_joint(fr):
        fr["state"] = fr["state"].copy()
        fr["state"][embodiment.STATE.index("left_joint2")] = np.nan

    shard = _rewrite_record(root, 5, nan_joint)
    ds = Dataset(root)
    with pytest.raises(
        DatasetError, match=rf"{shard.name}: record 5 .*'state'.*left_joint2 \(nan\)"
    ):
        ds.frame(5)
    with pytest.raises(DatasetError, match=rf"{shard.name}: record 5 .*non-finite"):
        list(ds.iter_frames())
