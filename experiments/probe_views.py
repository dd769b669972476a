"""Can the local views locate the target? A supervised probe of the model's image route.

`python -m experiments.probe_views --data DIR [--camera front] [--variant tiny/14] [--size 28]
    [--heldout-episodes 30] [--every 4] [--steps 1500] [--out FILE.json] [--save-encoder DIR]
    [--frames FILE.npz] [--head linear|keypoints] [--body NAME] [--train-near]`

An image policy can only drive to the pen if its local views tell it where the pen is, to about
the stop tolerance (a few centimetres). This trains, from scratch, the model's own image encoder
(SigLIP ``variant`` at ``size``², every patch token kept, as the policy reads them, or a
keypoint encoder ``kp<K>x<C>d<D>[-relu]``, its K tokens) with one
linear head on the flattened tokens, to regress the task's tracked bodies' positions in the
robot's current base frame (``privileged_state``: x forward, y left, metres) from one camera,
on every ``every``-th frame before the grasp. The last ``heldout-episodes`` episodes of the
dataset (their own reset seeds) are held out. It reports the held-out error of each body against
a probe that always answers the training mean, overall, per setting, and for the frames where the
body is within ``near`` metres of the base (the last part of the approach, where the stop is
decided). A held-out error near the mean predictor's means the view does not show the body at
this resolution and encoder size; an error of a few centimetres means it does, and a policy that
still fails to approach has a learning problem, not a visibility one.

``--head keypoints`` (keypoint encoders) reads the keypoints' coordinates and presences through
an MLP instead of the tokens through one layer; with ``--body pen --train-near`` (fit the pen
alone, on the frames where it is within ``near``) it is the recipe of the exploration run that
placed the pen to 1.3 cm at 56² in 20,000 steps on an H200 (experiments/RESULTS.md, 2026-12-24,
seventh session; that long run was made with the script, not with this option).

``--save-encoder`` keeps the trained SigLIP (without the probe's head) for a policy:
``image_encoder=DIR frozen=siglip_body`` in a training config whose ``model.siglip_variant`` and
``model.image_size`` are these.

``--frames FILE.npz`` keeps the decoded split (the camera's recorded frames and the targets),
written the first time and read after: other encoders and sizes are then probed without decoding
the dataset again, or on a machine that does not have it (a GPU's, where a dataset of 1.8 GB does
not travel and a frame file of one camera does).

``size`` below the recorded side resamples by area averaging (each output pixel the mean of the
recorded pixels it covers), which is close to, not the same as, rendering at that size.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

from data_pipeline.manifest import DatasetError
from data_pipeline.reader import Dataset
from data_pipeline.transforms import PRIVILEGED_EXTRA, frames_before_stage, tracked_positions
from panovla_jax import embodiment

TASK_BODIES = {  # the tracked bodies in sim.tasks' order, three coordinates each in the extra
    "move_pen": ("pen", "pen_holder"),
}


def area_resize(images: np.ndarray, size: int) -> np.ndarray:
    """[n, s, s, 3] uint8 → [n, size, size, 3] float32 (0..255), each output pixel the mean of
    the s/size × s/size input pixels it covers; s must be a multiple of size."""
    s = images.shape[1]
    if s == size:
        return images.astype(np.float32)
    if s % size:
        raise ValueError(f"the recorded views are {s} px, not a multiple of --size {size}")
    k = s // size
    return images.reshape(len(images), size, k, size, k, 3).astype(np.float32).mean((2, 4))


def load_frames(episodes: list[tuple[Dataset, dict]], camera: str, every: int):
    """(images uint8 [n, s, s, 3] as recorded, targets [n, 2k] x/y of each tracked body in the
    current base frame, settings [n]) from every ``every``-th frame of ``episodes`` (pairs of a
    dataset and one of its episodes) before their grasp (the second stage's first frame; the
    whole episode if it never came)."""
    for ds in {id(ds): ds for ds, _ in episodes}.values():
        if camera not in ds.features["images"]:
            raise DatasetError(
                f"{ds.root}: no camera {camera!r} (it has {sorted(ds.features['images'])})"
            )
        if PRIVILEGED_EXTRA not in ds.features.get("extras", {}):
            raise DatasetError(
                f"{ds.root}: no {PRIVILEGED_EXTRA!r} extra (the bodies' positions); collect again"
            )
    images, targets, settings = [], [], []
    for ds, e in episodes:
        for t in range(0, frames_before_stage(e, 1), every):
            frame = ds.frame(e["start"] + t)
            images.append(frame["images"][camera])
            positions = tracked_positions(frame)
            targets.append(positions[:, :2].reshape(-1))
            settings.append(e["spatial_setting"])
    if not images:
        raise DatasetError("no frames to probe")
    return np.stack(images), np.stack(targets), settings


def model_range(images: np.ndarray, size: int) -> np.ndarray:
    """uint8 [n, s, s, 3] → float32 [n, size, size, 3] in [-1, 1], as the encoder reads them."""
    return area_resize(images, size) / 127.5 - 1.0


# What a frame file records besides the arrays; a file made with other values is refused.
FRAME_KEYS = ("task", "camera", "every", "heldout_episodes", "train_episodes")
_FRAME_ARRAYS = ("train_images", "train_targets", "held_images", "held_targets", "held_settings")


def save_frames(path: Path, frames: dict, meta: dict) -> None:
    """Write the loaded split (``frames``: train/held images, targets, settings) to ``path``
    (.npz, written whole or not at all), so that other encoders and sizes are probed on a
    machine without the dataset, or without decoding it again."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, meta=json.dumps(meta), **frames)
    tmp.replace(path)


def read_frames(path: Path, expected: dict) -> tuple[dict, dict]:
    """(frames, meta) of a file :func:`save_frames` wrote; ValueError naming the first field
    whose recorded value differs from ``expected``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            frames = {k: z[k] for k in z.files if k != "meta"}
    except (zipfile.BadZipFile, KeyError, ValueError):  # ValueError: not .npy, .npz or JSON
        raise ValueError(f"{path}: not a frame file of experiments.probe_views") from None
    missing = [k for k in _FRAME_ARRAYS if k not in frames]
    if missing:
        raise ValueError(f"{path}: lacks {', '.join(missing)}")
    for key in FRAME_KEYS:
        if meta.get(key) != expected[key]:
            raise ValueError(f"{path}: recorded with {key} {meta.get(key)!r}, asked for "
                             f"{expected[key]!r}")  # fmt: skip
    return frames, meta


PROBE_HEADS = ("linear", "keypoints")
KEYPOINT_HEAD_HIDDEN = 256  # the "keypoints" head's hidden width


def train_probe(images, targets, *, variant: str, steps: int, batch: int, lr: float, seed: int,
                head: str = "linear"):  # fmt: skip
    """Fits encoder + head on images [n, s, s, 3], targets [n, d] (standardised inside);
    → (predict(images) -> [n, d] in the targets' units, the encoder's params tree). The encoder
    is built as the policy builds its local-view SigLIP (scanned blocks), so the tree fits
    ``PaliGemma/img`` there.

    head "linear": one Dense layer on the flattened tokens. "keypoints" (keypoint encoders
    only): a GELU MLP (KEYPOINT_HEAD_HIDDEN) on the flattened keypoint coordinates and
    presences [b, 3K], the encoder's intermediates, so that the probe reads where each map fired
    rather than the tokens' learned embedding of it (what moved a from-scratch keypoint encoder
    onto the pen, experiments/RESULTS.md)."""
    import jax
    import jax.numpy as jnp
    import optax
    from flax import linen as nn

    from panovla_jax.models import keypoint_encoder, siglip

    if head not in PROBE_HEADS:
        raise ValueError(f"head must be one of {', '.join(PROBE_HEADS)}, got {head!r}")
    if head == "keypoints" and not keypoint_encoder.is_variant(variant):
        raise ValueError(
            f"--head keypoints needs a keypoint encoder 'kp<K>x<C>d<D>', not {variant!r}"
        )

    def make_encoder():  # built inside the probe, so that its params sit under "img"
        if keypoint_encoder.is_variant(variant):
            return keypoint_encoder.Module(variant=variant, name="img")
        return siglip.Module(variant=variant, remat=False, dtype_mm="float32", name="img")

    mean, std = targets.mean(0), targets.std(0) + 1e-6
    y_all = (targets - mean) / std

    class Probe(nn.Module):
        @nn.compact
        def __call__(self, x):  # [b, s, s, 3] → [b, d]
            tokens, found = make_encoder()(x)  # [b, n, width]
            if head == "keypoints":
                feats = jnp.concatenate([found["coords"], found["presence"][..., None]], -1)
                hidden = nn.gelu(nn.Dense(KEYPOINT_HEAD_HIDDEN)(feats.reshape(len(feats), -1)))
                return nn.Dense(targets.shape[1])(hidden)
            return nn.Dense(targets.shape[1])(tokens.reshape(len(tokens), -1))

    model = Probe()
    params = model.init(jax.random.PRNGKey(seed), images[:1])
    schedule = optax.cosine_decay_schedule(lr, steps)
    opt = optax.adamw(schedule, weight_decay=1e-4)
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, x, y):
        def loss(p):
            return ((model.apply(p, x) - y) ** 2).mean()

        value, grads = jax.value_and_grad(loss)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    rng = np.random.default_rng(seed)
    for _ in range(steps):
        idx = rng.integers(0, len(images), min(batch, len(images)))
        params, opt_state, _ = step(params, opt_state, images[idx], y_all[idx])
    apply = jax.jit(lambda x: model.apply(params, x))

    def predict(x):
        out = np.concatenate([np.asarray(apply(x[i : i + 256])) for i in range(0, len(x), 256)])
        return out * std + mean

    return predict, jax.device_get(params["params"]["img"])


COLOUR_CHANNELS = ("red", "green", "blue")


def colour_centroid(images: np.ndarray, channel: str, margin: float = 20.0):
    """A hand-made detector: per image [n, s, s, 3] uint8, the centroid (u, v) [n, 2] in pixels
    of the pixels whose ``channel`` exceeds both others by more than ``margin`` levels, each
    weighted by that excess, and whether any pixel did [n] bool."""
    x = images.astype(np.float32)
    c = COLOUR_CHANNELS.index(channel)
    others = [i for i in range(3) if i != c]
    excess = np.clip(x[..., c] - np.maximum(x[..., others[0]], x[..., others[1]]) - margin, 0, None)
    mass = excess.sum(axis=(1, 2))
    centre = np.arange(images.shape[1], dtype=np.float32) + 0.5
    u = (excess.sum(axis=1) * centre).sum(axis=1) / np.maximum(mass, 1e-6)
    v = (excess.sum(axis=2) * centre).sum(axis=1) / np.maximum(mass, 1e-6)
    return np.stack([u, v], axis=1), mass > 0


def _cubic(uv: np.ndarray) -> np.ndarray:
    """[n, 2] → [n, 10] the monomials of u, v up to degree 3."""
    u, v = uv[:, 0] / 100.0, uv[:, 1] / 100.0  # O(1) columns for the least squares
    return np.stack(
        [np.ones_like(u), u, v, u * u, u * v, v * v, u**3, u * u * v, u * v * v, v**3], 1
    )


def colour_baseline(x, y, hx, channel: str):
    """The target's (first tracked body's) x, y [m, 2] on held-out images ``hx`` from a
    :func:`colour_centroid` detector and a cubic least-squares map from its centroid to the
    position, fitted on the training images ``x`` [n, s, s, 3] and targets ``y`` [n, >=2]
    where the detector fired; where it does not fire on a held-out image, the training mean.
    What a learned encoder should at least reach from these pixels (experiments/RESULTS.md)."""
    uv, seen = colour_centroid(x, channel)
    if seen.sum() < 10:
        raise ValueError(f"the {channel} detector fired on {seen.sum()} training images")
    coef, *_ = np.linalg.lstsq(_cubic(uv[seen]), y[seen, :2], rcond=None)
    huv, hseen = colour_centroid(hx, channel)
    pred = np.where(hseen[:, None], _cubic(huv) @ coef, y[:, :2].mean(0))
    return pred, hseen


def errors(pred, truth, bodies, settings, near: float, baseline) -> dict:
    """Per body: {"frames", "rmse_cm", "median_cm", "within_3cm", the median absolute forward
    and lateral errors ("forward_median_abs_cm", "lateral_median_abs_cm"), the same three of the
    ``baseline`` (the training mean) as "baseline_*", per setting, "near": all of it on frames
    within ``near`` m} of the planar position error."""
    out = {}
    for k, body in enumerate(bodies):
        sl = slice(2 * k, 2 * k + 2)
        diff = (pred[:, sl] - truth[:, sl]) * 100.0  # [n, 2] cm, (forward, left)
        err = np.linalg.norm(diff, axis=1)
        base = np.linalg.norm(baseline[sl][None] - truth[:, sl], axis=1) * 100.0
        dist = np.linalg.norm(truth[:, sl], axis=1)
        names = np.array(settings)
        out[body] = {
            **_summary(err, diff, base, np.ones(len(err), bool)),
            "near": _summary(err, diff, base, dist <= near),
            "settings": {s: _summary(err, diff, base, names == s) for s in sorted(set(settings))},
        }
    return out


def _summary(err, diff, base, sel) -> dict | None:
    """The figures of errors() over the frames ``sel`` [n] bool (err, base: [n] cm; diff
    [n, 2] cm the signed forward and lateral errors)."""
    if not sel.any():
        return None
    return {
        "frames": int(sel.sum()),
        "rmse_cm": float(np.sqrt((err[sel] ** 2).mean())),
        "median_cm": float(np.median(err[sel])),
        "forward_median_abs_cm": float(np.median(np.abs(diff[sel, 0]))),
        "lateral_median_abs_cm": float(np.median(np.abs(diff[sel, 1]))),
        "within_3cm": float((err[sel] <= 3.0).mean()),
        "baseline_rmse_cm": float(np.sqrt((base[sel] ** 2).mean())),
        "baseline_median_cm": float(np.median(base[sel])),
        "baseline_within_3cm": float((base[sel] <= 3.0).mean()),
    }


def _load_split(args, expected: dict) -> tuple[dict, dict]:
    """Decode the training and held-out frames of the datasets (their episodes in order, the
    last ``heldout_episodes`` held out): (frames, meta) as a frame file holds them."""
    episodes = []
    for root in args.data:
        ds = Dataset(root)
        episodes += [(ds, e) for e in ds.episodes if e["task"] == args.task]
    if len(episodes) <= args.heldout_episodes:
        raise DatasetError(f"{', '.join(args.data)}: {len(episodes)} {args.task} episodes, need "
                           f"more than --heldout-episodes {args.heldout_episodes}")  # fmt: skip
    train, held = episodes[: -args.heldout_episodes], episodes[-args.heldout_episodes :]
    if args.train_episodes > len(train):
        raise DatasetError(f"--train-episodes {args.train_episodes}: only {len(train)} episodes "
                           "are left for training")  # fmt: skip
    train = train[: args.train_episodes or None]
    x, y, _ = load_frames(train, args.camera, args.every)
    hx, hy, held_settings = load_frames(held, args.camera, args.every)
    frames = {"train_images": x, "train_targets": y, "held_images": hx, "held_targets": hy,
              "held_settings": np.array(held_settings)}  # fmt: skip
    return frames, {**expected, "data": [str(d) for d in args.data],
                    "train_episodes_used": len(train)}  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--data", nargs="+",
        help="dataset(s) (experiments.collect) with the extra; several are read as one, in order",
    )  # fmt: skip
    p.add_argument(
        "--train-episodes", type=int, default=0,
        help="train on the first N episodes before the held-out ones (0: all of them)",
    )  # fmt: skip
    p.add_argument(
        "--frames", metavar="FILE.npz",
        help="the decoded frames: read from FILE if it exists (no --data needed), else written "
        "there after decoding --data (to probe other encoders or sizes without the dataset)",
    )  # fmt: skip
    p.add_argument("--task", default="move_pen", choices=sorted(TASK_BODIES))
    p.add_argument("--camera", default="front", choices=embodiment.LOCAL_CAMERAS)
    p.add_argument(
        "--variant", default="tiny/14",
        help="the local-view encoder: SigLIP '<size>/<patch>' (the CPU tier's tiny/14) or a "
        "keypoint encoder 'kp<K>x<C>d<D>[-relu]' (e.g. kp16x32d3)",
    )  # fmt: skip
    p.add_argument("--size", type=int, default=0, help="view side in px (0: as recorded)")
    p.add_argument("--heldout-episodes", type=int, default=30)
    p.add_argument("--every", type=int, default=4, help="every k-th frame before the grasp")
    p.add_argument("--near", type=float, default=0.8, help="metres: the approach's last part")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--head", choices=PROBE_HEADS, default="linear",
        help="linear: one layer on the flattened tokens; keypoints (kp variants): an MLP on the "
        "keypoints' coordinates and presences",
    )  # fmt: skip
    p.add_argument(
        "--body", help="train and report this tracked body alone (move_pen: pen or pen_holder)"
    )
    p.add_argument(
        "--train-near", action="store_true",
        help="train only on frames whose (first, or --body) body is within --near metres",
    )  # fmt: skip
    p.add_argument(
        "--colour-baseline", choices=COLOUR_CHANNELS,
        help="also report a hand-made detector of the target's colour (the pen: blue): the "
        "centroid of the pixels where this channel leads by 20 levels, mapped to the position "
        "by a cubic fitted on the training frames",
    )  # fmt: skip
    p.add_argument("--out", help="write the result as JSON here")
    p.add_argument("--save-encoder", help="keep the trained SigLIP here (encoder_checkpoint)")
    args = p.parse_args(argv)
    if (min(args.steps, args.every, args.heldout_episodes, args.batch) < 1
            or min(args.size, args.train_episodes) < 0):  # fmt: skip
        print(f"probe_views: --steps {args.steps}, --every {args.every}, --heldout-episodes "
              f"{args.heldout_episodes} and --batch {args.batch} must be >= 1, --size "
              f"{args.size} and --train-episodes {args.train_episodes} >= 0",
              file=sys.stderr)  # fmt: skip
        return 2
    expected = {"task": args.task, "camera": args.camera, "every": args.every,
                "heldout_episodes": args.heldout_episodes,
                "train_episodes": args.train_episodes}  # fmt: skip
    frames_path = Path(args.frames) if args.frames else None
    try:
        if frames_path is not None and frames_path.exists():
            frames, meta = read_frames(frames_path, expected)
            if args.data and [str(d) for d in args.data] != meta["data"]:
                raise ValueError(f"{frames_path}: decoded from {', '.join(meta['data'])}, not "
                                 f"--data {' '.join(args.data)}")  # fmt: skip
        elif not args.data:
            raise ValueError("--data is required unless --frames names an existing file")
        else:
            frames, meta = _load_split(args, expected)
            if frames_path is not None:
                save_frames(frames_path, frames, meta)
        recorded = int(frames["train_images"].shape[1])
        size = args.size or recorded
        x, y = model_range(frames["train_images"], size), frames["train_targets"]
        hx, hy = model_range(frames["held_images"], size), frames["held_targets"]
        held_settings = [str(v) for v in frames["held_settings"]]
    except (DatasetError, FileNotFoundError, OSError, KeyError, ValueError) as e:
        print(f"probe_views: {e}", file=sys.stderr)
        return 2
    bodies = TASK_BODIES[args.task]
    if y.shape[1] != 2 * len(bodies):
        print(f"probe_views: {args.data}: {PRIVILEGED_EXTRA} has {y.shape[1] // 2} bodies, "
              f"{args.task} tracks {len(bodies)}", file=sys.stderr)  # fmt: skip
        return 2
    if args.body is not None:
        if args.body not in bodies:
            print(f"probe_views: --body {args.body}: {args.task} tracks {', '.join(bodies)}",
                  file=sys.stderr)  # fmt: skip
            return 2
        k = bodies.index(args.body)
        bodies, y, hy = (args.body,), y[:, 2 * k : 2 * k + 2], hy[:, 2 * k : 2 * k + 2]
    fit_x, fit_y = x, y
    if args.train_near:
        keep = np.linalg.norm(y[:, :2], axis=1) <= args.near
        if not keep.any():
            print(f"probe_views: --train-near: no training frame has {bodies[0]} within "
                  f"--near {args.near} m", file=sys.stderr)  # fmt: skip
            return 2
        fit_x, fit_y = x[keep], y[keep]
    t0 = time.time()
    try:
        predict, encoder = train_probe(fit_x, fit_y, variant=args.variant, steps=args.steps,
                                       batch=args.batch, lr=args.lr, seed=args.seed,
                                       head=args.head)  # fmt: skip
    except ValueError as e:
        print(f"probe_views: {e}", file=sys.stderr)
        return 2
    baseline = fit_y.mean(0)
    data = meta["data"][0] if len(meta["data"]) == 1 else meta["data"]  # as given
    result = {
        "data": data,
        "camera": args.camera,
        "recorded": recorded,
        "size": size,
        "variant": args.variant,
        "steps": args.steps,
        "head": args.head,
        "bodies": list(bodies),
        "train_near": args.train_near,
        "train_frames": len(fit_x),
        "heldout_frames": len(hx),
        "heldout_episodes": args.heldout_episodes,
        "train_episodes": meta.get("train_episodes_used"),
        "near_m": args.near,
        "train": errors(predict(x), y, bodies, ["all"] * len(x), args.near, baseline),
        "heldout": errors(predict(hx), hy, bodies, held_settings, args.near, baseline),
        "seconds": round(time.time() - t0, 1),
    }
    if args.colour_baseline:
        pred, seen = colour_baseline(frames["train_images"], y, frames["held_images"],
                                     args.colour_baseline)  # fmt: skip
        near = np.linalg.norm(hy[:, :2], axis=1) <= args.near
        result["colour_baseline"] = {
            "channel": args.colour_baseline,
            "fired_near": float(seen[near].mean()) if near.any() else None,
            "heldout": errors(
                pred, hy[:, :2], bodies[:1], held_settings, args.near, y[:, :2].mean(0)
            ),
        }
        b = result["colour_baseline"]["heldout"][bodies[0]]["near"]
        if b:
            print(f"{args.colour_baseline} detector + cubic, {bodies[0]}: within {args.near} m "
                  f"({b['frames']} frames, the detector fired in "
                  f"{result['colour_baseline']['fired_near']:.0%}): median {b['median_cm']:.1f} "
                  f"cm, {b['within_3cm']:.0%} within 3 cm")  # fmt: skip
    for body in bodies:
        tr, ho = result["train"][body], result["heldout"][body]
        near = ho["near"]
        near_txt = (f"; within {args.near} m ({near['frames']} frames): RMSE {near['rmse_cm']:.1f} "
                    f"cm, median {near['median_cm']:.1f}, {near['within_3cm']:.0%} within 3 cm "
                    f"(mean predictor {near['baseline_rmse_cm']:.1f}, "
                    f"{near['baseline_median_cm']:.1f}, {near['baseline_within_3cm']:.0%})"
                    ) if near else ""  # fmt: skip
        print(
            f"{args.camera} {size}² {args.variant}, {args.steps} steps ({result['seconds']} s), "
            f"{body}: held-out RMSE {ho['rmse_cm']:.1f} cm (mean predictor "
            f"{ho['baseline_rmse_cm']:.1f}), median {ho['median_cm']:.1f}, "
            f"{ho['within_3cm']:.0%} within 3 cm; train {tr['rmse_cm']:.1f}{near_txt}"
        )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1))
    if args.save_encoder:
        from panovla_jax.models import encoder_checkpoint

        kind = encoder_checkpoint.image_encoder_kind(args.variant)
        saved = {"kind": kind, "variant": args.variant, "image_size": size,
                 "camera": args.camera, "data": data, "steps": args.steps,
                 "heldout": result["heldout"]}  # fmt: skip
        encoder_checkpoint.save(args.save_encoder, encoder, saved)
        print(f"wrote the encoder to {args.save_encoder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
