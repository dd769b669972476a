"""Pretrain the panorama encoder's segmentation and depth branches on simulated ERP frames.

`python -m experiments.pretrain_pano --data DIR [DIR ...] --out DIR [--variant base]`

DIR is a dataset written by `experiments.collect` (its frames carry ground-truth `pano_depth`
and `pano_seg` extras). Losses are weighted by cos(latitude) so the stretched poles of the ERP
do not dominate. The saved encoder is what `panovla` configs load frozen (`pano_encoder=DIR`).
Writes `<out>/encoder.json` (metrics), `<out>/params` and `<out>/predictions.png`.

Training uses the policy trainer's parts: its optimizer (AdamW, clip, warmup then constant lr),
train state and checkpoints. `<out>` is a run directory (`run.json`, `checkpoints/<step>`, a
step every `--save-every` steps): rerunning the same command resumes from the newest step (a
larger `--steps` trains on), another run's `<out>` is refused unless `--overwrite`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from data_pipeline import Dataset
from panovla_jax.models import encoder_checkpoint as enc_ckpt
from panovla_jax.models import pano_encoder
from panovla_jax.training import checkpoint, train_state
from panovla_jax.training.optimizer import OptimizerConfig, make_optimizer
from sim.scene import SEG_CLASSES

CHECKPOINTS = "checkpoints"  # the pretraining's own train-state checkpoints, beside params/


def load_frames(roots, pano_size, max_frames: int, seed: int):
    """ERP [n, H, 2H, 3] in [-1, 1], seg [n, H, 2H] int32, depth [n, H, 2H], valid [n, H, 2H]."""
    h, w = pano_size
    index = [(r, i) for r in roots for i in range(len(Dataset(r)))]
    rng = np.random.default_rng(seed)
    picks = rng.permutation(len(index))[:max_frames]
    datasets = {r: Dataset(r) for r in roots}
    erps, segs, depths = [], [], []
    for k in picks:
        root, i = index[k]
        frame = datasets[root].frame(i)
        extras = frame["extras"]
        for key in ("pano_seg", "pano_depth"):
            if key not in extras:
                raise ValueError(
                    f"{root}: frame {i} has no {key!r} extra; collect with experiments.collect"
                )
        erps.append(cv2.resize(frame["pano"], (w, h), interpolation=cv2.INTER_AREA))
        segs.append(
            cv2.resize(
                extras["pano_seg"].astype(np.int32).squeeze(),
                (w, h),
                interpolation=cv2.INTER_NEAREST,
            )
        )
        depths.append(
            cv2.resize(
                extras["pano_depth"].astype(np.float32).squeeze(),
                (w, h),
                interpolation=cv2.INTER_NEAREST,
            )
        )
    erp = np.stack(erps).astype(np.float32) / 127.5 - 1.0
    seg = np.stack(segs).astype(np.int32)
    depth = np.stack(depths)
    valid = np.isfinite(depth) & (depth > 0)
    depth = np.where(valid, depth, 1.0).astype(np.float32)
    return erp, seg, depth, valid


def train(
    erp,
    seg,
    depth,
    valid,
    *,
    variant: str,
    steps: int,
    batch: int,
    lr: float,
    seed: int,
    progress: bool = True,
    run_dir: Path | None = None,
    save_every: int = 100,
    overwrite: bool = False,
    run_config: dict | None = None,
    class_weights: np.ndarray | None = None,
):
    """Pretrain with the trainer's optimizer (``training.optimizer``, warmup then constant lr),
    train state and checkpoints: with ``run_dir`` a step is saved every ``save_every`` steps
    and at the end under ``<run_dir>/checkpoints``, and a rerun of the same run (same
    ``run_config``) resumes from the newest one. Batches are drawn per step from
    ``(seed, step)``, so a resumed run sees the batches an uninterrupted one would.

    class_weights [K]: per-class weights of the segmentation loss (enet_class_weights).

    Returns (params, history, held-out metrics, encoder).
    """
    cfg = pano_encoder.get_config(variant)
    enc = pano_encoder.PanoEncoder(cfg)
    n_eval = max(1, len(erp) // 10)
    train_idx = np.arange(n_eval, len(erp))
    optimizer = make_optimizer(OptimizerConfig(peak_lr=lr, warmup_steps=min(100, steps // 10)))

    def create(rng_data):
        init_rng, state_rng = jax.random.split(jax.random.wrap_key_data(rng_data))
        params = enc.init(init_rng, jnp.asarray(erp[:1]))["params"]
        return train_state.create(params, optimizer, jax.random.key_data(state_rng))

    rng_data = jax.random.key_data(jax.random.key(seed))
    state, history, mngr, start = None, [], None, None
    if run_dir is not None:
        config_json = json.dumps(run_config or {}, sort_keys=True)
        resuming = checkpoint.claim_run_dir(run_dir, config_json, overwrite=overwrite)
        mngr = checkpoint.manager(run_dir / CHECKPOINTS, keep=1, async_save=False)
        start = checkpoint.latest_step(run_dir / CHECKPOINTS) if resuming else None
    if start is not None:
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        abstract = jax.tree.map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=device),
            jax.eval_shape(create, rng_data),
        )
        params, opt_state, meta = checkpoint.restore(
            mngr, start, abstract.params, abstract.opt_state
        )
        fresh = jax.jit(create)(rng_data)
        state = fresh.replace(
            step=jnp.asarray(meta["step"], jnp.int32), trainable=params, opt_state=opt_state
        )
        history = list(meta["history"])
        print(f"resumed {run_dir} at step {start}", flush=True)
    else:
        state = jax.jit(create)(rng_data)

    weights = None if class_weights is None else jnp.asarray(class_weights)

    def loss_fn(params, x, s, d, v):
        _, aux = enc.apply({"params": params}, x)
        return pano_encoder.pano_pretrain_loss(aux, s, d, v, class_weights=weights)

    @jax.jit
    def step_fn(state, x, s, d, v):
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.trainable, x, s, d, v)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.trainable)
        trainable = optax.apply_updates(state.trainable, updates)
        return state.replace(step=state.step + 1, trainable=trainable, opt_state=opt_state), metrics

    evaluate = jax.jit(lambda p, x, s, d, v: loss_fn(p, x, s, d, v)[1])
    first = int(state.step)
    try:
        for i in tqdm(range(first, steps), desc="pretrain_pano", disable=not progress):
            rng = np.random.default_rng([seed, i])
            idx = rng.choice(train_idx, size=min(batch, len(train_idx)), replace=False)
            state, metrics = step_fn(state, erp[idx], seg[idx], depth[idx], valid[idx])
            if i == 0 or (i + 1) % max(1, steps // 10) == 0:
                history.append({"step": i + 1, **{k: float(v) for k, v in metrics.items()}})
            if mngr is not None and ((i + 1) % save_every == 0 or i + 1 == steps):
                meta = {"step": i + 1, "config": run_config, "history": history}
                checkpoint.save(mngr, i + 1, state.params, state.opt_state, meta)
    finally:
        if mngr is not None:
            mngr.wait_until_finished()
            mngr.close()
    params = state.params
    ev = evaluate(params, erp[:n_eval], seg[:n_eval], depth[:n_eval], valid[:n_eval])
    ev = {k: float(v) for k, v in ev.items()}
    ev["class_iou"] = class_iou(enc, params, erp[:n_eval], seg[:n_eval])
    return params, history, ev, enc


def class_name(k: int) -> str:
    """The simulator's name of segmentation class k (its id where it has none)."""
    return SEG_CLASSES[k] if 0 <= k < len(SEG_CLASSES) else str(k)


def enet_class_weights(seg, valid, classes: int) -> np.ndarray:
    """ENet's class weighting, 1 / ln(1.02 + p_k) for class frequency p_k over the valid pixels
    of seg [n, H, W]: about 1.4 for a class that fills the frame, at most ~50 for a rare one."""
    labels = seg[valid & (seg >= 0) & (seg < classes)]
    freq = np.bincount(labels.ravel(), minlength=classes) / max(labels.size, 1)
    return (1.0 / np.log(1.02 + freq)).astype(np.float32)


def class_iou(enc, params, erp, seg) -> dict:
    """Intersection over union of each class present in seg [n, H, 2H] (ERP resolution), the
    encoder's argmax upsampled to it: {class name: IoU}. Pixel accuracy alone hides the small
    classes a policy needs (the pen and its holder cover ~0.1% of a 64x128 ERP)."""
    apply = jax.jit(lambda x: jnp.argmax(enc.apply({"params": params}, x)[1]["seg_logits"], -1))
    h, w = seg.shape[1:]
    pred = np.concatenate(
        [
            np.stack(
                [
                    cv2.resize(p.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
                    for p in np.asarray(apply(jnp.asarray(erp[i : i + 64])))
                ]  # fmt: skip
            )
            for i in range(0, len(erp), 64)
        ]
    )
    out = {}
    for k in np.unique(seg):
        union = np.sum((pred == k) | (seg == k))
        out[class_name(int(k))] = round(float(np.sum((pred == k) & (seg == k)) / union), 4)
    return out


def prediction_sheet(enc, params, erp, seg, depth, path: Path, n: int = 3) -> None:
    """Rows of ERP | GT seg | predicted seg | GT depth | predicted depth."""
    _, aux = jax.jit(enc.apply)({"params": params}, jnp.asarray(erp[:n]))
    pred_seg = np.asarray(jnp.argmax(aux["seg_logits"], -1))
    pred_depth = np.asarray(aux["depth"][..., 0])
    h, w = erp.shape[1:3]
    palette = (np.random.default_rng(0).uniform(0, 255, (256, 3))).astype(np.uint8)

    def up(x, nearest=True):
        return cv2.resize(
            x, (w, h), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        )

    def depth_rgb(d):
        d = np.clip(d / 6.0, 0, 1)
        return cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[..., ::-1]

    rows = []
    for i in range(min(n, len(erp))):
        rgb = ((erp[i] + 1) * 127.5).astype(np.uint8)
        rows.append(
            np.concatenate(
                [
                    rgb,
                    palette[seg[i] % 256],
                    up(palette[pred_seg[i] % 256]),
                    depth_rgb(depth[i]),
                    up(depth_rgb(pred_depth[i])),
                ],
                axis=1,
            )
        )
    cv2.imwrite(str(path), np.concatenate(rows, axis=0)[..., ::-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="dataset root(s) from collect")
    p.add_argument("--out", required=True)
    p.add_argument("--variant", default="base", help="pano_encoder variant")
    p.add_argument("--pano-height", type=int, default=64, help="ERP rows (cols = 2x)")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--max-frames", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-every", type=int, default=100, help="steps between checkpoints")
    p.add_argument("--overwrite", action="store_true", help="replace --out of another run")
    p.add_argument("--class-weights", choices=("enet", "none"), default="enet",
                   help="segmentation loss weights per class: enet (1/ln(1.02 + frequency), "
                   "so the pen and its holder count) or none (plain pixel average)")  # fmt: skip
    args = p.parse_args(argv)
    if args.steps < 1 or args.save_every < 1:
        p.error("--steps and --save-every must be >= 1")
    for root in args.data:
        if not (Path(root) / "manifest.json").exists():
            print(f"error: {root} is not a dataset (no manifest.json)", file=sys.stderr)
            return 2
    try:
        pano_encoder.get_config(args.variant)
    except (KeyError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    size = (args.pano_height, 2 * args.pano_height)
    t0 = time.time()
    try:
        erp, seg, depth, valid = load_frames(args.data, size, args.max_frames, args.seed)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{len(erp)} ERP frames at {size[0]}x{size[1]} loaded in {time.time() - t0:.1f}s")
    # The loss ignores labels beyond the head's classes: a head too small for the data would
    # never learn the classes past it (the tiny encoder once had 4, blind to tables and targets).
    classes = pano_encoder.get_config(args.variant).seg_classes
    top = int(seg.max())
    if top >= classes:
        print(f"error: {', '.join(args.data)}: segmentation label {top} ({class_name(top)}) is "
              f"beyond encoder variant {args.variant!r}'s {classes} classes (seg_classes)",
              file=sys.stderr)  # fmt: skip
        return 2
    # What defines the run (its fingerprint): a rerun with these resumes, --steps may grow.
    run_config = {
        "variant": args.variant,
        "pano_size": list(size),
        "batch": args.batch,
        "lr": args.lr,
        "warmup_steps": min(100, args.steps // 10),  # train()'s warmup: part of the run
        "max_frames": args.max_frames,
        "seed": args.seed,
        "data": [str(d) for d in args.data],
        "class_weights": args.class_weights,
    }
    weights = None
    if args.class_weights == "enet":
        weights = enet_class_weights(seg, valid, classes)
        print("class weights: " + ", ".join(
            f"{class_name(k)} {w:.1f}" for k, w in enumerate(weights[: top + 1])))  # fmt: skip
    out = Path(args.out)
    try:
        params, history, metrics, enc = train(
            erp,
            seg,
            depth,
            valid,
            variant=args.variant,
            steps=args.steps,
            batch=args.batch,
            lr=args.lr,
            seed=args.seed,
            run_dir=out,
            save_every=args.save_every,
            overwrite=args.overwrite,
            run_config=run_config,
            class_weights=weights,
        )
    except checkpoint.RunMismatchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    meta = {
        "variant": args.variant,
        "pano_size": list(size),
        "steps": args.steps,
        "history": history,
        "eval": metrics,
        "data": [str(d) for d in args.data],
    }
    enc_ckpt.save(out, params, meta)
    prediction_sheet(enc, params, erp, seg, depth, out / "predictions.png")
    print(f"held-out: {metrics}")
    print(f"encoder saved to {out} (load with pano_encoder={out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
