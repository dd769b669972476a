"""Build a servable checkpoint of any of the five methods from a public π0.5 params checkpoint.

    python -m experiments.import_pi05 --params DIR --norm-stats FILE --config NAME --out DIR
        [--dim-map SPEC] [--state-dim-map SPEC] [--tokenizer FILE] [field=value ...]

--params is the public Orbax params directory (``.../params``), --norm-stats its openpi
``norm_stats.json``, --config a registered config (or a config JSON) naming the method, and
--out the new run directory, in the training layout: ``<out>/checkpoints/0/{params, opt_state,
meta}`` plus ``<out>/assets/norm_stats.json`` (and ``tokenizer.model`` with --tokenizer), which
``python -m experiments.serve --checkpoint OUT`` loads as it is.

The public model's actions and state are 32-D padded vectors in the layout of the robot it was
trained on. ``--dim-map`` says which public dim carries each of this embodiment's 17 action dims,
in ``embodiment.ACTION`` order: comma-separated indices or ranges (default ``0-16``: the first 17).
The action projections are permuted accordingly (our dim i ← public dim map[i]; our padded dims
take the unused public dims in ascending order, so the layer stays a permutation of the public
one) and the norm stats are picked by the same map (``--state-dim-map`` for the state, default:
the action map). Stats may be shorter than 32 (openpi stores the robot's unpadded width) but must
cover every mapped dim; a checkpoint whose layers do not fit the config is refused naming the
first leaf that does not fit.

Leaves the public checkpoint lacks (the panorama expert, encoder and adapter of PanoVLA) start as
training with ``pretrained=`` would start them: the model's initialisers under the config's seed,
and the pretrained panorama encoder when the config names one. Frozen leaves are stored in the
config's ``frozen_dtype`` and the optimizer state is the fresh one, as at step 0 of training.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
from flax import traverse_util
from tqdm import tqdm

from data_pipeline.transforms import NormStats
from experiments import configs, policies
from panovla_jax import embodiment
from panovla_jax.models import encoder_checkpoint, pi05_weights
from panovla_jax.models.panovla import PanoVLAModel
from panovla_jax.training import checkpoint, freeze, train_state
from panovla_jax.training.config import TrainConfig
from panovla_jax.training.optimizer import make_optimizer


class Pi05ImportError(ValueError):
    """An input that cannot be imported as asked; the message says what does not match."""


# ----------------------------------------------------------------------------- dim maps


def parse_dim_map(spec: str, *, option: str = "--dim-map") -> tuple[int, ...]:
    """ "0-13,20,21,22" → (0, 1, ..., 13, 20, 21, 22)."""
    dims: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                dims.extend(range(lo, hi + 1))
            else:
                dims.append(int(part))
        except ValueError:
            raise Pi05ImportError(f"{option}: {part!r} is not an index or a range a-b") from None
    return tuple(dims)


# --------------------------------------------------------------------------- parameters


def build_params(public: dict, cfg: TrainConfig, *, where: str) -> tuple[dict, list[str]]:
    """The model's params: public leaves where given, fresh ones elsewhere.

    Returns (params as numpy, "/"-joined paths of the fresh leaves).
    """
    model = PanoVLAModel(cfg.model)
    try:
        merged, _ = pi05_weights.merge_pi05_params(model.param_shapes(), public)
    except ValueError as e:
        raise Pi05ImportError(f"{where} does not fit config {cfg.name!r}: {e}") from None
    if cfg.pano_encoder and "pano_encoder" in merged:
        merged = encoder_checkpoint.overlay_pano(
            merged, cfg.pano_encoder, cfg.model.pano_encoder_variant
        )
    # The key training's init_state uses with `pretrained=`, so the fresh leaves are the ones a
    # fine-tuning run would start from.
    init_rng = jax.random.split(jax.random.key(cfg.seed))[0]
    return pi05_weights.fill_fresh(model, merged, init_rng)


# --------------------------------------------------------------------------- norm stats


def map_norm_stats(
    path: Path, action_dims, state_dims, public_dim: int, *, state_option: str = "--dim-map"
) -> dict[str, NormStats]:
    """The public norm_stats.json picked down to this embodiment's 17 dims.

    ``state_option`` names the option that gave ``state_dims`` (for the error messages).
    """
    try:
        obj = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise Pi05ImportError(f"{path}: no such norm stats file") from None
    except json.JSONDecodeError as e:
        raise Pi05ImportError(f"{path}: not JSON ({e})") from None
    obj = obj.get("norm_stats", obj) if isinstance(obj, dict) else obj
    if not isinstance(obj, dict):
        raise Pi05ImportError(f"{path}: not an openpi norm_stats.json")
    out = {}
    for key, dims, option in (
        ("state", state_dims, state_option),
        ("actions", action_dims, "--dim-map"),
    ):
        if key not in obj:
            raise Pi05ImportError(f"{path}: no {key!r} entry (has {', '.join(sorted(obj))})")
        try:
            stats = NormStats.from_json(obj[key], where=f"{path} [{key}]")
        except ValueError as e:
            raise Pi05ImportError(str(e)) from None
        n = stats.mean.shape[0]
        if n > public_dim:
            raise Pi05ImportError(
                f"{path} [{key}]: stats are {n}-D, longer than the checkpoint's {public_dim}-D "
                f"action layout: not the norm stats of this checkpoint"
            )
        if max(dims) >= n:
            raise Pi05ImportError(
                f"{path} [{key}]: stats are {n}-D but {option} reads public dim {max(dims)}; "
                f"map onto dims 0..{n - 1} or use the norm stats of this checkpoint"
            )
        idx = np.asarray(dims)
        out[key] = NormStats(
            mean=stats.mean[idx], std=stats.std[idx], q01=stats.q01[idx], q99=stats.q99[idx]
        )
    return out


# -------------------------------------------------------------------------------- write


def write_run(
    out: Path, cfg: TrainConfig, params: dict, stats: dict, provenance: dict, tokenizer
) -> Path:
    """``out/checkpoints/0`` (training layout) and ``out/assets`` (``experiments.policies``);
    returns the step directory."""
    optimizer = make_optimizer(cfg.optimizer)
    rng_data = jax.random.key_data(jax.random.key(cfg.seed))
    state = jax.jit(
        lambda p, r: train_state.create(
            p,
            optimizer,
            r,
            frozen_filters=cfg.frozen,
            frozen_dtype=cfg.frozen_dtype or None,
        )
    )(params, rng_data)
    stats_json = {k: v.to_json() for k, v in stats.items()}
    meta = {
        "step": 0,
        "config": json.loads(cfg.to_json()),
        "norm_stats": stats_json,
        "imported_from": provenance,
    }
    mngr = checkpoint.manager(out / policies.CHECKPOINTS, keep=1, async_save=False)
    try:
        checkpoint.save(mngr, 0, state.params, state.opt_state, meta)
        mngr.wait_until_finished()
    finally:
        mngr.close()
    policies.write_assets(out, stats, tokenizer)
    (out / policies.IMPORT_FILE).write_text(json.dumps(provenance, indent=1))
    return out / policies.CHECKPOINTS / "0"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--params", required=True, help="public π0.5 Orbax params directory")
    p.add_argument("--norm-stats", required=True, help="its openpi norm_stats.json")
    p.add_argument("--config", required=True, help="registered config name or config JSON")
    p.add_argument("--out", required=True, help="new run directory")
    p.add_argument(
        "--dim-map",
        default=f"0-{embodiment.ACTION_DIM - 1}",
        help="public dim of each of our 17 action dims (default: the first 17)",
    )
    p.add_argument(
        "--state-dim-map", default=None, help="the same for the state (default: --dim-map)"
    )
    p.add_argument("--tokenizer", default=None, help="SentencePiece model to keep in assets/")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.add_argument("overrides", nargs="*", help="config field=value overrides")
    return p.parse_args(argv)  # fmt: skip


def run(args: argparse.Namespace) -> dict:
    """The import; returns a summary. Raises Pi05ImportError / ConfigError with the reason."""
    cfg = configs.load_config(args.config, args.overrides)
    if cfg.model.real_action_dim != embodiment.ACTION_DIM:
        raise Pi05ImportError(
            f"config {cfg.name!r} has real_action_dim {cfg.model.real_action_dim}, not the "
            f"embodiment's {embodiment.ACTION_DIM}"
        )
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise Pi05ImportError(f"{out} is not empty; pass --overwrite to replace it")
    if args.tokenizer and not Path(args.tokenizer).is_file():
        raise Pi05ImportError(f"--tokenizer {args.tokenizer}: no such file")
    action_dims = parse_dim_map(args.dim_map)
    state_dims = (
        parse_dim_map(args.state_dim_map, option="--state-dim-map")
        if args.state_dim_map
        else action_dims
    )

    bar = tqdm(total=3, desc="import π0.5", unit="stage", file=sys.stderr)
    try:
        bar.set_postfix_str("reading the public checkpoint")
        try:
            public = pi05_weights.load_pi05_params(args.params)
        except (FileNotFoundError, ValueError) as e:
            raise Pi05ImportError(str(e)) from None
        try:
            public_dim = pi05_weights.public_action_dim(public, args.params)
        except ValueError as e:
            raise Pi05ImportError(str(e)) from None
        if public_dim != cfg.model.action_dim:
            raise Pi05ImportError(
                f"{args.params}: the checkpoint's actions are {public_dim}-D (action_in_proj/"
                f"kernel {tuple(public['action_in_proj']['kernel'].shape)}) but config "
                f"{cfg.name!r} pads to model.action_dim={cfg.model.action_dim}"
            )
        try:
            pi05_weights.check_dim_map(action_dims, public_dim)
            pi05_weights.check_dim_map(state_dims, public_dim, option="--state-dim-map")
        except ValueError as e:
            raise Pi05ImportError(str(e)) from None
        stats = map_norm_stats(
            Path(args.norm_stats),
            action_dims,
            state_dims,
            public_dim,
            state_option="--state-dim-map" if args.state_dim_map else "--dim-map",
        )
        bar.update(1)

        bar.set_postfix_str("merging")
        perm = pi05_weights.action_permutation(action_dims, public_dim)
        public_ours = pi05_weights.permute_action_projections(public, perm)
        params, fresh = build_params(public_ours, cfg, where=args.params)
        bar.update(1)

        bar.set_postfix_str("writing")
        if out.exists() and args.overwrite:
            shutil.rmtree(out)
        out.mkdir(parents=True, exist_ok=True)
        provenance = {
            "pi05_params": str(args.params),
            "norm_stats": str(args.norm_stats),
            "config": cfg.name,
            "dim_map": list(action_dims),
            "state_dim_map": list(state_dims),
            "fresh_leaves": fresh,
        }
        step_dir = write_run(out, cfg, params, stats, provenance, args.tokenizer)
        bar.update(1)
    finally:
        bar.close()
    total = len(traverse_util.flatten_dict(params))
    from_public = len(traverse_util.flatten_dict(public))
    return {
        "step_dir": step_dir,
        "from_public": from_public,
        "from_encoder": total - from_public - len(fresh),
        "fresh": fresh,
        "config": cfg,
    }


def _group(path: str) -> str:
    """A leaf's module group for the summary: the Gemma expert, else the top-level module."""
    expert = freeze.expert_index(path)
    return path.split("/")[0] if expert is None else f"PaliGemma/llm expert {expert}"


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        summary = run(args)
    except (Pi05ImportError, configs.ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    groups = sorted({_group(p) for p in summary["fresh"]})
    parts = [f"{summary['from_public']} leaves from {args.params}"]
    if summary["from_encoder"]:
        encoder = summary["config"].pano_encoder
        parts.append(f"{summary['from_encoder']} from the panorama encoder {encoder}")
    parts.append(f"{len(summary['fresh'])} fresh ({', '.join(groups) or 'none'})")
    print(f"{summary['config'].model.method}: {', '.join(parts)}; wrote {summary['step_dir']}")
    print(f"serve it: python -m experiments.serve --checkpoint {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
