"""Can the panorama path see where the target is? A supervised probe of PanoVLA's ERP route.

`python -m experiments.probe_pano --data DIR --heldout DIR [--encoder tiny] [--grid 4,8]
    [--frames 0,2,4,6,8] [--steps 600] [--out FILE.json]`

A policy can only turn towards a side table if its panorama input shows which side the target
is on. This trains, from scratch, the model's own panorama path (``PanoEncoder`` of the given
variant → ``PanoTokenAdapter`` pooled to ``grid``) with one linear head on the flattened tokens,
to name each episode's spatial setting from the ERP of its first frames, where the robot has not
yet turned. It reports the accuracy on the training frames and on frame 0 of the held-out
episodes, per setting. Held-out accuracy near chance while the training accuracy is high means
the ERP does not carry the setting at this resolution (the probe memorises); near 100% means
it does, and a policy that still fails has a learning problem, not a visibility one.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from data_pipeline.manifest import DatasetError
from data_pipeline.reader import Dataset

READOUTS = ("flat", "mean", "attention")


def load_frames(root: str, frames: tuple[int, ...]):
    """ERPs [n, H, 2H, 3] float32 in [-1, 1], setting names [n], from the given frame indices of
    every episode that has them (episodes without a panorama are skipped)."""
    ds = Dataset(root)
    if not ds.has_pano:
        raise DatasetError(f"{root}: the dataset has no panorama")
    erps, settings = [], []
    for e in ds.episodes:
        for f in frames:
            if f < e["length"]:
                erps.append(ds.frame(e["start"] + f)["pano"].astype(np.float32) / 127.5 - 1.0)
                settings.append(e["spatial_setting"])
    if not erps:
        raise DatasetError(f"{root}: no episode has frames {list(frames)}")
    return np.stack(erps), settings


def train_probe(erp, labels, *, encoder: str, grid: tuple[int, int], steps: int, batch: int,
                lr: float, seed: int, width: int = 48, encoder_params=None,
                readout: str = "flat", directions: bool = False,
                pooling: str = "mean"):  # fmt: skip
    """Fits the probe on erp [n, H, 2H, 3], labels [n] int; → predict(erp) -> [n] int.

    With encoder_params (a pretrained encoder's params tree) the encoder is that one, frozen:
    only the adapter and the head train, on its features, as a policy with a frozen encoder
    sees them. readout "flat": the head reads the flattened tokens, so it knows each token's
    cell; "mean": it reads their mean, which knows a token's direction only if the token
    carries it (``directions``: PanoTokenAdapter.directions); "attention": one learned query
    attends over them through one 16-wide key/value head, as the action expert reads the
    panorama expert at the CPU size.
    pooling: PanoTokenAdapter.pooling."""
    if readout not in READOUTS:
        raise ValueError(f"readout must be one of {READOUTS}, got {readout!r}")
    import jax
    import jax.numpy as jnp
    import optax
    from flax import linen as nn

    from panovla_jax.models import pano_encoder

    classes = int(labels.max()) + 1
    frozen = encoder_params is not None
    config = pano_encoder.get_config(encoder)
    if frozen:  # an encoder pretrained with another number of classes (its unused seg head)
        classes_there = encoder_params["seg_head"]["kernel"].shape[-1]
        config = dataclasses.replace(config, seg_classes=classes_there)

    class Probe(nn.Module):
        @nn.compact
        def __call__(self, x):  # ERP [b, H, 2H, 3] (features [b, h, w, c] if frozen) → logits
            features = x if frozen else pano_encoder.PanoEncoder(config)(x)[0]
            tokens = pano_encoder.PanoTokenAdapter(
                width=width, grid=grid, hidden=width, directions=directions, pooling=pooling
            )(features)  # [b, N_p, width]
            if readout == "attention":
                query = self.param("query", nn.initializers.normal(1.0), (16,))
                keys, values = nn.Dense(16)(tokens), nn.Dense(16)(tokens)  # [b, N_p, 16]
                weights = nn.softmax(keys @ query / 4.0, axis=-1)  # [b, N_p]
                pooled = jnp.einsum("bn,bnk->bk", weights, values)
            elif readout == "mean":
                pooled = tokens.mean(1)
            else:
                pooled = tokens.reshape(len(tokens), -1)
            return nn.Dense(classes)(pooled)

    frozen_encoder = pano_encoder.PanoEncoder(config)
    encode = jax.jit(lambda x: frozen_encoder.apply({"params": encoder_params}, x)[0])

    def inputs(x):  # what the probe module reads: the ERPs, or the frozen encoder's features
        if not frozen:
            return x
        return np.concatenate([np.asarray(encode(x[i : i + 256])) for i in range(0, len(x), 256)])

    erp = inputs(erp)
    model = Probe()
    params = model.init(jax.random.PRNGKey(seed), erp[:1])
    opt = optax.adam(lr)
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, x, y):
        def loss(p):
            return optax.softmax_cross_entropy_with_integer_labels(model.apply(p, x), y).mean()

        value, grads = jax.value_and_grad(loss)(params)
        updates, opt_state = opt.update(grads, opt_state)
        return optax.apply_updates(params, updates), opt_state, value

    rng = np.random.default_rng(seed)
    for _ in range(steps):
        idx = rng.integers(0, len(erp), min(batch, len(erp)))
        params, opt_state, _ = step(params, opt_state, erp[idx], labels[idx])
    apply = jax.jit(lambda x: model.apply(params, x).argmax(-1))

    def predict(x):
        x = inputs(x)
        return np.concatenate([np.asarray(apply(x[i : i + 256])) for i in range(0, len(x), 256)])

    return predict


def accuracy_by_setting(pred, truth, names) -> dict:
    """{"all": acc, <setting>: acc, ...} of int predictions against int truth."""
    out = {"all": float(np.mean(pred == truth))}
    for k, name in enumerate(names):
        sel = truth == k
        if sel.any():
            out[name] = float(np.mean(pred[sel] == k))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="training dataset (with panoramas)")
    p.add_argument("--heldout", required=True, help="held-out dataset (disjoint seeds)")
    p.add_argument("--encoder", default="tiny", help="panorama encoder variant")
    p.add_argument("--pretrained", help="a pretrained encoder (pretrain_pano --out), frozen: "
                   "only the adapter and head train; its variant replaces --encoder")  # fmt: skip
    p.add_argument("--grid", default="4,8", help="adapter's pooled rows,cols")
    p.add_argument("--frames", default="0,2,4,6,8", help="training frames of each episode")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--readout",
        choices=READOUTS,
        default="flat",
        help="head on the flattened tokens (knows each cell), their mean, or one attention query",
    )
    p.add_argument(
        "--directions",
        action="store_true",
        help="tokens carry their cell's viewing direction (the policy's default)",
    )
    p.add_argument(
        "--pooling",
        choices=("mean", "mean_max"),
        default="mean",
        help="how the adapter pools each cell (PanoTokenAdapter.pooling)",
    )
    p.add_argument("--out", help="write the result as JSON here")
    args = p.parse_args(argv)
    try:
        grid = tuple(int(g) for g in args.grid.split(","))
        frames = tuple(int(f) for f in args.frames.split(","))
        if len(grid) != 2 or min(grid) < 1 or min(frames) < 0 or args.steps < 1:
            raise ValueError
    except ValueError:
        print(f"probe_pano: bad --grid {args.grid!r}, --frames {args.frames!r} or --steps "
              f"{args.steps}: want ROWS,COLS >= 1, frame indices >= 0, steps >= 1",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        erp, settings = load_frames(args.data, frames)
        held_erp, held_settings = load_frames(args.heldout, (0,))
    except (DatasetError, FileNotFoundError, OSError) as e:
        print(f"probe_pano: {e}", file=sys.stderr)
        return 2
    if held_erp.shape[1:] != erp.shape[1:]:
        print(f"probe_pano: {args.heldout}: ERP {held_erp.shape[1:3]} differs from {args.data}'s "
              f"{erp.shape[1:3]}", file=sys.stderr)  # fmt: skip
        return 2
    names = sorted(set(settings))
    unknown = sorted(set(held_settings) - set(names))
    if unknown:
        print(f"probe_pano: {args.heldout}: settings {unknown} are not in {args.data}",
              file=sys.stderr)  # fmt: skip
        return 2
    labels = np.array([names.index(s) for s in settings])
    held_labels = np.array([names.index(s) for s in held_settings])
    encoder_params = None
    if args.pretrained:
        from panovla_jax.models import encoder_checkpoint

        try:
            encoder_params, meta = encoder_checkpoint.load(args.pretrained)
        except (FileNotFoundError, OSError, ValueError) as e:
            print(f"probe_pano: --pretrained {args.pretrained}: {e}", file=sys.stderr)
            return 2
        args.encoder = meta.get("variant", args.encoder)
    t0 = time.time()
    try:
        predict = train_probe(erp, labels, encoder=args.encoder, grid=grid, steps=args.steps,
                              batch=args.batch, lr=args.lr, seed=args.seed,
                              encoder_params=encoder_params, readout=args.readout,
                              directions=args.directions, pooling=args.pooling)  # fmt: skip
    except (KeyError, ValueError) as e:
        print(f"probe_pano: {e}", file=sys.stderr)
        return 2
    result = {
        "data": args.data,
        "heldout": args.heldout,
        "erp": list(erp.shape[1:3]),
        "encoder": args.encoder,
        "pretrained": args.pretrained,
        "grid": list(grid),
        "readout": args.readout,
        "directions": args.directions,
        "pooling": args.pooling,
        "steps": args.steps,
        "train_frames": len(erp),
        "heldout_episodes": len(held_erp),
        "chance": max(collections.Counter(held_settings).values()) / len(held_settings),
        "train_accuracy": accuracy_by_setting(predict(erp), labels, names),
        "heldout_accuracy": accuracy_by_setting(predict(held_erp), held_labels, names),
        "seconds": round(time.time() - t0, 1),
    }
    tr, ho = result["train_accuracy"], result["heldout_accuracy"]
    print(f"ERP {erp.shape[1]}x{erp.shape[2]}, grid {grid[0]}x{grid[1]}, {args.readout} readout"
          f"{' with directions' if args.directions else ''}, {args.pooling} pooling, "
          f"{args.steps} steps "
          f"({result['seconds']} s): train {tr['all']:.0%}, held-out frame 0 {ho['all']:.0%} "
          f"(chance {result['chance']:.0%}; "
          + ", ".join(f"{k} {v:.0%}" for k, v in ho.items() if k != "all") + ")")  # fmt: skip
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
