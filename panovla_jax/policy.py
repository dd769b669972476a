"""A policy: raw robot observations in, absolute 17-D action chunks out.

The raw observation is one robot frame, in the schema the policy server speaks (see
``panovla_jax.serving``):

  "images"  {camera: uint8 [h, w, 3]}, one image for each of ``embodiment.LOCAL_CAMERAS``, any size
  "pano"    uint8 [P, 2P, 3], the equirectangular panorama, any P; or the top camera's raw
            dual-fisheye pair uint8 [2, S, S, 3] (``panovla_jax.spherical``: equidistant lenses,
            lens 0 forward, lens 1 backward, FOV ``fisheye_fov``), reprojected by
            ``spherical.dual_fisheye_to_erp`` to the model's panorama size before the transform
  "state"   float [17], the raw proprioceptive state (``embodiment.STATE``), not normalised
  "prompt"  str, the task instruction

:meth:`Policy.infer` checks it (errors name the key, shape, dtype or NaN at fault, before
anything runs), applies the injected input transform, samples an action chunk with the KV-cached
flow sampler (one jitted function, compiled once per batch size), applies the injected output
transform, clamps the chunk into the robot's limits with the embodiment's one clip
(``embodiment.clip_action``: joint targets inside the joint ranges, grippers rounded to {0, 1},
base velocity inside the base's limits; the limits are in the metadata) and returns
``{"actions": float32 [H, 17] absolute (embodiment.ACTION), "policy_timing": {stage:
milliseconds}, "clamped_values": int}`` (how many action values the clamp changed).

The transforms are injected because ``panovla_jax`` never imports ``data_pipeline``
(``experiments/serve.py`` wires in ``data_pipeline.transforms``):

  input_transform(raw) -> one model sample without batch axis, the :class:`Observation` fields:
      images {cam: f32 [v, w, 3]}, image_masks {cam: bool []}, pano f32 [P', 2P', 3],
      pano_mask bool [], state f32 [A], tokenized_prompt int32 [L], tokenized_prompt_mask bool [L]
      (images and pano may be uint8 [0, 255] instead of f32 [-1, 1]: the sampler maps them on
      the device, which spares the host the float work and three quarters of the copy)
  output_transform(actions f32 [b, H, A], state f32 [b, 17] raw) -> f32 [b, H, 17] absolute

Sampling noise comes from one fixed key (``seed``), so a request's chunk is a function of its
observation alone: the same observation gives the same chunk in-process and over a socket, in
any order and under any concurrency. In :meth:`Policy.infer_batch` the noise of element i is
row i of one [b, H, A] draw from that key (row 0 is what :meth:`Policy.infer` uses).

Shapes: b batch, H action horizon, A padded model action dim (32), L prompt tokens.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import jax
import numpy as np
from flax import traverse_util

from panovla_jax import embodiment, spherical
from panovla_jax.models.observation import Observation
from panovla_jax.models.panovla import ModelConfig, PanoVLAModel
from panovla_jax.models.tokenizer import PromptTooLong

# raw observation -> one model sample (the Observation fields, no batch axis)
InputTransform = Callable[[dict], Mapping]
# (actions [b, H, A], raw state [b, 17]) -> absolute actions [b, H, 17]
OutputTransform = Callable[[np.ndarray, np.ndarray], np.ndarray]

OBSERVATION_KEYS = ("images", "pano", "state", "prompt")
# Optional keys: "privileged", the simulator's object positions [p] for a policy trained with
# data.privileged_state (a diagnostic; no robot sends it).
OPTIONAL_OBSERVATION_KEYS = ("privileged",)
# Larger images are refused: nothing a robot camera sends, and a guard against memory blow-ups.
MAX_IMAGE_SIDE = 8192
# Longer prompts are refused before tokenising (SentencePiece time grows with the text); an
# instruction is a sentence. The token cap is the tokenizer's max_len (strict when serving).
MAX_PROMPT_BYTES = 2048


class ObservationError(ValueError):
    """A raw observation the policy cannot use; the message names the key and the problem."""


class PolicyError(RuntimeError):
    """The policy itself failed (a transform that does not fit the model, non-finite actions)."""


# ---------------------------------------------------------------------------- validation


def _describe(x) -> str:
    if isinstance(x, np.ndarray):
        return f"{x.dtype} array of shape {x.shape}"
    return type(x).__name__


def _check_image(name: str, img, *, erp: bool) -> np.ndarray:
    want = "[P, 2P, 3]" if erp else "[h, w, 3]"
    if not isinstance(img, np.ndarray):
        raise ObservationError(f"{name} must be a uint8 array {want}, got {_describe(img)}")
    if img.dtype != np.uint8:
        raise ObservationError(f"{name} must have dtype uint8, got {img.dtype} (shape {img.shape})")
    if img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 1:
        raise ObservationError(f"{name} must have shape {want}, got {img.shape}")
    if max(img.shape[:2]) > MAX_IMAGE_SIDE:
        raise ObservationError(
            f"{name} is {img.shape[0]} x {img.shape[1]} px, larger than {MAX_IMAGE_SIDE} px"
        )
    if erp and img.shape[1] != 2 * img.shape[0]:
        raise ObservationError(
            f"{name} must be an equirectangular image {want} (width = 2 x height), got "
            f"shape {img.shape}"
        )
    return img


def _check_fisheye_pair(pano: np.ndarray) -> np.ndarray:
    if pano.dtype != np.uint8:
        raise ObservationError(
            f"'pano' must have dtype uint8, got {pano.dtype} (shape {pano.shape})"
        )
    if (
        pano.shape[0] != 2
        or pano.shape[1] != pano.shape[2]
        or pano.shape[3] != 3
        or not pano.shape[1]
    ):
        raise ObservationError(
            f"'pano' as a dual fisheye must have shape [2, S, S, 3] (two square lens images), "
            f"got {pano.shape}"
        )
    if pano.shape[1] > MAX_IMAGE_SIDE:
        raise ObservationError(
            f"'pano' lenses are {pano.shape[1]} px, larger than {MAX_IMAGE_SIDE} px"
        )
    return pano


def is_fisheye_pair(pano: np.ndarray) -> bool:
    """Whether a checked ``pano`` is a dual-fisheye pair [2, S, S, 3] (else an ERP)."""
    return pano.ndim == 4


def validate_observation(obs, cameras: Sequence[str] = embodiment.LOCAL_CAMERAS) -> dict:
    """Check a raw observation; returns a normalised copy (state as float32 [17]).

    Raises :class:`ObservationError` naming the first problem: a missing or unknown key or
    camera, a non-array, a wrong dtype or shape, a non-finite state value, a non-str prompt.
    """
    if not isinstance(obs, Mapping):
        raise ObservationError(
            f"observation must be a map of {', '.join(OBSERVATION_KEYS)}, got {_describe(obs)}"
        )
    missing = [k for k in OBSERVATION_KEYS if k not in obs]
    if missing:
        raise ObservationError(
            f"observation is missing {', '.join(repr(k) for k in missing)} "
            f"(needs {', '.join(OBSERVATION_KEYS)})"
        )
    unknown = [k for k in obs if k not in OBSERVATION_KEYS + OPTIONAL_OBSERVATION_KEYS]
    if unknown:
        raise ObservationError(
            f"observation has unknown key(s) {', '.join(repr(k) for k in unknown)} "
            f"(expected {', '.join(OBSERVATION_KEYS)})"
        )

    images = obs["images"]
    if not isinstance(images, Mapping):
        raise ObservationError(
            f"'images' must be a map camera -> uint8 [h, w, 3], got {_describe(images)}"
        )
    absent = [c for c in cameras if c not in images]
    if absent:
        raise ObservationError(
            f"'images' is missing camera(s) {', '.join(repr(c) for c in absent)} "
            f"(needs {', '.join(cameras)})"
        )
    extra = [c for c in images if c not in cameras]
    if extra:
        raise ObservationError(
            f"'images' has unknown camera(s) {', '.join(repr(c) for c in extra)} "
            f"(cameras: {', '.join(cameras)})"
        )
    checked_images = {c: _check_image(f"images[{c!r}]", images[c], erp=False) for c in cameras}
    pano = obs["pano"]
    if isinstance(pano, np.ndarray) and pano.ndim == 4:
        pano = _check_fisheye_pair(pano)
    else:
        pano = _check_image("'pano'", pano, erp=True)

    state = obs["state"]
    if isinstance(state, list | tuple):
        try:
            state = np.asarray(state, dtype=np.float64)
        except (TypeError, ValueError):
            raise ObservationError("'state' must be a list of numbers") from None
    if not isinstance(state, np.ndarray) or state.dtype.kind != "f":
        detail = f"dtype {state.dtype}" if isinstance(state, np.ndarray) else _describe(state)
        raise ObservationError(
            f"'state' must be a float array of {embodiment.STATE_DIM} values "
            f"(embodiment.STATE), got {detail}"
        )
    if state.shape != (embodiment.STATE_DIM,):
        raise ObservationError(
            f"'state' must have shape ({embodiment.STATE_DIM},), got {state.shape}"
        )
    # Checked after the cast to the model's float32: a finite float64 such as 1e300 overflows.
    with np.errstate(over="ignore", invalid="ignore"):
        state32 = state.astype(np.float32)
    bad = np.flatnonzero(~np.isfinite(state32))
    if bad.size:
        where = ", ".join(f"{embodiment.STATE.names[i]} ({state[i]})" for i in bad)
        kind = "non-finite" if not np.all(np.isfinite(state[bad])) else "out-of-float32-range"
        raise ObservationError(f"'state' has {kind} values at {where}")

    prompt = obs["prompt"]
    if not isinstance(prompt, str) or not prompt.strip():
        raise ObservationError(f"'prompt' must be a non-empty str, got {_describe(prompt)}")
    # A character is at least one byte: a long prompt is refused without encoding it.
    size = len(prompt) if len(prompt) > MAX_PROMPT_BYTES else len(prompt.encode("utf-8", "replace"))
    if size > MAX_PROMPT_BYTES:
        raise ObservationError(f"'prompt' is {size} bytes, more than {MAX_PROMPT_BYTES}")
    out = {
        "images": checked_images,
        "pano": pano,
        "state": state32,
        "prompt": prompt,
    }
    if obs.get("privileged") is not None:
        privileged = np.asarray(obs["privileged"])
        if privileged.dtype.kind != "f" or privileged.ndim != 1:
            raise ObservationError(
                f"'privileged' must be a float vector, got {_describe(obs['privileged'])}"
            )
        if not np.isfinite(privileged).all():
            raise ObservationError("'privileged' has non-finite values")
        out["privileged"] = privileged.astype(np.float32)
    return out


def action_limits() -> dict:
    """The limits every served action is clamped into, for the metadata (JSON-ready)."""
    return {
        "lower": [float(v) for v in embodiment.ACTION_LOWER],
        "upper": [float(v) for v in embodiment.ACTION_UPPER],
        "clamp": "embodiment.clip_action: each value clipped into [lower, upper]; grippers "
        "rounded to {0, 1} at 0.5",
    }


# ------------------------------------------------------------------------------ sampler


@functools.cache
def _sampler(model: PanoVLAModel, num_steps: int, noise_scale: float):
    """The jitted sampler of a model; shared by every policy of an equal model (one compile)."""
    return jax.jit(
        lambda params, rng, obs: model.sample_actions(
            params, rng, obs.in_model_range(), num_steps=num_steps, noise_scale=noise_scale
        )
    )


def _expected_sample(config: ModelConfig) -> dict:
    """Shapes and dtypes of one model sample (no batch axis), from the model's own fake input."""
    fake = jax.eval_shape(lambda: config.fake_observation(1))
    # The feature-cache fields stay None: a policy reads pixels and encodes them itself.
    fields = {
        f.name: getattr(fake, f.name)
        for f in dataclasses.fields(Observation)
        if getattr(fake, f.name) is not None
    }
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape[1:], s.dtype), fields)


def _is_pixels(key: str) -> bool:
    """Whether a flattened sample key holds pixels: a local view or the panorama."""
    return key.startswith("images/") or key == "pano"


def _check_sample(sample, expected: dict) -> dict:
    """The input transform's output as numpy, checked against what the model takes."""
    if not isinstance(sample, Mapping):
        raise PolicyError(f"input_transform must return a map, returned {_describe(sample)}")
    flat_expected = traverse_util.flatten_dict(expected, sep="/")
    try:
        flat = traverse_util.flatten_dict(dict(sample), sep="/")
    except (TypeError, AttributeError):
        raise PolicyError("input_transform returned an unexpected structure") from None
    missing = sorted(set(flat_expected) - set(flat))
    if missing:
        raise PolicyError(f"input_transform output lacks {', '.join(missing)}")
    out = {}
    for key, spec in flat_expected.items():
        x = np.asarray(flat[key])
        # Pixels as stored [0, 255] stay so: the sampler maps them on the device
        # (Observation.in_model_range), so they travel as a quarter of the bytes.
        stored = x.dtype == np.uint8 and _is_pixels(key)
        if x.shape != spec.shape or not (stored or np.can_cast(x.dtype, spec.dtype, "same_kind")):
            raise PolicyError(
                f"input_transform produced {key} as {x.dtype} {x.shape}; the model takes "
                f"{spec.dtype} {spec.shape} (do the transforms match the checkpoint's config?)"
            )
        out[key] = x if stored else x.astype(spec.dtype, copy=False)
    return traverse_util.unflatten_dict(out, sep="/")


def _ms(seconds: float) -> float:
    return seconds * 1000.0


# ------------------------------------------------------------------------------- policy


class Policy:
    """Raw observations → absolute action chunks with one model and its transforms.

    Thread-safe: a call keeps no state between requests (the server runs calls on worker
    threads). Params are placed on the default device once.
    """

    def __init__(
        self,
        model: PanoVLAModel,
        params: dict,
        *,
        input_transform: InputTransform,
        output_transform: OutputTransform,
        num_steps: int = 10,
        noise_scale: float = 1.0,
        seed: int = 0,
        metadata: Mapping | None = None,
        fisheye_fov: float = spherical.DEFAULT_FISHEYE_FOV,
    ):
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        if not (math.isfinite(noise_scale) and noise_scale >= 0):
            raise ValueError(f"noise_scale must be finite and >= 0, got {noise_scale}")
        self.model = model
        self.config = model.config
        self.num_steps = int(num_steps)
        self.noise_scale = float(noise_scale)  # the flow's starting-noise temperature
        self.seed = int(seed)
        self.fisheye_fov = float(fisheye_fov)  # radians, of each lens of a dual-fisheye 'pano'
        if not math.pi + spherical.DEFAULT_BLEND_WIDTH <= self.fisheye_fov < 2 * math.pi:
            # The lenses must overlap by the reprojection's seam band (spherical.py).
            raise ValueError(
                f"fisheye_fov must be in [{math.degrees(math.pi + spherical.DEFAULT_BLEND_WIDTH)}"
                f", 360) degrees, got {math.degrees(self.fisheye_fov)}"
            )
        self._params = jax.device_put(params)
        self._input_transform = input_transform
        self._output_transform = output_transform
        self._rng = jax.random.key(self.seed)
        self._sample = _sampler(model, self.num_steps, self.noise_scale)
        self._aux = None  # auxiliary_positions' compiled head, on first use
        self._expected = _expected_sample(model.config)
        cfg = model.config
        self.metadata = {
            "method": cfg.method,
            "action_horizon": cfg.action_horizon,
            "action_dim": embodiment.ACTION_DIM,
            "action_names": list(embodiment.ACTION.names),
            "state_dim": embodiment.STATE_DIM,
            "state_names": list(embodiment.STATE.names),
            "cameras": list(embodiment.LOCAL_CAMERAS),
            "image_size": list(cfg.image_size),
            "pano_size": list(cfg.pano_size),
            "control_hz": embodiment.CONTROL_HZ,
            "num_steps": self.num_steps,
            "noise_scale": self.noise_scale,
            "seed": self.seed,
            "observation_keys": list(OBSERVATION_KEYS),
            "action_limits": action_limits(),
            "max_prompt_bytes": MAX_PROMPT_BYTES,
            # 'pano' may be an ERP [P, 2P, 3] or a dual-fisheye pair [2, S, S, 3]
            "pano_inputs": ["erp", "dual_fisheye"],
            "fisheye_fov_deg": math.degrees(self.fisheye_fov),
            "max_prompt_tokens": cfg.max_token_len,  # with the state; the strict tokenizer's
        }
        if metadata:
            self.metadata.update(metadata)

    # -- checks -------------------------------------------------------------------------
    def validate(self, obs) -> dict:
        """The normalised observation, or :class:`ObservationError` naming the problem."""
        return validate_observation(obs)

    def example_observation(self) -> dict:
        """A valid raw observation at the model's own image sizes (warm-up, smoke tests)."""
        v, w = self.config.image_size
        p, q = self.config.pano_size
        return {
            "images": {c: np.zeros((v, w, 3), np.uint8) for c in embodiment.LOCAL_CAMERAS},
            "pano": np.zeros((p, q, 3), np.uint8),
            "state": np.zeros(embodiment.STATE_DIM, np.float32),
            "prompt": "warm up",
        }

    # -- inference ----------------------------------------------------------------------
    def infer(self, obs) -> dict:
        """One raw observation → {"actions": f32 [H, 17] absolute, "policy_timing": {...}}."""
        out = self.infer_batch([obs])
        return {
            "actions": out["actions"][0],
            "policy_timing": out["policy_timing"],
            "clamped_values": out["clamped_values"],
        }

    def infer_batch(self, observations: Sequence) -> dict:
        """b raw observations → {"actions": f32 [b, H, 17] absolute, "policy_timing": {...}}.

        Every observation is checked before anything runs; an error names its index (for
        b > 1). One compile per distinct b (see :meth:`warmup`).
        """
        t0 = time.perf_counter()
        batch, states = self.prepare_batch(observations)
        t1 = time.perf_counter()
        actions = np.asarray(jax.device_get(self.sample(batch)), np.float32)  # [b, H, A]
        t2 = time.perf_counter()
        absolute, clamped = self.finish_clamped(actions, states)
        t3 = time.perf_counter()
        timing = {
            "infer_ms": _ms(t3 - t0),
            "input_ms": _ms(t1 - t0),
            "sample_ms": _ms(t2 - t1),
            "output_ms": _ms(t3 - t2),
        }
        return {"actions": absolute, "policy_timing": timing, "clamped_values": clamped}

    def auxiliary_positions(self, observations: Sequence) -> np.ndarray:
        """b raw observations → the model's auxiliary position head's reading [b,
        pano_aux_dim] (metres, as its training target: the sim's tracked bodies in the base
        frame). A diagnostic of what the model knows of the targets; ValueError for a model
        without the head."""
        if not self.config.pano_aux_dim:
            raise ValueError("this policy's model has no auxiliary head (pano_aux_dim is 0)")
        if self._aux is None:
            self._aux = jax.jit(
                lambda params, rng, obs: self.model.auxiliary_prediction(
                    params, rng, obs.in_model_range()
                )
            )
        batch, _ = self.prepare_batch(observations)
        # Its own key, derived: the sampler's noise stays what it would have been.
        rng = jax.random.fold_in(self._rng, 1)
        return np.asarray(jax.device_get(self._aux(self._params, rng, batch)), np.float32)

    def prepare_batch(self, observations: Sequence) -> tuple[Observation, np.ndarray]:
        """Check and transform b raw observations: (model Observation [b, ...], raw states
        [b, 17]). Raises ObservationError before any transform runs."""
        if isinstance(observations, Mapping) or not isinstance(observations, Sequence):
            raise ObservationError("infer_batch takes a list of observations")
        if not observations:
            raise ObservationError("infer_batch got no observations")
        checked = []
        for i, obs in enumerate(observations):
            try:
                checked.append(self.validate(obs))
            except ObservationError as e:
                if len(observations) == 1:
                    raise
                raise ObservationError(f"observation {i}: {e}") from None
        checked = [self._as_erp(obs) for obs in checked]
        samples = []
        for i, obs in enumerate(checked):
            try:
                sample = self._input_transform(obs)
            except PromptTooLong as e:
                where = "" if len(checked) == 1 else f"observation {i}: "
                raise ObservationError(f"{where}'prompt': {e}") from None
            samples.append(_check_sample(sample, self._expected))
        if len(samples) == 1:  # a served request: views with a batch axis, no copies
            batch = jax.tree.map(lambda x: x[None], samples[0])
        else:
            batch = jax.tree.map(lambda *xs: np.stack(xs), *samples)
        states = np.stack([obs["state"] for obs in checked])  # [b, 17]
        return Observation.from_dict(batch), states

    def _as_erp(self, obs: dict) -> dict:
        """A checked observation with a dual-fisheye 'pano' reprojected to an ERP at the model's
        panorama size (the transform's resize is then the identity)."""
        if not is_fisheye_pair(obs["pano"]):
            return obs
        h, w = self.config.pano_size
        erp = spherical.dual_fisheye_to_erp(obs["pano"], h, w, fov=self.fisheye_fov)
        return {**obs, "pano": np.clip(np.rint(erp), 0, 255).astype(np.uint8)}

    def sample(self, observation: Observation) -> jax.Array:
        """The model's chunk [b, H, A] (normalised, padded) from the KV-cached sampler.

        Asynchronous like any JAX call: block on the result to time it.
        """
        return self._sample(self._params, self._rng, observation)

    def finish(self, actions: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Model chunks [b, H, A] → absolute actions f32 [b, H, 17], checked finite and clamped
        into the robot's limits (``embodiment.clip_action``)."""
        return self.finish_clamped(actions, states)[0]

    def finish_clamped(self, actions: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, int]:
        """:meth:`finish` and the number of action values the clamp changed."""
        absolute = np.asarray(self._output_transform(actions, states), np.float32)
        expected = (states.shape[0], self.config.action_horizon, embodiment.ACTION_DIM)
        if absolute.shape != expected:
            raise PolicyError(f"output_transform returned shape {absolute.shape}, not {expected}")
        if not np.all(np.isfinite(absolute)):
            raise PolicyError("the model produced non-finite actions; nothing is sent to the robot")
        clamped = embodiment.clip_action(absolute)
        return clamped, int(np.count_nonzero(clamped != absolute))

    def warmup(self, batch_sizes: Sequence[int] = (1,)) -> dict[int, float]:
        """Compile the sampler for each batch size by running the whole path once.

        Returns {batch size: seconds}. Later calls with these sizes do not compile again.
        """
        took = {}
        for b in batch_sizes:
            t0 = time.perf_counter()
            self.infer_batch([self.example_observation()] * int(b))
            took[int(b)] = time.perf_counter() - t0
        return took

    @property
    def num_compilations(self) -> int:
        """Distinct input signatures the shared sampler has been compiled for."""
        return self._sample._cache_size()


# ------------------------------------------------------------------------- checkpoints


def checkpoint_steps_dir(directory: str | os.PathLike) -> Path:
    """A run directory's ``checkpoints`` folder, or ``directory`` itself when it holds steps."""
    directory = Path(directory)
    if not directory.exists():
        raise FileNotFoundError(f"checkpoint directory {directory} does not exist")
    return directory / "checkpoints" if (directory / "checkpoints").is_dir() else directory


def _run_name(steps_dir: Path) -> str:
    """``runs/<name>/checkpoints`` → ``<name>``; a bare steps folder → its own name."""
    steps_dir = Path(steps_dir).resolve()
    return steps_dir.parent.name if steps_dir.name == "checkpoints" else steps_dir.name


def model_config_from_meta(meta: Mapping, *, where: str = "checkpoint") -> ModelConfig:
    """The ModelConfig of a checkpoint's meta ("config" holds the TrainConfig as a dict)."""
    try:
        raw = dict(meta["config"]["model"])
    except (KeyError, TypeError):
        raise ValueError(f"{where}: meta has no config.model") from None
    from panovla_jax.training.config import ConfigError, from_dict

    # Checkpoints from before the field existed were trained without direction channels.
    raw.setdefault("pano_token_directions", False)
    try:
        return from_dict(ModelConfig, raw)
    except ConfigError as e:
        raise ValueError(f"{where}: {e}") from None
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: bad model config: {e}") from None


def check_params(params: dict, model: PanoVLAModel, *, where: str = "checkpoint") -> None:
    """ValueError naming the first path where ``params`` does not fit the model's tree."""
    want = traverse_util.flatten_dict(model.param_shapes(), sep="/")
    have = traverse_util.flatten_dict(params, sep="/")
    missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (first {missing[0]})")
        if extra:
            parts.append(f"{len(extra)} unexpected (first {extra[0]})")
        raise ValueError(f"{where}: params do not fit the model: {'; '.join(parts)}")
    for key in sorted(want):
        if tuple(have[key].shape) != tuple(want[key].shape):
            raise ValueError(
                f"{where}: {key} has shape {tuple(have[key].shape)}, the model needs "
                f"{tuple(want[key].shape)}"
            )


# (meta, model config) -> (input_transform, output_transform)
MakeTransforms = Callable[[dict, ModelConfig], tuple[InputTransform, OutputTransform]]


def load_policy(
    checkpoint_dir: str | os.PathLike,
    make_transforms: MakeTransforms,
    *,
    step: int | None = None,
    num_steps: int = 10,
    noise_scale: float = 1.0,
    seed: int = 0,
) -> Policy:
    """A policy from a training (or imported) checkpoint.

    checkpoint_dir: a run directory (holding ``checkpoints/<step>``) or its ``checkpoints``
    folder; step None takes the newest. ``make_transforms(meta, model_config)`` builds the
    transforms from the checkpoint's meta (its "config", "norm_stats", "step").
    """
    from panovla_jax.training import checkpoint

    directory = checkpoint_steps_dir(checkpoint_dir)
    if step is not None and not (directory / str(step) / "meta").exists():
        steps = sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit())
        raise FileNotFoundError(
            f"no step {step} under {directory} (steps: {', '.join(map(str, steps)) or 'none'})"
        )
    params, meta = checkpoint.load_for_inference(directory, step)
    where = f"{directory} step {meta.get('step')}"
    config = model_config_from_meta(meta, where=where)
    model = PanoVLAModel(config)
    check_params(params, model, where=where)
    input_transform, output_transform = make_transforms(meta, config)
    return Policy(
        model,
        params,
        input_transform=input_transform,
        output_transform=output_transform,
        num_steps=num_steps,
        noise_scale=noise_scale,
        seed=seed,
        # The run's name, not its path: metadata goes to every client.
        metadata={"checkpoint": _run_name(directory), "step": int(meta.get("step", -1))},
    )
