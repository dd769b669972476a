"""Offline evaluation on held-out episodes: how far each policy's chunks are from the expert's.

`python -m experiments.offline_eval --checkpoint DIR [DIR ...] --data HELDOUT [--stride 4]
    [--out DIR]`

Closed-loop success needs a policy good enough to finish stages; this asks a narrower question
that a small, briefly trained policy can already answer: given the recorded observation at frame
t, does the predicted chunk match what the expert did next? Every `--stride`-th frame of every
held-out episode is sent through the policy (its own transforms, as in serving), and the
absolute 17-D chunk is compared with the episode's recorded actions t .. t+H-1 (cut at the
episode end):

- ``arm_rmse`` (rad) over the 12 arm joint targets, ``gripper_acc`` over the binary grippers,
  ``base_rmse`` over (v_x, v_y, ω) in their units;
- ``turn_agreement``: over query frames before the first stage is reached (the search and
  approach phase) where the expert's mean ω over the chunk exceeds ``--turn-threshold`` rad/s,
  the fraction whose predicted mean ω has the same sign; ``first_turn_agreement`` the same at
  frame 0 alone. Once the robot has turned, its state (θ since the start) gives the direction
  away; at frame 0, with the target outside the front view, a policy without the panorama can
  only guess which way to turn.

Each figure is reported per spatial setting and pooled; writes ``offline.json`` and
``offline.md``.

``panorama_swap`` asks whether the policy reads the panorama at all: frame 0 of the i-th
"left" and the i-th "right" episode (same state and prompt, the target on opposite sides) are
queried once with their own panoramas and once with each other's, with the same noise. It
reports the mean change of the first chunk's mean ω (rad/s) and how often its sign flips. A
policy that ignores the panorama changes nothing (0 rad/s, no flips) whatever its turn
agreement; one that reads the side flips the turn.

``view_swap`` asks the same of the front view where the stop at the first table is decided: for
consecutive held-out episodes of one setting, the frame where the expert has begun to brake
(``braking_frame``) is queried once as recorded and once with the other episode's front view
at its frame (state, wrists and panorama kept), with the same noise. It
reports the mean change of the first chunk's mean planar velocity (m/s) against the mean
difference between the two recorded chunks. A policy that steers by the front view moves about
as much as the expert's chunks differ; one that ignores it, not at all.

``near_table`` asks whether the base's commands follow the target where the stop is decided:
on every ``NEAR_EVERY``-th held-out frame before the grasp with the task's first tracked body
(the sim's privileged positions) within ``NEAR_M`` of the base, the predicted and the expert's
mean v_x and v_y over the next ``NEAR_STEPS`` steps: their correlation and RMSE per axis, beside
the expert's spread. For a run with an auxiliary position head (``model.pano_aux_dim``) it also
reports where the head puts that body on the same frames: median error, share within 3 cm, and
the median sideways error. A head that places the body to a centimetre while v_y misses the
expert's says the position reaches the action expert and is not turned into the command.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from data_pipeline import Dataset
from data_pipeline.manifest import DatasetError
from data_pipeline.transforms import PRIVILEGED_EXTRA, frames_before_stage, tracked_positions
from experiments import policies
from panovla_jax import embodiment

LAYOUT = embodiment.ACTION
OMEGA = LAYOUT.index("base_omega")
BASE_VXY = [LAYOUT.index("base_vx"), LAYOUT.index("base_vy")]


def queries(ds: Dataset, stride: int):
    """(episode entry, frame index in the episode) of every query frame."""
    for entry in ds.episodes:
        for t in range(0, entry["length"], stride):
            yield entry, t


def observation(frame: dict, instruction: str, privileged: bool = False) -> dict:
    """The policy's input from a recorded frame; ``privileged`` adds the frame's recorded
    object positions (the extra a privileged-state run trained on)."""
    obs = {
        "images": {c: frame["images"][c] for c in embodiment.LOCAL_CAMERAS},
        "pano": frame["pano"],
        "state": frame["state"],
        "prompt": instruction,
    }
    if privileged:
        obs["privileged"] = frame["extras"][PRIVILEGED_EXTRA]
    return obs


def wants_privileged(policy, ds: Dataset) -> bool:
    """Whether ``policy`` reads the privileged positions; refuses a dataset without them (a
    privileged run queried without its input would see zeros and be scored as if blind)."""
    if not policy.metadata.get("privileged_state"):
        return False
    if PRIVILEGED_EXTRA not in ds.features.get("extras", {}):
        raise DatasetError(
            f"{ds.root}: no {PRIVILEGED_EXTRA!r} extra, which the privileged-state policy "
            f"{policy.metadata.get('config', '')!r} reads (collect the held-out data again)"
        )
    return True


def compare(pred: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    """pred [H, 17] and truth [h <= H, 17] (absolute) → per-query sums over the h steps."""
    p = pred[: len(truth)]
    arm, grip, base = LAYOUT.arm, LAYOUT.gripper, LAYOUT.base
    return {
        "arm_se": float(((p[:, arm] - truth[:, arm]) ** 2).sum()),
        "arm_n": p[:, arm].size,
        "grip_ok": float(((p[:, grip] > 0.5) == (truth[:, grip] > 0.5)).sum()),
        "grip_n": p[:, grip].size,
        "base_se": float(((p[:, base] - truth[:, base]) ** 2).sum()),
        "base_n": p[:, base].size,
        "omega_pred": float(p[:, OMEGA].mean()),
        "omega_true": float(truth[:, OMEGA].mean()),
    }


def summarise(rows: list[dict], threshold: float) -> dict:
    """Pooled figures of a list of per-query comparisons."""

    def ratio(num: str, den: str) -> float:
        d = sum(r[den] for r in rows)
        return sum(r[num] for r in rows) / d if d else float("nan")

    def agreement(selected: list[dict]) -> float:
        agree = sum(np.sign(r["omega_pred"]) == np.sign(r["omega_true"]) for r in selected)
        return agree / len(selected) if selected else float("nan")

    turns = [r for r in rows if r["searching"] and abs(r["omega_true"]) > threshold]
    first = [r for r in turns if r["frame"] == 0]
    return {
        "queries": len(rows),
        "arm_rmse": float(np.sqrt(ratio("arm_se", "arm_n"))),
        "gripper_acc": ratio("grip_ok", "grip_n"),
        "base_rmse": float(np.sqrt(ratio("base_se", "base_n"))),
        "turn_queries": len(turns),
        "turn_agreement": agreement(turns),
        "first_turn_queries": len(first),
        "first_turn_agreement": agreement(first),
    }


def evaluate_checkpoint(checkpoint: str, ds: Dataset, *, stride: int, threshold: float,
                        batch: int, progress: bool = True) -> dict:  # fmt: skip
    # The held-out frames are read back from their dataset: the codec is in them already.
    policy = policies.load_policy(checkpoint, images_as_stored=True)
    privileged = wants_privileged(policy, ds)
    horizon = policy.config.action_horizon
    plan = list(queries(ds, stride))
    actions = ds.lowdim()["action"]  # every frame's recorded action, [n, 17]
    rows = []
    for lo in tqdm(range(0, len(plan), batch), desc=Path(checkpoint).name, disable=not progress):
        chunk = plan[lo : lo + batch]
        frames = [ds.frame(e["start"] + t) for e, t in chunk]
        obs = [observation(f, e["instruction"], privileged) for f, (e, _) in zip(frames, chunk)]
        preds = policy.infer_batch(obs)["actions"]
        for (entry, t), pred in zip(chunk, preds):
            end = min(entry["length"], t + horizon)
            truth = actions[entry["start"] + t : entry["start"] + end]
            row = compare(np.asarray(pred), truth)
            row["setting"] = entry["spatial_setting"]
            row["frame"] = t
            first = entry["stage_frames"][0]  # -1: the first stage was never reached
            row["searching"] = first < 0 or t < first
            rows.append(row)
    settings = sorted({r["setting"] for r in rows})
    return {
        "checkpoint": str(checkpoint),
        "method": policy.config.method,
        "panorama_swap": panorama_swap(policy, ds),
        "view_swap": view_swap(policy, ds),
        "near_table": near_table(policy, ds, batch),
        "overall": summarise(rows, threshold),
        "settings": {
            s: summarise([r for r in rows if r["setting"] == s], threshold) for s in settings
        },  # fmt: skip
    }


def panorama_swap(policy, ds: Dataset, sides=("left", "right")) -> dict | None:
    """{"pairs", "omega_change" rad/s, "flip_rate", "expert_omega" rad/s} of the swap test (see
    the module docstring), or None without a panorama or without episodes of both sides."""
    if not ds.has_pano:
        return None
    firsts = {s: [e for e in ds.episodes if e["spatial_setting"] == s] for s in sides}
    n = min(len(v) for v in firsts.values())
    if n == 0:
        return None
    pairs = list(zip(firsts[sides[0]][:n], firsts[sides[1]][:n]))
    privileged = wants_privileged(policy, ds)
    own = [
        observation(ds.frame(e["start"]), e["instruction"], privileged)
        for pair in pairs
        for e in pair
    ]
    swapped = []
    for i in range(0, len(own), 2):  # each pair's panoramas exchanged, everything else kept
        swapped += [dict(own[i], pano=own[i + 1]["pano"]), dict(own[i + 1], pano=own[i]["pano"])]

    def omega(batch):
        return np.asarray(policy.infer_batch(batch)["actions"])[:, :, OMEGA].mean(axis=1)

    a, b = omega(own), omega(swapped)
    actions = ds.lowdim()["action"]
    horizon = policy.config.action_horizon
    expert = [actions[e["start"] : e["start"] + horizon, OMEGA].mean() for p in pairs for e in p]
    return {
        "pairs": n,
        "omega_change": float(np.abs(a - b).mean()),
        "flip_rate": float(np.mean(np.sign(a) != np.sign(b))),
        "expert_omega": float(np.abs(expert).mean()),
    }


# The expert's planar speed (m/s) while it brakes for its stop at the first table: the view swap
# queries the first frame of the drive's braking at this speed or below, where the stop's place
# is being decided.
VIEW_SWAP_SPEED = 0.3


def braking_frame(actions: np.ndarray, episode: dict) -> int | None:
    """The first frame after the expert's peak planar speed, before its first stage, with the
    speed at or below VIEW_SWAP_SPEED (actions: the dataset's [n, 17]); None if none."""
    end = episode["stage_frames"][0] if episode["stage_frames"] else -1
    if end <= 0:
        return None
    speed = np.linalg.norm(actions[episode["start"] : episode["start"] + end, BASE_VXY], axis=1)
    peak = int(speed.argmax())
    if speed[peak] <= VIEW_SWAP_SPEED:
        return None
    slow = np.nonzero(speed[peak:] <= VIEW_SWAP_SPEED)[0]
    return peak + int(slow[0]) if len(slow) else None


def view_swap(policy, ds: Dataset, camera: str = "front") -> dict | None:
    """{"pairs", "velocity_change" m/s, "expert_difference" m/s} of the front-view swap (see
    the module docstring), or None without two episodes of one setting to pair."""
    actions = ds.lowdim()["action"]
    by_setting: dict[str, list[tuple[dict, int]]] = {}
    for e in ds.episodes:
        t = braking_frame(actions, e)
        if t is not None:
            by_setting.setdefault(e["spatial_setting"], []).append((e, e["start"] + t))
    pairs = [(a, b) for eps in by_setting.values() for a, b in zip(eps[0::2], eps[1::2])]
    if not pairs:
        return None
    privileged = wants_privileged(policy, ds)
    horizon = policy.config.action_horizon
    own, swapped, expert = [], [], []
    for pair in pairs:
        obs = [observation(ds.frame(i), e["instruction"], privileged) for e, i in pair]
        for mine, other in ((obs[0], obs[1]), (obs[1], obs[0])):
            own.append(mine)
            swapped.append(
                dict(mine, images=dict(mine["images"], **{camera: other["images"][camera]}))
            )
        # each recorded chunk cut at its episode's end, as compare() cuts the truth
        chunks = [
            actions[i : min(i + horizon, e["start"] + e["length"]), BASE_VXY].mean(0)
            for e, i in pair
        ]
        expert.append(float(np.linalg.norm(chunks[0] - chunks[1])))

    def velocity(batch):
        return np.asarray(policy.infer_batch(batch)["actions"])[:, :, BASE_VXY].mean(axis=1)

    change = np.linalg.norm(velocity(own) - velocity(swapped), axis=-1)  # [2 * pairs]
    return {
        "pairs": len(pairs),
        "velocity_change": float(change.mean()),
        "expert_difference": float(np.mean(expert)),
    }


# The near-table report: frames with the target within NEAR_M metres of the base, every
# NEAR_EVERY-th before the grasp, each command averaged over its first NEAR_STEPS steps (the
# part of the chunk a re-planning policy executes).
NEAR_M = 0.8
NEAR_EVERY = 4
NEAR_STEPS = 8


def agreement(pred: np.ndarray, truth: np.ndarray) -> dict:
    """pred, truth [n] → {"corr", "rmse", "truth_std"} (in truth's units); corr is NaN when
    either side does not vary."""
    pred, truth = np.asarray(pred, np.float64), np.asarray(truth, np.float64)
    varies = pred.std() > 0 and truth.std() > 0
    return {
        "corr": float(np.corrcoef(pred, truth)[0, 1]) if varies else float("nan"),
        "rmse": float(np.sqrt(np.mean((pred - truth) ** 2))),
        "truth_std": float(truth.std()),
    }


def near_table(policy, ds: Dataset, batch: int = 32) -> dict | None:
    """The near-table report (module docstring): {"frames", "vx"/"vy": agreement() in m/s,
    "aux": {"median_cm", "within_3cm", "lateral_median_cm"} or None}; None for a dataset
    without the privileged positions or without a frame near the target."""
    if PRIVILEGED_EXTRA not in ds.features.get("extras", {}):
        return None
    privileged = wants_privileged(policy, ds)
    actions = ds.lowdim()["action"]
    obs, target, expert = [], [], []
    for e in ds.episodes:
        for t in range(0, frames_before_stage(e, 1), NEAR_EVERY):
            frame = ds.frame(e["start"] + t)
            body = tracked_positions(frame)[0]
            if np.hypot(body[0], body[1]) > NEAR_M:
                continue
            obs.append(observation(frame, e["instruction"], privileged))
            target.append(body[:2])
            nxt = actions[e["start"] + t : e["start"] + min(t + NEAR_STEPS, e["length"])]
            expert.append(nxt[:, BASE_VXY].mean(axis=0))
    if not obs:
        return None
    pred, aux = [], []
    has_aux = bool(policy.config.pano_aux_dim)
    for lo in range(0, len(obs), batch):
        part = obs[lo : lo + batch]
        chunk = np.asarray(policy.infer_batch(part)["actions"])
        pred.append(chunk[:, :NEAR_STEPS][:, :, BASE_VXY].mean(axis=1))
        if has_aux:
            aux.append(policy.auxiliary_positions(part)[:, :2])
    pred, expert, target = np.concatenate(pred), np.stack(expert), np.stack(target)
    out = {
        "frames": len(obs),
        "vx": agreement(pred[:, 0], expert[:, 0]),
        "vy": agreement(pred[:, 1], expert[:, 1]),
        "aux": None,
    }
    if has_aux:
        guess = np.concatenate(aux)
        err = np.linalg.norm(guess - target, axis=1)
        out["aux"] = {
            "median_cm": float(np.median(err) * 100),
            "within_3cm": float(np.mean(err < 0.03)),
            "lateral_median_cm": float(np.median(np.abs(guess[:, 1] - target[:, 1])) * 100),
        }
    return out


def _share(fraction: float, n: int) -> str:
    return f"{100 * fraction:.0f}% of {n}" if n else "—"


def row_labels(results: list[dict]) -> list[str]:
    """Each result's name in the tables: its method, or "run (method)" when two results share
    a method (runs of one method differ only by their directory)."""
    methods = [r["method"] for r in results]
    if len(set(methods)) == len(methods):
        return methods
    return [f"{Path(r['checkpoint']).name} ({r['method']})" for r in results]


def _block(header: list[str], rows: list[str]) -> list[str]:
    """A further markdown table: a blank line, the header cells, the separator, the rows."""
    return ["", "| " + " | ".join(header) + " |", "|" + "---|" * len(header), *rows]


def table(results: list[dict]) -> str:
    results = [dict(r, method=label) for r, label in zip(results, row_labels(results))]
    lines = [
        "| method | setting | queries | arm RMSE (rad) | gripper acc. | base RMSE "
        "| turn agreement | at frame 0 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        for name, s in [*r["settings"].items(), ("all", r["overall"])]:
            turn = _share(s["turn_agreement"], s["turn_queries"])
            first = _share(s["first_turn_agreement"], s["first_turn_queries"])
            lines.append(
                f"| {r['method']} | {name} | {s['queries']} | {s['arm_rmse']:.3f} | "
                f"{100 * s['gripper_acc']:.1f}% | {s['base_rmse']:.3f} | {turn} | {first} |"
            )
    swaps = [(r["method"], r["panorama_swap"]) for r in results if r.get("panorama_swap")]
    if swaps:
        header = ["method", "left/right pairs", "ω change, panoramas swapped (rad/s)",
                  "turn flipped", "expert |ω| (rad/s)"]  # fmt: skip
        lines += _block(header, [
            f"| {m} | {w['pairs']} | {w['omega_change']:.3f} | {100 * w['flip_rate']:.0f}% | "
            f"{w['expert_omega']:.2f} |"
            for m, w in swaps
        ])  # fmt: skip
    views = [(r["method"], r["view_swap"]) for r in results if r.get("view_swap")]
    if views:
        header = ["method", "same-setting pairs",
                  "planar velocity change, front views swapped while braking (m/s)",
                  "expert chunks' difference (m/s)"]  # fmt: skip
        lines += _block(header, [
            f"| {m} | {v['pairs']} | {v['velocity_change']:.3f} | {v['expert_difference']:.3f} |"
            for m, v in views
        ])  # fmt: skip
    nears = [(r["method"], r["near_table"]) for r in results if r.get("near_table")]
    if nears:
        header = ["method", f"frames, target within {NEAR_M} m", "v_x: corr. / RMSE (m/s)",
                  "v_y: corr. / RMSE (m/s)", "expert std v_x / v_y (m/s)",
                  "aux head: median / within 3 cm / sideways median"]  # fmt: skip
        rows = []
        for m, n in nears:
            vx, vy, aux = n["vx"], n["vy"], n["aux"]
            head = "—"
            if aux:
                head = (
                    f"{aux['median_cm']:.1f} cm / {100 * aux['within_3cm']:.0f}% / "
                    f"{aux['lateral_median_cm']:.1f} cm"
                )
            rows.append(
                f"| {m} | {n['frames']} | {vx['corr']:.2f} / {vx['rmse']:.3f} | "
                f"{vy['corr']:.2f} / {vy['rmse']:.3f} | {vx['truth_std']:.3f} / "
                f"{vy['truth_std']:.3f} | {head} |"
            )
        lines += _block(header, rows)
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", nargs="+", required=True, help="run directories")
    p.add_argument("--data", required=True, help="held-out dataset root (experiments.collect)")
    p.add_argument("--stride", type=int, default=4, help="query every k-th frame")
    p.add_argument("--turn-threshold", type=float, default=0.2, help="rad/s of expert ω")
    p.add_argument("--batch", type=int, default=32, help="queries per policy call")
    p.add_argument("--out", default="runs/offline_eval")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.stride < 1 or args.batch < 1:
        p.error("--stride and --batch must be >= 1")
    for ckpt in args.checkpoint:
        if not Path(ckpt).exists():
            print(f"error: no checkpoint directory {ckpt}", file=sys.stderr)
            return 2
    try:
        ds = Dataset(args.data)
        results = [
            evaluate_checkpoint(
                c,
                ds,
                stride=args.stride,
                threshold=args.turn_threshold,
                batch=args.batch,
                progress=not args.no_progress,
            )  # fmt: skip
            for c in args.checkpoint
        ]
    except (DatasetError, ValueError, FileNotFoundError, KeyError, policies.PolicyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "offline.json").write_text(json.dumps(results, indent=2))
    (out / "offline.md").write_text(table(results) + "\n")
    print(table(results))
    print(f"wrote {out}/offline.json and offline.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
