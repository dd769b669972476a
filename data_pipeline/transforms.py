"""Numpy transforms between dataset frames and model inputs, shared by training and serving.

Shapes: h = action horizon, d = 17 (embodiment layout), D = model action dim (32),
L = prompt length. Images are [height, width, 3].

Training (per sample): :func:`chunk_actions` → :class:`InputTransform` (relative actions,
quantile normalisation, zero padding to D, image resize, augmentations, prompt tokenisation).
Serving: the same :class:`InputTransform` on an observation without actions, and
:class:`OutputTransform` to turn model actions [h, D] back into absolute robot actions [h, d].
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from panovla_jax import embodiment

# (instruction, normalised state [d]) -> (token ids int32 [L], mask bool [L])
Tokenizer = Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]]

QUANTILE_EPS = 1e-6  # the π0.5 denominator guard in (x - q01) / (q99 - q01 + eps)


# Per-frame extra of simulated episodes: the tracked bodies' positions in the robot frame
# (sim.env.TaskSim.privileged_state), the privileged input of the learning diagnostic.
PRIVILEGED_EXTRA = "privileged_state"


def tracked_positions(frame: dict) -> np.ndarray:
    """A recorded frame's tracked bodies (PRIVILEGED_EXTRA) → [k, 3] float32: x forward, y left,
    z up, metres, in the robot's current base frame, in the task's order of bodies."""
    return np.asarray(frame["extras"][PRIVILEGED_EXTRA], np.float32).reshape(-1, 3)


def frames_before_stage(episode: dict, stage: int) -> int:
    """How many leading frames of an episode (a Dataset.episodes entry) come before its stage
    number ``stage`` (0-based) was complete: the whole episode if that stage never was."""
    done = (episode.get("stage_frames") or [])[stage : stage + 1]
    return done[0] if done and done[0] > 0 else episode["length"]


# -- normalisation statistics ----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Per-dim statistics of one 17-D quantity (the openpi NormStats fields)."""

    mean: np.ndarray  # [d]
    std: np.ndarray  # [d]
    q01: np.ndarray  # [d] 1st percentile
    q99: np.ndarray  # [d] 99th percentile

    def to_json(self) -> dict:
        return {
            k: np.asarray(getattr(self, k), np.float64).tolist()
            for k in ("mean", "std", "q01", "q99")
        }

    @classmethod
    def from_json(cls, obj: dict, *, where: str = "norm stats") -> NormStats:
        try:
            arrays = {
                k: np.asarray(obj[k], dtype=np.float32) for k in ("mean", "std", "q01", "q99")
            }
        except KeyError as e:
            raise ValueError(f"{where}: missing field {e.args[0]!r}") from None
        shapes = {k: v.shape for k, v in arrays.items()}
        if len(set(shapes.values())) != 1 or arrays["mean"].ndim != 1:
            raise ValueError(f"{where}: fields must be equal-length vectors, got shapes {shapes}")
        if not all(np.isfinite(v).all() for v in arrays.values()):
            raise ValueError(f"{where}: non-finite statistics")
        return cls(**arrays)


def save_norm_stats(path: str | os.PathLike, stats: dict[str, NormStats]) -> None:
    """Write {"norm_stats": {key: {mean, std, q01, q99}}} (the openpi layout)."""
    from data_pipeline.manifest import write_json_atomic

    write_json_atomic(Path(path), {"norm_stats": {k: v.to_json() for k, v in stats.items()}})


def load_norm_stats(path: str | os.PathLike) -> dict[str, NormStats]:
    """Read a norm_stats.json; needs the "state" and "actions" entries, 17-D each."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())["norm_stats"]
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path}: no norm stats; run `python -m data_pipeline.stats DATASET` first"
        ) from None
    except (KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not an openpi-style norm_stats.json ({e!r})") from None
    return norm_stats_from_json(obj, where=str(path))


def norm_stats_from_json(obj, *, where: str) -> dict[str, NormStats]:
    """{"state": {...}, "actions": {...}} (optionally under "norm_stats"), 17-D each: the one
    validator of norm stats, for files and checkpoint metas alike. ValueError names `where`."""
    if isinstance(obj, dict) and "norm_stats" in obj:
        obj = obj["norm_stats"]
    if not isinstance(obj, dict):
        raise ValueError(f"{where}: norm stats must be a map, got {type(obj).__name__}")
    out = {}
    for key, dim in (("state", embodiment.STATE_DIM), ("actions", embodiment.ACTION_DIM)):
        if key not in obj:
            raise ValueError(f"{where}: no {key!r} entry")
        out[key] = NormStats.from_json(obj[key], where=f"{where} [{key}]")
        if out[key].mean.shape != (dim,):
            raise ValueError(
                f"{where} [{key}]: stats are {out[key].mean.shape[0]}-D, expected {dim}"
            )
    return out


def quantile_normalize(x: np.ndarray, stats: NormStats) -> np.ndarray:
    """[..., d] → [-1, 1] over [q01, q99] (values outside the quantiles go past ±1)."""
    return ((x - stats.q01) / (stats.q99 - stats.q01 + QUANTILE_EPS) * 2.0 - 1.0).astype(np.float32)


def quantile_unnormalize(x: np.ndarray, stats: NormStats) -> np.ndarray:
    """Inverse of :func:`quantile_normalize`; [..., d] → [..., d]."""
    return ((x + 1.0) / 2.0 * (stats.q99 - stats.q01 + QUANTILE_EPS) + stats.q01).astype(np.float32)


# -- actions ---------------------------------------------------------------------------------


def chunk_actions(actions: np.ndarray, start: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``horizon`` actions from frame ``start`` of one episode's actions [t, d].

    Past the episode end the last action is repeated. Returns (chunk [h, d], valid [h] bool),
    valid False on the repeated padding.
    """
    t = actions.shape[0]
    if not 0 <= start < t:
        raise IndexError(f"chunk start {start} outside an episode of {t} frames")
    idx = np.arange(start, start + horizon)
    valid = idx < t
    return actions[np.minimum(idx, t - 1)], valid


def pad_last(x: np.ndarray, dim: int) -> np.ndarray:
    """Zero-pad the last axis of [..., d] to [..., dim]."""
    d = x.shape[-1]
    if d > dim:
        raise ValueError(f"cannot pad a {d}-D vector to {dim} dims")
    out = np.zeros(x.shape[:-1] + (dim,), dtype=x.dtype)
    out[..., :d] = x
    return out


# -- images ----------------------------------------------------------------------------------


def resize(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Plain resize of [h, w, 3] uint8 (area filter when shrinking)."""
    if img.shape[:2] == (height, width):
        return img
    shrink = img.shape[0] > height or img.shape[1] > width
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


def resize_with_pad(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize [h, w, 3] uint8 keeping its aspect ratio, centred on black to [height, width, 3]."""
    h, w = img.shape[:2]
    scale = min(height / h, width / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    scaled = resize(img, nh, nw)
    out = np.zeros((height, width, 3), dtype=np.uint8)
    top, left = (height - nh) // 2, (width - nw) // 2
    out[top : top + nh, left : left + nw] = scaled
    return out


def decode_reduction(stored: tuple[int, int], target: tuple[int, int], keep_aspect: bool) -> int:
    """Largest JPEG decode reduction (1, 2, 4, 8) that still leaves at least the pixels the
    resize to ``target`` (height, width) uses, from a ``stored`` (height, width) image."""
    sh, sw = stored
    th, tw = target
    if keep_aspect:
        scale = min(th / sh, tw / sw)
        th, tw = sh * scale, sw * scale
    best = 1
    for r in (2, 4, 8):
        if sh / r >= th and sw / r >= tw:
            best = r
    return best


def to_model_range(img: np.ndarray) -> np.ndarray:
    """uint8 [..., 3] → float32 in [-1, 1]."""
    return img.astype(np.float32) / 127.5 - 1.0


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Training augmentations (the openpi recipe: crop/rotate on non-wrist views, colour jitter)."""

    crop_scale: float = 0.95  # side fraction kept by the random crop
    max_rotation_deg: float = 5.0  # rotation drawn from ±this
    brightness: float = 0.3  # pixel scale factor drawn from 1 ± this
    contrast: float = 0.4  # deviation-from-mean factor drawn from 1 ± this
    saturation: float = 0.5  # deviation-from-grey factor drawn from 1 ± this


def crop_rotate(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Random crop (resized back) and small rotation of [h, w, 3] uint8."""
    h, w = img.shape[:2]
    ch, cw = max(1, round(h * cfg.crop_scale)), max(1, round(w * cfg.crop_scale))
    top = int(rng.integers(0, h - ch + 1))
    left = int(rng.integers(0, w - cw + 1))
    out = resize(img[top : top + ch, left : left + cw], h, w)
    angle = float(rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg))
    m = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), angle, 1.0)
    return cv2.warpAffine(out, m, (w, h), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))


def color_jitter(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Random brightness, contrast and saturation of [h, w, 3] uint8, in random order."""
    x = img.astype(np.float32)
    factors = {
        "brightness": rng.uniform(1 - cfg.brightness, 1 + cfg.brightness),
        "contrast": rng.uniform(1 - cfg.contrast, 1 + cfg.contrast),
        "saturation": rng.uniform(1 - cfg.saturation, 1 + cfg.saturation),
    }
    for name in rng.permutation(list(factors)):
        f = np.float32(factors[name])
        if name == "brightness":
            x = x * f
        elif name == "contrast":
            x = (x - x.mean()) * f + x.mean()
        else:
            gray = x @ np.array([0.299, 0.587, 0.114], np.float32)
            x = (x - gray[..., None]) * f + gray[..., None]
        x = np.clip(x, 0, 255)
    return x.astype(np.uint8)


# -- prompt tokenisation ---------------------------------------------------------------------


class PromptTokenizerFn:
    """The model's ``PromptTokenizer`` as a :data:`Tokenizer` callable that pickles.

    grain worker processes receive it pickled: it carries only the model path and length and
    loads the SentencePiece model in each process on first use.
    """

    def __init__(
        self,
        model_path: str | os.PathLike,
        max_len: int,
        strict: bool = False,
        with_state: bool = True,
    ):
        self.model_path, self.max_len, self.strict = Path(model_path), int(max_len), strict
        self.with_state = with_state
        self._tok = self._load()  # fails early on a bad path

    def _load(self):
        from panovla_jax.models.tokenizer import PromptTokenizer

        return PromptTokenizer(
            self.model_path, self.max_len, strict=self.strict, with_state=self.with_state
        )

    def __call__(self, instruction: str, state_norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._tok is None:
            self._tok = self._load()
        return self._tok.tokenize(instruction, state_norm)

    def __getstate__(self):
        return {
            "model_path": self.model_path,
            "max_len": self.max_len,
            "strict": self.strict,
            "with_state": self.with_state,
            "_tok": None,
        }


def load_prompt_tokenizer(
    model_path: str | os.PathLike, max_len: int, *, strict: bool = False, with_state: bool = True
) -> Tokenizer:
    """The model's tokenizer (``panovla_jax.models.tokenizer.PromptTokenizer``) as a callable;
    ``strict`` (serving) refuses prompts over ``max_len`` tokens instead of truncating;
    ``with_state``: the model's ``prompt_state`` (the state's bins in the prompt)."""
    return PromptTokenizerFn(model_path, max_len, strict, with_state)


# -- the model-facing transforms -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class InputTransform:
    """Raw sample → the model's sample (one element of a batch).

    Raw sample keys: "images" {camera: [h, w, 3] uint8} (a subset of the local cameras),
    "pano" [H, W, 3] uint8 (with optional "pano_mask" bool, default True: False masks it out),
    "state" [d] float32, "instruction" str, and for training
    "actions" [h, d] absolute float32 with "action_mask" [h] bool. An optional "privileged"
    [p] float32 (metres, sim only) fills the state's padding dims d .. d+p-1, divided by
    ``privileged_scale``: only a model with ``state_token`` reads them (the prompt carries the
    d real dims). An optional
    "pano_target" [p] float32 passes through as the sample's "pano_target". A feature cache's
    "view_detections" [n_cam, K, 3] (with "view_masks" {camera: bool}) and "pano_cells"
    [gh, gw, c] (data_pipeline.feature_cache) leave in the observation in place of "images"
    and "pano".
    """

    norm_stats: dict[str, NormStats]  # "state" and "actions" (actions: of the relative form)
    image_size: tuple[int, int] = (224, 224)  # local views (height, width), resize-with-pad
    pano_size: tuple[int, int] = (224, 448)  # ERP (H, 2H), plain resize
    model_action_dim: int = 32  # D: state and actions are zero-padded to this
    tokenizer: Tokenizer | None = None  # None: no tokenized_prompt in the output
    augment: AugmentConfig | None = None  # None: no augmentation (evaluation, serving)
    # State dims (embodiment.STATE names) the model never sees: held at the normalised 0 in the
    # prompt and the continuous state alike. The relative actions still use the true state.
    hidden_state: tuple[str, ...] = ()
    privileged_scale: float = 1.0  # metres per input unit of "privileged" (DataConfig's)
    # Local cameras (embodiment.LOCAL_CAMERAS names) the model never sees: filled and masked
    # as a camera that was not recorded, whatever the frame holds.
    hidden_cameras: tuple[str, ...] = ()
    # True: images and pano leave as float32 in [-1, 1] (the model's range; the loader's
    # batches). False: as uint8 [0, 255], for a consumer that maps them on the device
    # (Observation.in_model_range: the policy), sparing the host the float work and the copy
    # three quarters of its bytes.
    model_range: bool = True

    def __post_init__(self):
        if not (np.isfinite(self.privileged_scale) and self.privileged_scale > 0):
            raise ValueError(f"privileged_scale must be > 0 metres, got {self.privileged_scale}")
        unknown = [n for n in self.hidden_state if n not in embodiment.STATE.names]
        if unknown:
            raise ValueError(
                f"hidden_state: {unknown} are not state dims; the names are "
                f"{list(embodiment.STATE.names)}"
            )
        unknown = [c for c in self.hidden_cameras if c not in embodiment.LOCAL_CAMERAS]
        if unknown:
            raise ValueError(
                f"hidden_cameras: {unknown} are not local cameras; the names are "
                f"{list(embodiment.LOCAL_CAMERAS)}"
            )
        h, w = self.pano_size
        if w != 2 * h:
            raise ValueError(f"pano_size must be (H, 2H) for an ERP image, got {self.pano_size}")
        if self.model_action_dim < embodiment.ACTION_DIM:
            raise ValueError(
                f"model_action_dim {self.model_action_dim} < the robot's {embodiment.ACTION_DIM}"
            )
        for key in ("state", "actions"):
            if key not in self.norm_stats:
                raise ValueError(f"norm_stats needs a {key!r} entry, has {sorted(self.norm_stats)}")

    def __call__(self, raw: dict, rng: np.random.Generator | None = None) -> dict:
        if self.augment is not None and rng is None:
            raise ValueError("augmentation needs an rng")
        state = np.asarray(raw["state"], np.float32)
        state_norm = quantile_normalize(state, self.norm_stats["state"])  # [d]
        if self.hidden_state:
            state_norm = state_norm.copy()
            state_norm[[embodiment.STATE.names.index(n) for n in self.hidden_state]] = 0.0

        images, masks = {}, {}
        detections = raw.get("view_detections")  # a feature cache's, in place of the views
        for cam in embodiment.LOCAL_CAMERAS:
            if detections is not None:
                masks[cam] = np.bool_(raw["view_masks"][cam])
                continue
            img = None if cam in self.hidden_cameras else raw["images"].get(cam)
            if img is None:
                images[cam] = self._blank(self.image_size)
                masks[cam] = np.bool_(False)
                continue
            img = resize_with_pad(img, *self.image_size)
            if self.augment is not None:
                if cam not in embodiment.WRIST_CAMERAS:
                    img = crop_rotate(img, rng, self.augment)
                img = color_jitter(img, rng, self.augment)
            images[cam] = self._pixels(img)
            masks[cam] = np.bool_(True)
        pano_mask = bool(raw.get("pano_mask", True))
        if raw.get("pano_cells") is not None:
            pano = None  # a feature cache's cells stand in for it
        elif pano_mask:
            pano = resize(raw["pano"], *self.pano_size)
            if self.augment is not None:
                # The ERP's columns are directions in the robot frame: no crop, rotation or roll.
                pano = color_jitter(pano, rng, self.augment)
            pano = self._pixels(pano)
        else:  # no panorama recorded: masked out, as a missing camera is
            pano = self._blank(self.pano_size)

        state_in = state_norm
        if raw.get("privileged") is not None:
            privileged = np.asarray(raw["privileged"], np.float32).reshape(-1)
            if state.shape[0] + privileged.shape[0] > self.model_action_dim:
                raise ValueError(
                    f"{privileged.shape[0]} privileged dims do not fit the state's padding "
                    f"({self.model_action_dim} - {state.shape[0]})"
                )
            state_in = np.concatenate([state_norm, privileged / np.float32(self.privileged_scale)])
        obs = {
            "images": images,
            "image_masks": masks,
            "pano": pano,
            "pano_mask": np.bool_(pano_mask),
            "state": pad_last(state_in, self.model_action_dim),
        }
        if detections is not None:
            del obs["images"]
            obs["view_detections"] = np.asarray(detections, np.float32)
        if pano is None:
            del obs["pano"]
            obs["pano_cells"] = np.asarray(raw["pano_cells"], np.float32)
        if self.tokenizer is not None:
            ids, mask = self.tokenizer(raw["instruction"], state_norm)
            obs["tokenized_prompt"] = np.asarray(ids, np.int32)
            obs["tokenized_prompt_mask"] = np.asarray(mask, bool)
        out = {"observation": obs}
        if "actions" in raw:
            rel = embodiment.to_relative(np.asarray(raw["actions"], np.float32), state)  # [h, d]
            out["actions"] = pad_last(
                quantile_normalize(rel, self.norm_stats["actions"]), self.model_action_dim
            )
            out["action_mask"] = np.asarray(raw["action_mask"], bool)
        if raw.get("pano_target") is not None:  # ModelConfig.pano_aux_dim's target, metres
            out["pano_target"] = np.asarray(raw["pano_target"], np.float32).reshape(-1)
        return out

    def _pixels(self, img: np.ndarray) -> np.ndarray:
        """uint8 [h, w, 3] → the sample's pixels: in the model's range, or as they are."""
        return to_model_range(img) if self.model_range else img

    def _blank(self, size: tuple[int, int]) -> np.ndarray:
        """A masked-out image [*size, 3]: the range's lowest value (black)."""
        if self.model_range:
            return np.full(size + (3,), -1.0, np.float32)
        return np.zeros(size + (3,), np.uint8)


@dataclasses.dataclass(frozen=True)
class OutputTransform:
    """Model actions [..., h, D] (normalised, relative, padded) → absolute robot actions."""

    norm_stats: dict[str, NormStats]  # the stats the model was trained with

    def __call__(self, actions: np.ndarray, state: np.ndarray) -> np.ndarray:
        """actions [..., h, D], state [..., d] (raw, not normalised) → [..., h, d] absolute."""
        rel = quantile_unnormalize(
            np.asarray(actions, np.float32)[..., : embodiment.ACTION_DIM],
            self.norm_stats["actions"],
        )
        return embodiment.to_absolute(rel, np.asarray(state, np.float32))
