"""Normalisation statistics of a dataset: ``python -m data_pipeline.stats DATASET``.

One sequential pass over the records (images are not decoded). Statistics are those of what the
model is trained on: the state, and the action chunks in their relative form, i.e. for every frame
t the valid chunk entries a[t + k] (k < action_horizon, inside the episode) with the arm dims taken
relative to s[t] (``embodiment.to_relative``). The 17-D rows are kept in memory (68 bytes per
state row, 68 * action_horizon per frame for actions), so quantiles are exact (numpy's linear
interpolation), and mean/std are accumulated in float64.

Guards: binary dims (grippers, ``embodiment.BINARY_MASK``) get q01 = 0, q99 = 1 whatever the data,
so {0, 1} maps to {-1, 1} and back exactly; any other dim whose q99 - q01 is below
``MIN_QUANTILE_RANGE`` is widened symmetrically to that range (a near-constant dim would otherwise
blow up under normalisation); std is floored at ``MIN_STD``.

Written as ``norm_stats.json`` beside the manifest in the openpi layout.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from data_pipeline.manifest import NORM_STATS_NAME, DatasetError
from data_pipeline.reader import Dataset
from data_pipeline.transforms import NormStats, save_norm_stats
from panovla_jax import embodiment

MIN_QUANTILE_RANGE = 1e-2  # smallest q99 - q01 kept (radians, metres, m/s alike)
MIN_STD = 1e-6


def relative_chunk_rows(state: np.ndarray, action: np.ndarray, horizon: int) -> np.ndarray:
    """All valid chunk entries of one episode in relative form.

    state, action: [t, 17] (absolute). Returns [n, 17] with n = sum_k max(0, t - k), k < horizon.
    """
    t = state.shape[0]
    rows = []
    for k in range(min(horizon, t)):
        chunk = action[k:][:, None, :]  # [t - k, 1, 17]: entry k of the chunks starting at 0..t-k-1
        rows.append(embodiment.to_relative(chunk, state[: t - k])[:, 0, :])
    return np.concatenate(rows, axis=0)


def summarize(x: np.ndarray, binary: np.ndarray) -> NormStats:
    """Guarded statistics of rows [n, 17]."""
    x64 = x.astype(np.float64)
    mean = x64.mean(axis=0)
    std = np.maximum(x64.std(axis=0), MIN_STD)
    q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
    narrow = (q99 - q01) < MIN_QUANTILE_RANGE
    mid = (q99 + q01) / 2
    q01 = np.where(narrow, mid - MIN_QUANTILE_RANGE / 2, q01)
    q99 = np.where(narrow, mid + MIN_QUANTILE_RANGE / 2, q99)
    q01 = np.where(binary, 0.0, q01)
    q99 = np.where(binary, 1.0, q99)
    return NormStats(
        mean=mean.astype(np.float32),
        std=std.astype(np.float32),
        q01=q01.astype(np.float32),
        q99=q99.astype(np.float32),
    )


def compute_norm_stats(
    dataset: Dataset, *, action_horizon: int = 32, progress: bool = True
) -> dict[str, NormStats]:
    """{"state": NormStats, "actions": NormStats} of a dataset, in one pass over its records."""
    if dataset.num_frames == 0:
        raise DatasetError(f"{dataset.root}: no frames to compute statistics from")
    episodes = dataset.episodes
    states, actions = [], []
    cur_state, cur_action, cur_ep = [], [], 0

    def finish_episode():
        entry = episodes[cur_ep]
        if len(cur_state) != entry["length"]:
            raise DatasetError(
                f"{dataset.root}: episode {cur_ep} has {len(cur_state)} records, the manifest "
                f"says {entry['length']}"
            )
        s, a = np.stack(cur_state), np.stack(cur_action)
        states.append(s)
        actions.append(relative_chunk_rows(s, a, action_horizon))

    frames = dataset.iter_frames(decode_images=False)
    for fr in tqdm(frames, total=dataset.num_frames, desc="norm stats", disable=not progress):
        if fr["episode_index"] != cur_ep:
            finish_episode()
            if fr["episode_index"] != cur_ep + 1:
                raise DatasetError(
                    f"{dataset.root}: records jump from episode {cur_ep} to {fr['episode_index']}"
                )
            cur_state, cur_action, cur_ep = [], [], fr["episode_index"]
        cur_state.append(fr["state"])
        cur_action.append(fr["action"])
    finish_episode()

    binary = embodiment.BINARY_MASK
    stats = {
        "state": summarize(np.concatenate(states), binary),
        "actions": summarize(np.concatenate(actions), binary),
    }
    check_finite_stats(stats, where=str(dataset.root))
    return stats


def check_finite_stats(stats: dict[str, NormStats], *, where: str) -> None:
    """DatasetError naming the first non-finite statistic (checked before anything is written,
    so a good ``norm_stats.json`` is never replaced by NaNs)."""
    for key, st in stats.items():
        layout = embodiment.STATE if key == "state" else embodiment.ACTION
        for field in ("mean", "std", "q01", "q99"):
            bad = np.flatnonzero(~np.isfinite(getattr(st, field)))
            if bad.size:
                raise DatasetError(
                    f"{where}: {key} {field} is non-finite at {layout.names[bad[0]]}"
                )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m data_pipeline.stats", description="Compute norm_stats.json of a dataset."
    )
    parser.add_argument("dataset", help="dataset root (the folder holding manifest.json)")
    parser.add_argument("--action-horizon", type=int, default=32, help="chunk length (default 32)")
    parser.add_argument("--out", help=f"output file (default DATASET/{NORM_STATS_NAME})")
    args = parser.parse_args(argv)
    if args.action_horizon < 1:
        parser.error(f"--action-horizon must be >= 1, got {args.action_horizon}")
    try:
        ds = Dataset(args.dataset)
        stats = compute_norm_stats(ds, action_horizon=args.action_horizon)
    except DatasetError as e:  # nothing written: a good norm_stats.json stays as it was
        print(f"error: {e}", file=sys.stderr)
        return 1
    out = Path(args.out) if args.out else Path(args.dataset) / NORM_STATS_NAME
    save_norm_stats(out, stats)  # atomic: a reader sees the old file or the new one
    for key, layout in (("state", embodiment.STATE), ("actions", embodiment.ACTION)):
        st = stats[key]
        print(f"{key}:")
        for i, name in enumerate(layout.names):
            print(
                f"  {name:<20} q01 {st.q01[i]:+9.4f}  q99 {st.q99[i]:+9.4f}  "
                f"mean {st.mean[i]:+9.4f}  std {st.std[i]:8.4f}"
            )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
