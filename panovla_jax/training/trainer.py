"""Building a sharded train state and the jitted step for a config.

Parameters are created directly in their sharded layout (shapes from eval_shape, shardings
from the FSDP rule), optionally overlaid with public π0.5 weights, then split into trainable
and frozen parts. :meth:`Trainer.checkpoint_meta` and :meth:`Trainer.restore_state` are the two
halves of resume: what a checkpoint's meta holds (step, config, norm stats, the data loader's
state) and the train state and loader state rebuilt from it in their shardings.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging

import flax.traverse_util
import jax
import numpy as np
import optax
from jax.sharding import Mesh

from panovla_jax.models import encoder_checkpoint, pi05_weights
from panovla_jax.models.observation import Observation
from panovla_jax.models.panovla import PanoVLAModel
from panovla_jax.training import checkpoint, freeze, sharding, train_state
from panovla_jax.training.config import TrainConfig
from panovla_jax.training.optimizer import make_optimizer
from panovla_jax.training.train_step import train_step

log = logging.getLogger(__name__)


@dataclasses.dataclass
class Trainer:
    """Everything the loop needs: model, optimizer, mesh, shardings and the jitted step."""

    config: TrainConfig
    mesh: Mesh
    model: PanoVLAModel
    optimizer: optax.GradientTransformation
    state_shardings: train_state.TrainState
    step_fn: object  # jitted (state, batch) -> (state, metrics)

    @property
    def global_batch_size(self) -> int:
        return self.config.batch_size_per_device * self.mesh.devices.size

    @property
    def local_batch_size(self) -> int:
        return self.global_batch_size // jax.process_count()

    def abstract_state(self) -> train_state.TrainState:
        return jax.eval_shape(self._create, jax.random.key_data(jax.random.key(0)))

    def state_rng(self) -> jax.Array:
        """The train state's base key data (what init_state puts in `rng`)."""
        rng = jax.random.key(self.config.seed)
        return jax.random.key_data(jax.random.split(rng)[1])

    def _create(self, rng_data, params=None):
        rng = jax.random.wrap_key_data(rng_data)
        init_rng, state_rng = jax.random.split(rng)
        if params is None:
            params = self.model.init(init_rng)
        return train_state.create(
            params,
            self.optimizer,
            jax.random.key_data(state_rng),
            frozen_filters=self.config.frozen,
            frozen_dtype=self.config.frozen_dtype or None,
        )

    def init_state(self) -> train_state.TrainState:
        """Fresh state, created in place with its shardings; pretrained parts overlaid."""
        cfg = self.config
        rng_data = jax.random.key_data(jax.random.key(cfg.seed))
        if not (cfg.pretrained or cfg.pano_encoder or cfg.image_encoder):
            return jax.jit(self._create, out_shardings=self.state_shardings)(rng_data)
        return jax.jit(self._create, out_shardings=self.state_shardings)(
            rng_data, self.initial_params()
        )

    def initial_params(self) -> dict:
        """The fresh parameters init_state starts from, on the host: the model's init from the
        seed, with the pretrained parts (π0.5, panorama and local-view encoders) laid over."""
        cfg = self.config
        rng_data = jax.random.key_data(jax.random.key(cfg.seed))
        init_rng = jax.random.split(jax.random.wrap_key_data(rng_data))[0]
        params = jax.device_get(jax.jit(self.model.init)(init_rng))
        if cfg.pretrained:
            public = pi05_weights.load_pi05_params(cfg.pretrained)
            params, kept = pi05_weights.merge_pi05_params(params, public)
            log.info("loaded π0.5 weights from %s; %d leaves fresh", cfg.pretrained, len(kept))
        if cfg.pano_encoder:
            params = encoder_checkpoint.overlay_pano(
                params, cfg.pano_encoder, cfg.model.pano_encoder_variant
            )
            log.info("loaded the panorama encoder from %s", cfg.pano_encoder)
        if cfg.image_encoder:
            params = encoder_checkpoint.overlay_image(
                params, cfg.image_encoder, cfg.model.siglip_variant
            )
            log.info("loaded the local-view encoder from %s", cfg.image_encoder)
        return params

    def feature_plan(self) -> tuple[dict, object]:
        """What a feature cache (``data.feature_cache``) holds for this run: (spec, encode).

        The fields are those the model can take in place of pixels
        (PanoVLAModel.cacheable_features) whose parameters all stay frozen here; spec names
        them with the input sizes, the encoders' architecture and a digest of those
        parameters as training holds them (frozen_dtype applied), so the cached values are
        the ones the model would compute. encode(samples) maps transformed samples (the
        loader's, unbatched) to {field: np.ndarray [n, ...]}. ValueError naming the frozen
        groups to add when no field qualifies.
        """
        cfg, model = self.config, self.model
        params = self.initial_params()
        flat = {"/".join(k): v for k, v in flax.traverse_util.flatten_dict(params).items()}
        frozen = freeze.frozen_paths(params, cfg.frozen)
        fields, digests, training = [], {}, {}
        for field in model.cacheable_features():
            prefixes = model.feature_param_prefixes(field)
            used = [k for k in flat if k.startswith(prefixes)]
            trains = [k for k in used if k not in frozen]
            if trains:
                training[field] = trains[0]
                continue
            fields.append(field)
        if not fields:
            why = "; ".join(f"{f} depends on {p}, which trains" for f, p in training.items())
            raise ValueError(
                f"data.feature_cache: nothing to cache for {cfg.model.method} with "
                f"frozen={list(cfg.frozen)} ({why or 'no cacheable encoder'}); freeze the "
                "encoders (frozen=siglip_body for a keypoint encoder, pano_encoder for PanoVLA's)"
            )
        if cfg.frozen_dtype:
            dt = np.dtype(jax.numpy.dtype(cfg.frozen_dtype))
            flat = {k: (np.asarray(v).astype(dt) if k in frozen else v) for k, v in flat.items()}
        for field in fields:
            digests[field] = _params_digest(flat, model.feature_param_prefixes(field))
        m = cfg.model
        spec = {
            "fields": fields,
            "image_size": list(m.image_size),
            "pano_size": list(m.pano_size),
            "siglip_variant": m.siglip_variant,
            "pano_encoder_variant": m.pano_encoder_variant,
            "pano_token_grid": list(m.pano_token_grid),
            "pano_token_pooling": m.pano_token_pooling,
            "pano_token_directions": m.pano_token_directions,
            "hidden_cameras": list(getattr(cfg.data, "hidden_cameras", ())),
            "digests": digests,
        }
        params_used = flax.traverse_util.unflatten_dict(
            {tuple(k.split("/")): v for k, v in flat.items()}
        )
        run = jax.jit(lambda p, o: model.frozen_features(p, o, fields))

        def encode(samples: list[dict]) -> dict[str, np.ndarray]:
            obs = jax.tree.map(lambda *x: np.stack(x), *[s["observation"] for s in samples])
            # The encoders read no prompt: an empty one completes the observation.
            obs.setdefault("tokenized_prompt", np.zeros((len(samples), 1), np.int32))
            obs.setdefault("tokenized_prompt_mask", np.zeros((len(samples), 1), bool))
            return jax.device_get(run(params_used, Observation.from_dict(obs)))

        return spec, encode

    def checkpoint_meta(self, step: int, loader_state, norm_stats: dict | None = None) -> dict:
        """The meta saved with a step: what resume and inference read back.

        loader_state: the data iterator's get_state() (grain bytes or a JSON value);
        norm_stats: {"state"|"actions": NormStats.to_json()} or None (synthetic data).
        """
        return {
            "step": int(step),
            "config": json.loads(self.config.to_json()),
            "norm_stats": norm_stats,
            "loader_state": _loader_state_to_json(loader_state),
        }

    def save(self, mngr, state: train_state.TrainState, meta: dict) -> None:
        """One (asynchronous) checkpoint of `state` at meta["step"]."""
        checkpoint.save(mngr, meta["step"], state.params, state.opt_state, meta)

    def restore_state(self, mngr) -> tuple[int, train_state.TrainState, object, dict] | None:
        """(step, train state, data-loader state, meta) of the newest saved step that restores,
        straight into the trainer's shardings; None when ``mngr`` holds no steps. Set the loader
        state on the data iterator to resume its order.

        The one resume path: :func:`checkpoint.restore_latest`, so a newer step whose files are
        missing, truncated or corrupt is skipped with a warning naming the step and why, and
        :class:`checkpoint.CheckpointError` says so when no step reads.
        """
        abstract = self.abstract_state()

        def target(tree, shardings):
            return jax.tree.map(
                lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), tree, shardings
            )

        step, params, opt_state, meta = checkpoint.restore_latest(
            mngr,
            target(abstract.params, self.state_shardings.params),
            target(abstract.opt_state, self.state_shardings.opt_state),
        )
        if step is None:
            return None
        trainable, frozen = freeze.partition(params, self.config.frozen)
        state = train_state.TrainState(
            step=jax.numpy.asarray(meta["step"], jax.numpy.int32),
            trainable=trainable,
            frozen=frozen,
            opt_state=opt_state,
            rng=self.state_rng(),
        )
        return step, state, _loader_state_from_json(meta["loader_state"]), meta


def _loader_state_to_json(state) -> dict:
    """Loader states are bytes (grain) or JSON values (synthetic); the meta file is JSON."""
    if isinstance(state, bytes):
        return {"bytes": state.decode("utf-8")}
    return {"json": state}


def _loader_state_from_json(obj: dict):
    return obj["bytes"].encode("utf-8") if "bytes" in obj else obj["json"]


def _params_digest(flat_params: dict, prefixes: tuple[str, ...]) -> str:
    """sha256 over the leaves ('/'-joined path → array) under any of ``prefixes``, in path
    order: names, dtypes, shapes and bytes."""
    h = hashlib.sha256()
    for k in sorted(k for k in flat_params if k.startswith(prefixes)):
        a = np.ascontiguousarray(np.asarray(flat_params[k]))
        h.update(f"{k}|{a.dtype}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def build(config: TrainConfig, devices=None) -> Trainer:
    mesh = sharding.make_mesh(config.fsdp_devices, devices)
    sharding.check_batch_divisible(config.batch_size_per_device * mesh.devices.size, mesh)
    model = PanoVLAModel(config.model)
    optimizer = make_optimizer(config.optimizer)
    trainer = Trainer(config, mesh, model, optimizer, None, None)
    abstract = trainer.abstract_state()
    trainer.state_shardings = sharding.tree_shardings(mesh, abstract, config.fsdp_min_bytes)
    batch_sharding = sharding.batch_sharding(mesh)
    trainer.step_fn = jax.jit(
        lambda state, batch: train_step(model, optimizer, state, batch),
        in_shardings=(trainer.state_shardings, batch_sharding),
        out_shardings=(trainer.state_shardings, sharding.replicated(mesh)),
        donate_argnums=(0,),
    )
    return trainer


def fake_batch(cfg: TrainConfig, batch: int) -> dict:
    """A training batch of `batch` fake examples of cfg.model, as numpy (what the data loader
    yields): {"observation": Observation fields, "actions" [b, H, A], "action_mask" [b, H]}."""
    m = cfg.model
    obs = m.fake_observation(batch)
    return {
        "observation": jax.tree.map(np.asarray, dataclasses.asdict(obs)),
        "actions": np.asarray(m.fake_actions(batch)),
        "action_mask": np.ones((batch, m.action_horizon), bool),
    }


def parameter_overview(state: train_state.TrainState) -> str:
    """A few lines on what trains and what is frozen (printed at start)."""

    def count(tree):
        return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))

    groups: dict[str, list[int]] = {}
    for trainable, tree in ((True, state.trainable), (False, state.frozen)):
        flat = flax.traverse_util.flatten_dict(tree, sep="/")
        for path, leaf in flat.items():
            top = path.split("/")[0]
            if top == "PaliGemma":
                part = path.split("/")[1]
                if part == "llm":
                    part = f"llm expert {freeze.expert_index(path)}"
                top = f"PaliGemma/{part}"
            entry = groups.setdefault(top, [0, 0])
            entry[0 if trainable else 1] += int(np.prod(leaf.shape))
    lines = [f"{'module':<28}{'trainable':>16}{'frozen':>16}"]
    for name in sorted(groups):
        t, f = groups[name]
        lines.append(f"{name:<28}{t:>16,}{f:>16,}")
    lines.append(f"{'total':<28}{count(state.trainable):>16,}{count(state.frozen):>16,}")
    return "\n".join(lines)
