"""The grain loader: batch structure, exact resume in a fresh process, sharding, workers."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from data_pipeline import DatasetWriter
from data_pipeline.loader import (
    FrameSource,
    RepeatFrames,
    close_frame_indices,
    early_frame_indices,
    make_loader,
)
from data_pipeline.manifest import (
    MANIFEST_NAME,
    NORM_STATS_NAME,
    DatasetError,
    new_manifest,
    write_json_atomic,
)
from data_pipeline.synthetic import synthetic_episode
from panovla_jax import embodiment

IMG, PANO = (32, 32), (16, 32)
COMMON = dict(image_size=IMG, pano_size=PANO, action_horizon=8, model_action_dim=32)


@dataclasses.dataclass(frozen=True)
class Data:
    """The fields of DataConfig that loader_for_training reads."""

    dataset: str
    tokenizer: str = ""
    norm_stats: str = ""
    num_workers: int = 0
    augment: bool = False
    privileged_state: bool = False


@dataclasses.dataclass(frozen=True)
class Model:
    """The fields of ModelConfig that loader_for_training reads."""

    image_size: tuple = IMG
    pano_size: tuple = PANO
    action_horizon: int = 8
    action_dim: int = 32
    max_token_len: int = 48
    pano_aux_dim: int = 0
    prompt_state: bool = True


@dataclasses.dataclass(frozen=True)
class Cfg:
    data: Data
    model: Model = Model()
    seed: int = 0


# Run in fresh interpreters: the loader's state must carry everything a restart needs.
WORKER = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from data_pipeline.loader import make_loader

    args = json.loads(sys.argv[1])
    loader = make_loader(args.pop("root"), **args.pop("loader"))
    if args.get("state"):
        loader.set_state(open(args["state"], "rb").read())
    batches = [next(loader) for _ in range(args["skip"])]
    if args.get("save_state"):
        open(args["save_state"], "wb").write(loader.get_state())
    batches = [next(loader) for _ in range(args["take"])] if args["take"] >= 0 else list(loader)
    loader.close()
    flat = {}
    for i, b in enumerate(batches):
        flat[f"{i}/actions"] = b["actions"]
        flat[f"{i}/front"] = b["observation"]["images"]["front"]
        flat[f"{i}/pano"] = b["observation"]["pano"]
        if "ids" in b:
            flat[f"{i}/index"] = b["ids"]["index"]
    np.savez(args["out"], n=len(batches), **flat)
    """
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from data_pipeline.stats import main as stats_main

    rng = np.random.default_rng(21)
    root = tmp_path_factory.mktemp("loader") / "ds"
    with DatasetWriter(root, shard_size=25) as w:
        for n in (30, 17, 23, 20):  # 90 frames
            w.add_episode(synthetic_episode(rng, num_frames=n))
    assert stats_main([str(root), "--action-horizon", "8"]) == 0
    return root


def _tokenizer(text, state_norm):
    ids = np.zeros(12, np.int32)
    data = list(text.encode())[:12]
    ids[: len(data)] = data
    return ids, ids > 0


def _spawn(tmp_path, name, root, loader_kwargs, **job):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / f"{name}.npz"
    args = {"root": str(root), "loader": loader_kwargs, "out": str(out), **job}
    proc = subprocess.Popen(
        [sys.executable, str(script), json.dumps(args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    return proc, out


def _collect(proc, out):
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err.decode()[-3000:]
    z = np.load(out)
    return [
        {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(f"{i}/")}
        for i in range(int(z["n"]))
    ]


def test_batches_have_the_model_structure(dataset):
    loader = make_loader(
        dataset, batch_size=4, seed=0, tokenizer=_tokenizer, shard_index=0, shard_count=1, **COMMON
    )
    b = next(loader)
    loader.close()
    obs = b["observation"]
    assert set(obs) == {
        "images",
        "image_masks",
        "pano",
        "pano_mask",
        "state",
        "tokenized_prompt",
        "tokenized_prompt_mask",
    }
    for cam in embodiment.LOCAL_CAMERAS:
        assert obs["images"][cam].shape == (4, *IMG, 3) and obs["images"][cam].dtype == np.float32
        assert -1 <= obs["images"][cam].min() and obs["images"][cam].max() <= 1
        assert obs["image_masks"][cam].dtype == bool and obs["image_masks"][cam].all()
    assert obs["pano"].shape == (4, *PANO, 3) and obs["pano_mask"].all()
    assert obs["state"].shape == (4, 32) and obs["state"].dtype == np.float32
    assert (obs["state"][:, 17:] == 0).all()
    assert obs["tokenized_prompt"].shape == (4, 12) and obs["tokenized_prompt"].dtype == np.int32
    assert obs["tokenized_prompt_mask"].dtype == bool
    assert b["actions"].shape == (4, 8, 32) and (b["actions"][:, :, 17:] == 0).all()
    assert b["action_mask"].shape == (4, 8) and b["action_mask"].dtype == bool
    # Quantile-normalised actions sit mostly inside [-1, 1].
    assert np.mean(np.abs(b["actions"][:, :, :17]) <= 1.0) > 0.9


def test_resume_in_a_fresh_process_matches_uninterrupted_and_sharding_covers_each_record_once(
    dataset, tmp_path
):
    resume_kwargs = dict(batch_size=4, seed=5, augment=True, shard_index=0, shard_count=1, **COMMON)
    k, m = 3, 4
    # Launch the independent subprocesses together: the two shards and the first resume leg.
    shard_kwargs = [
        dict(
            batch_size=5,
            seed=9,
            shard_index=i,
            shard_count=2,
            num_epochs=2,
            include_ids=True,
            **COMMON,
        )
        for i in range(2)
    ]
    shards = [
        _spawn(tmp_path, f"shard{i}", dataset, kw, skip=0, take=-1)
        for i, kw in enumerate(shard_kwargs)
    ]
    state_file = tmp_path / "state.json"
    first = _spawn(
        tmp_path, "first", dataset, resume_kwargs, skip=k, take=0, save_state=str(state_file)
    )

    loader = make_loader(dataset, **resume_kwargs)
    uninterrupted = [next(loader) for _ in range(k + m)]
    loader.close()

    _collect(*first)
    assert json.loads(state_file.read_bytes())["grain"]
    second = _spawn(
        tmp_path, "second", dataset, resume_kwargs, skip=0, take=m, state=str(state_file)
    )

    per_shard = [_collect(*s) for s in shards]
    for i, batches in enumerate(per_shard):
        assert len(batches) == 18, i  # 45 records per shard and epoch, batches of 5
    for epoch in range(2):
        seen = np.concatenate(
            [b["index"] for batches in per_shard for b in batches[epoch * 9 : (epoch + 1) * 9]]
        )
        assert sorted(seen.tolist()) == list(range(90)), epoch
    # A global shuffle: shard 0 does not just hold one contiguous half.
    first_epoch0 = np.concatenate([b["index"] for b in per_shard[0][:9]])
    assert first_epoch0.min() < 20 and first_epoch0.max() > 70
    # Each epoch is a different permutation.
    e0 = np.concatenate([b["index"] for b in per_shard[0][:9]])
    e1 = np.concatenate([b["index"] for b in per_shard[0][9:]])
    assert not np.array_equal(e0, e1)

    resumed = _collect(*second)
    for want, got in zip(uninterrupted[k:], resumed, strict=True):
        assert np.array_equal(want["actions"], got["actions"])
        assert np.array_equal(want["observation"]["images"]["front"], got["front"])
        assert np.array_equal(want["observation"]["pano"], got["pano"])
    # Augmentation is on: batches at different positions differ.
    assert not np.array_equal(uninterrupted[0]["actions"], uninterrupted[1]["actions"])


@pytest.mark.timeout(120)
def test_worker_processes_give_the_same_stream_and_restore(dataset):
    kwargs = dict(batch_size=4, seed=2, augment=True, shard_index=0, shard_count=1, **COMMON)
    ref = make_loader(dataset, num_workers=0, **kwargs)
    want = [next(ref) for _ in range(4)]
    ref.close()
    loader = make_loader(dataset, num_workers=2, **kwargs)
    try:
        got = [next(loader) for _ in range(2)]
        state = loader.get_state()
    finally:
        loader.close()
    restored = make_loader(dataset, num_workers=2, **kwargs)
    try:
        restored.set_state(state)
        got += [next(restored) for _ in range(2)]
    finally:
        restored.close()
    for w, g in zip(want, got, strict=True):
        assert np.array_equal(w["actions"], g["actions"])
        assert np.array_equal(
            w["observation"]["images"]["front"], g["observation"]["images"]["front"]
        )
    other = make_loader(dataset, num_workers=0, **{**kwargs, "seed": 3})
    with pytest.raises(ValueError, match="different pipeline.*seed"):
        other.set_state(state)
    other.close()


def _child_environments() -> list[dict[str, str]]:
    """The environments of this process's live child processes, read from /proc."""
    envs = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            if ppid != os.getpid():
                continue
            raw = (stat.parent / "environ").read_bytes()
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
        envs.append(dict(kv.split("=", 1) for kv in raw.decode().split("\0") if "=" in kv))
    return envs


@pytest.mark.timeout(120)
@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="reads /proc")
def test_worker_processes_start_without_the_accelerator(dataset, monkeypatch):
    # A worker that imported JAX on the parent's GPU claimed its memory (three runs on a card).
    monkeypatch.setenv("JAX_PLATFORMS", "cuda,cpu")
    kwargs = dict(batch_size=4, seed=2, augment=False, shard_index=0, shard_count=1, **COMMON)
    loader = make_loader(dataset, num_workers=2, **kwargs)
    try:
        next(loader)
        workers = [e for e in _child_environments() if "JAX_PLATFORMS" in e]
    finally:
        loader.close()
    assert len(workers) >= 2
    assert {e["JAX_PLATFORMS"] for e in workers} == {"cpu"}
    assert os.environ["JAX_PLATFORMS"] == "cuda,cpu"  # the parent's own is restored


def test_loader_for_training_reads_the_config_and_tokenizes_prompts(dataset, tmp_path):
    import pickle

    from data_pipeline.loader import loader_for_training
    from data_pipeline.transforms import load_prompt_tokenizer
    from panovla_jax.models.tokenizer import PromptTokenizer, train_tiny_sentencepiece

    model_path = train_tiny_sentencepiece(
        tmp_path / "tok", ["please move pen to the left", "please move pen to the right"] * 20
    )

    cfg = Cfg(Data(dataset=str(dataset), tokenizer=str(model_path)))
    loader, stats = loader_for_training(cfg, 2)
    batch = next(loader)
    loader.close()
    assert set(stats) == {"state", "actions"}
    ids, mask = (
        batch["observation"]["tokenized_prompt"],
        batch["observation"]["tokenized_prompt_mask"],
    )
    assert ids.shape == (2, 48) and ids.dtype == np.int32 and mask.any(axis=1).all()
    assert (ids[~mask] == 0).all()
    assert batch["actions"].shape == (2, 8, 32)
    # The tokenizer travels to worker processes pickled, and tokenizes as the model's does.
    tok = pickle.loads(pickle.dumps(load_prompt_tokenizer(model_path, 48)))
    state = np.linspace(-1, 1, 17)
    want = PromptTokenizer(model_path, 48).tokenize("please move pen to the left", state)
    got = tok("please move pen to the left", state)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    # model.prompt_state=false: the loader's prompts are the instruction alone, what the served
    # policy's tokenizer (with_state=False) writes for the same instruction.
    short = Cfg(Data(dataset=str(dataset), tokenizer=str(model_path)), Model(prompt_state=False))
    loader, _ = loader_for_training(short, 4)
    ids, mask = (
        next(loader)["observation"][k] for k in ("tokenized_prompt", "tokenized_prompt_mask")
    )
    loader.close()
    instr = PromptTokenizer(model_path, 48, with_state=False)
    options = [
        instr.tokenize(f"please move pen to the {side}", state) for side in ("left", "right")
    ]
    for row_ids, row_mask in zip(ids, mask):
        assert any(np.array_equal(row_ids, i) and np.array_equal(row_mask, m) for i, m in options)
    assert mask.sum(axis=1).max() < batch["observation"]["tokenized_prompt_mask"].sum(axis=1).min()
    # Every data problem is one DatasetError naming the path and what to pass.
    with pytest.raises(DatasetError, match="data.dataset is empty"):
        loader_for_training(Cfg(Data(dataset="", tokenizer="")), 2)
    with pytest.raises(DatasetError, match=r"tokenizer.model: no prompt tokenizer; pass data.tok"):
        loader_for_training(Cfg(Data(dataset=str(dataset), tokenizer="")), 2)
    tok = str(model_path)
    (tmp_path / "file").write_text("x")
    (tmp_path / "empty_dir").mkdir()
    empty = tmp_path / "no_episodes"
    empty.mkdir()
    write_json_atomic(empty / MANIFEST_NAME, new_manifest("jpeg", 95))
    no_stats = tmp_path / "no_stats"
    shutil.copytree(dataset, no_stats)
    (no_stats / NORM_STATS_NAME).unlink()
    bad_stats = tmp_path / "bad_stats"
    shutil.copytree(dataset, bad_stats)
    (bad_stats / NORM_STATS_NAME).write_text("{")
    cases = [
        (tmp_path / "missing", "missing: no such dataset; set data.dataset="),
        (tmp_path / "file", "file: a file, not a dataset; data.dataset= must be the folder"),
        (tmp_path / "empty_dir", "empty_dir: holds no manifest.json, so it is not a dataset"),
        (empty, "no_episodes: the dataset has no episodes"),
        (
            no_stats,
            r"norm_stats.json: no norm stats; run `python -m data_pipeline.stats .*no_stats",
        ),
        (bad_stats, r"norm_stats.json: not an openpi-style .*rerun `python -m data_pipeline.stats"),
    ]
    for root, message in cases:
        with pytest.raises(DatasetError, match=message):
            loader_for_training(Cfg(Data(dataset=str(root), tokenizer=tok)), 2)


def test_early_frames_repeat_within_each_epoch(dataset):
    # One epoch, batch 1: which (episode, frame) pairs it holds, how often, and in what order.
    kwargs = dict(COMMON, batch_size=1, seed=3, num_epochs=1, include_ids=True)
    order = []
    loader = make_loader(dataset, early_frames=2, early_repeat=3, **kwargs)
    for b in loader:
        order.append((int(b["ids"]["episode_index"][0]), int(b["ids"]["frame_index"][0])))
    loader.close()
    lengths = (30, 17, 23, 20)
    assert len(order) == sum(lengths) + len(lengths) * 2 * 2
    for e, n in enumerate(lengths):
        assert [order.count((e, f)) for f in range(n)] == [3, 3] + [1] * (n - 2)
    # The repeats are shuffled in with the rest, not appended at the epoch's end.
    early = [i for i, (_, f) in enumerate(order) if f < 2]
    assert min(early) < len(order) // 4 and max(early) > 3 * len(order) // 4
    source = FrameSource(dataset, 8)
    with pytest.raises(ValueError, match="early frames need .* repeat 1"):
        RepeatFrames(source, [("early", early_frame_indices(source.episodes, 2), 1)])


def test_close_frames_are_the_window_around_each_gripper_closing():
    # Two episodes of 10 frames. Episode 0: the right gripper closes at frame 4 and opens at 7
    # (an opening is no close). Episode 1: the left closes at frame 1, the right at frame 9.
    actions = np.zeros((20, 17), np.float32)
    right, left = embodiment.ACTION.gripper.start + 1, embodiment.ACTION.gripper.start
    actions[4:7, right] = 1.0
    actions[11:, left] = 1.0
    actions[19, right] = 1.0
    episodes = [{"start": 0, "length": 10}, {"start": 10, "length": 10}]
    got = close_frame_indices(episodes, actions, half=2)
    # Windows are cut at episode ends, and a gripper closed from frame 0 is no close.
    assert got.tolist() == [2, 3, 4, 5, 6, 10, 11, 12, 13, 17, 18, 19]
    actions[0:3, right] = 1.0  # closed from the episode's first frame: not a close
    assert close_frame_indices(episodes, actions, half=0).tolist() == [4, 11, 19]


def test_close_frames_repeat_within_each_epoch(dataset):
    kwargs = dict(COMMON, batch_size=1, seed=3, num_epochs=1, include_ids=True)
    source = FrameSource(dataset, 8)
    window = set(close_frame_indices(source.episodes, source.actions(), 1).tolist())
    assert window  # every synthetic episode closes a gripper once
    counts = {}
    loader = make_loader(dataset, close_frames=1, close_repeat=4, **kwargs)
    for b in loader:
        i = int(b["ids"]["index"][0])
        counts[i] = counts.get(i, 0) + 1
    loader.close()
    assert sorted(counts) == list(range(len(source)))
    assert {i for i, c in counts.items() if c == 4} == window
    assert set(counts.values()) == {1, 4}
    # Its position is the pipeline's: a state saved without the repeats does not resume it.
    plain = make_loader(dataset, **kwargs)
    with pytest.raises(ValueError, match="close_frames"):
        make_loader(dataset, close_frames=1, close_repeat=4, **kwargs).set_state(plain.get_state())
    plain.close()


def test_the_auxiliary_target_is_each_frames_object_positions_and_its_size_is_checked(
    dataset, tmp_path
):

    from data_pipeline.loader import loader_for_training
    from data_pipeline.stats import main as stats_main
    from data_pipeline.transforms import PRIVILEGED_EXTRA

    rng = np.random.default_rng(5)
    root = tmp_path / "with_positions"
    positions = {}
    with DatasetWriter(root, shard_size=25) as w:
        for e, n in enumerate((12, 9)):
            ep = synthetic_episode(rng, num_frames=n)
            ep.extras[PRIVILEGED_EXTRA] = rng.normal(size=(n, 6)).astype(np.float32)
            positions[e] = ep.extras[PRIVILEGED_EXTRA]
            w.add_episode(ep)
    assert stats_main([str(root), "--action-horizon", "8"]) == 0
    loader = make_loader(
        root, batch_size=4, seed=1, num_epochs=1, include_ids=True, pano_target=True, **COMMON
    )
    for b in loader:
        assert b["pano_target"].shape == (4, 6) and b["pano_target"].dtype == np.float32
        for i, (e, f) in enumerate(zip(b["ids"]["episode_index"], b["ids"]["frame_index"])):
            np.testing.assert_array_equal(b["pano_target"][i], positions[int(e)][int(f)])
        assert "pano_target" not in b["observation"]  # the model never sees it as input
    loader.close()

    with pytest.raises(
        DatasetError, match=r"extra has 6 values per frame, model.pano_aux_dim is 5"
    ):
        loader_for_training(Cfg(Data(str(root)), Model(pano_aux_dim=5)), 2)
    with pytest.raises(DatasetError, match=r"pano_aux_dim=6 needs the 'privileged_state' extra"):
        loader_for_training(Cfg(Data(str(dataset)), Model(pano_aux_dim=6)), 2)
