"""The run directory and policy assembly: the one place that knows a run's layout on disk and
builds a :class:`panovla_jax.policy.Policy` from it (after openpi's ``policy_config.py``).

A run directory (``runs/<name>``; ``experiments.train`` and ``experiments.import_pi05`` write it):

  <run>/run.json                 the run's config fingerprint (``training.checkpoint.RUN_FILE``)
  <run>/checkpoints/<step>/...   Orbax params, opt_state, meta (``training.checkpoint``)
  <run>/assets/norm_stats.json   what inference needs beside the weights: the norm stats
  <run>/assets/tokenizer.model   and the SentencePiece prompt tokenizer
  <run>/assets/image_codec.json  how the training images were stored (image_format, jpeg_quality,
                                 jpeg_chroma)

Norm stats resolve from an explicit file, else the checkpoint's meta, else the run's
``assets/norm_stats.json``, else the config's ``data.norm_stats`` / ``<dataset>/norm_stats.json``;
a checkpoint trained on the synthetic set (``data.source=synthetic``, already in model space)
gets identity statistics. The tokenizer resolves from an explicit file, else the run's
``assets/tokenizer.model``, else the config's ``data.tokenizer`` / ``<dataset>/tokenizer.model``;
a synthetic-set run (its prompts were random token ids, never text) saves a small SentencePiece
model to its assets (:func:`write_synthetic_tokenizer`), and one saved without it gets the same
model rebuilt on the spot.

Serving tokenizes strictly: a prompt over the model's ``max_token_len`` tokens (with the state)
is refused, not truncated -- unless the model is too short for any prompt with its state (the
tiny debug models), where every prompt is truncated as in training.

The serving transforms are training's ``InputTransform`` (no augmentation) and
``OutputTransform``; the policy's raw observation keys are the server's (``"prompt"``).

Serving first stores each raw image as the training set stored its frames and reads it back
(``data_pipeline.records.roundtrip_image``): a policy trained on decoded JPEG frames otherwise
meets images without the codec's artifacts, and the CPU-size policies did not survive that (a
view-based position estimate moved by up to 90 cm between a recorded frame and the same
frame rendered afresh; experiments/RESULTS.md, 2026-12-24). The codec resolves from the run's
``assets/image_codec.json``, else the config's ``<dataset>/manifest.json``; none (the images
as they come) for the synthetic set or where neither exists.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np

from data_pipeline.loader import TOKENIZER_NAME
from data_pipeline.manifest import (
    LEGACY_JPEG_CHROMA,
    MANIFEST_NAME,
    NORM_STATS_NAME,
    DatasetError,
    jpeg_chroma,
    read_manifest,
)
from data_pipeline.records import (
    DEFAULT_JPEG_CHROMA,
    IMAGE_FORMATS,
    JPEG_CHROMAS,
    roundtrip_image,
)
from data_pipeline.transforms import (
    InputTransform,
    NormStats,
    OutputTransform,
    load_norm_stats,
    load_prompt_tokenizer,
    norm_stats_from_json,
)
from experiments import configs
from panovla_jax import embodiment
from panovla_jax.models.panovla import ModelConfig, PanoVLAModel
from panovla_jax.models.tokenizer import (
    PromptTokenizer,
    discretize_state,
    format_prompt,
    train_tiny_sentencepiece,
)
from panovla_jax.policy import ObservationError, Policy
from panovla_jax.policy import load_policy as load_policy_with
from panovla_jax.training.config import TrainConfig

CHECKPOINTS = "checkpoints"  # Orbax step directories of the run
ASSETS = "assets"  # beside the checkpoints: what inference needs besides the weights
# in ASSETS: {"image_format", "jpeg_quality", "jpeg_chroma"} (no chroma: written before it
# existed, when every dataset was "420")
IMAGE_CODEC_NAME = "image_codec.json"
IMPORT_FILE = "import.json"  # provenance of an imported (π0.5) run


class PolicyError(RuntimeError):
    """A checkpoint that cannot be made a policy as asked; the message says what is missing."""


# ------------------------------------------------------------------------------ run directory


def run_dir_of(checkpoint: str | Path) -> Path:
    """The run directory of a --checkpoint argument (the run itself or its checkpoints folder)."""
    path = Path(checkpoint)
    if (path / CHECKPOINTS).is_dir() or path.name != CHECKPOINTS:
        return path
    return path.parent


def write_assets(
    run_dir: str | Path,
    norm_stats: dict[str, NormStats],
    tokenizer: str | Path | None,
    image_codec: dict | None = None,
) -> Path:
    """``<run>/assets``: the norm stats, (when the file exists) a copy of the tokenizer and
    (when given) the training images' codec ({"image_format", "jpeg_quality", "jpeg_chroma"})."""
    assets = Path(run_dir) / ASSETS
    assets.mkdir(parents=True, exist_ok=True)
    stats_json = {k: v.to_json() for k, v in norm_stats.items()}
    (assets / NORM_STATS_NAME).write_text(json.dumps({"norm_stats": stats_json}, indent=1))
    if tokenizer and Path(tokenizer).is_file():
        shutil.copyfile(tokenizer, assets / TOKENIZER_NAME)
    if image_codec is not None:
        (assets / IMAGE_CODEC_NAME).write_text(json.dumps(image_codec))
    return assets


def dataset_image_codec(cfg: TrainConfig) -> dict | None:
    """How ``cfg.data.dataset`` stores its frames, {"image_format", "jpeg_quality",
    "jpeg_chroma"}; None for the synthetic set or a dataset root that is not there."""
    if cfg.data.source != "dataset" or not cfg.data.dataset:
        return None
    try:
        manifest = read_manifest(cfg.data.dataset)
    except DatasetError:
        return None
    return {
        "image_format": manifest["image_format"],
        "jpeg_quality": manifest["jpeg_quality"],
        "jpeg_chroma": jpeg_chroma(manifest),
    }


def known_image_codec(fmt, quality: int, chroma: str = DEFAULT_JPEG_CHROMA) -> bool:
    """Whether (image_format, jpeg_quality, jpeg_chroma) is a codec the dataset writer stores
    frames in."""
    return fmt in IMAGE_FORMATS and 1 <= quality <= 100 and chroma in JPEG_CHROMAS


def resolve_image_codec(cfg: TrainConfig, run_dir: Path) -> tuple[dict | None, str]:
    """(the training images' codec or None, where it came from); see the module docstring."""
    path = run_dir / ASSETS / IMAGE_CODEC_NAME
    if path.is_file():
        try:
            codec = json.loads(path.read_text())
            fmt, quality = codec["image_format"], int(codec["jpeg_quality"])
            chroma = codec.get("jpeg_chroma", LEGACY_JPEG_CHROMA)
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise PolicyError(f"{path}: not an image codec ({e})") from None
        if not known_image_codec(fmt, quality, chroma):
            raise PolicyError(
                f"{path}: image_format {fmt!r}, jpeg_quality {quality}, jpeg_chroma {chroma!r} "
                "unknown"
            )
        return {"image_format": fmt, "jpeg_quality": quality, "jpeg_chroma": chroma}, str(path)
    codec = dataset_image_codec(cfg)
    if codec is not None:
        return codec, str(Path(cfg.data.dataset) / MANIFEST_NAME)
    return None, "none (the images as they come)"


def tiny_tokenizer(out_dir: str | Path) -> Path:
    """A small SentencePiece model (``out_dir/tok.model``), the same every time: the tokenizer
    of runs and policies that have none of their own (the synthetic set, fresh weights)."""
    rng = np.random.default_rng(0)
    text = [format_prompt("pick up the object", rng.integers(0, 256, 17)) for _ in range(50)]
    return train_tiny_sentencepiece(Path(out_dir) / "tok", text)


def write_synthetic_tokenizer(run_dir: str | Path) -> Path:
    """``<run>/assets/tokenizer.model`` of a synthetic-set run: :func:`tiny_tokenizer`, so the
    run serves without a tokenizer argument (its training prompts were token ids, not text)."""
    assets = Path(run_dir) / ASSETS
    assets.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        model = tiny_tokenizer(tmp)
        staged = assets / f".{TOKENIZER_NAME}.tmp"
        shutil.copyfile(model, staged)
        staged.replace(assets / TOKENIZER_NAME)  # never a half-copied tokenizer in the assets
    return assets / TOKENIZER_NAME


def dataset_tokenizer(cfg: TrainConfig) -> Path:
    """The tokenizer a config trains with: data.tokenizer, else <dataset>/tokenizer.model."""
    return (
        Path(cfg.data.tokenizer) if cfg.data.tokenizer else Path(cfg.data.dataset) / TOKENIZER_NAME
    )


def identity_norm_stats() -> dict[str, NormStats]:
    """Statistics under which quantile normalisation is the identity on [-1, 1]."""
    d = embodiment.ACTION_DIM
    one = NormStats(
        mean=np.zeros(d, np.float32),
        std=np.ones(d, np.float32),
        q01=np.full(d, -1.0, np.float32),
        q99=np.ones(d, np.float32),
    )
    return {"state": one, "actions": one}


def resolve_norm_stats(meta: dict, cfg, override: str | None, run_dir: Path) -> tuple[dict, str]:
    """(norm stats, where they came from); see the module docstring for the order."""
    try:
        if override:
            return load_norm_stats(override), override
        if meta.get("norm_stats"):
            return norm_stats_from_json(meta["norm_stats"], where="checkpoint meta"), "checkpoint"
    except (FileNotFoundError, ValueError) as e:
        raise PolicyError(str(e)) from None
    data = cfg.data
    candidates = [run_dir / ASSETS / NORM_STATS_NAME]
    if data.norm_stats:
        candidates.append(Path(data.norm_stats))
    if data.dataset:
        candidates.append(Path(data.dataset) / NORM_STATS_NAME)
    for path in candidates:
        if path.is_file():
            try:
                return load_norm_stats(path), str(path)
            except ValueError as e:
                raise PolicyError(str(e)) from None
    if data.source == "synthetic":
        return identity_norm_stats(), "identity (trained on the synthetic set)"
    tried = ", ".join(str(p) for p in candidates)
    raise PolicyError(f"the checkpoint has no norm stats (tried {tried}); pass --norm-stats FILE")


SYNTHETIC_TOKENIZER = "tiny SentencePiece (synthetic-set run saved without a tokenizer)"


def resolve_tokenizer(cfg, override: str | None, run_dir: Path) -> tuple[Path, str]:
    """(the prompt tokenizer's file, where it came from); see the module docstring for the
    order."""
    if override:
        return Path(override), override
    if (run_dir / ASSETS / TOKENIZER_NAME).is_file():
        return run_dir / ASSETS / TOKENIZER_NAME, str(run_dir / ASSETS / TOKENIZER_NAME)
    if cfg.data.tokenizer or cfg.data.dataset:
        return dataset_tokenizer(cfg), str(dataset_tokenizer(cfg))
    if cfg.data.source == "synthetic":
        return tiny_tokenizer(tempfile.mkdtemp(prefix="panovla-tok-")), SYNTHETIC_TOKENIZER
    raise PolicyError(
        f"no {run_dir / ASSETS / TOKENIZER_NAME} and the checkpoint's config names no "
        "tokenizer (data.tokenizer / data.dataset); "
        "pass --tokenizer FILE (the SentencePiece model it was trained with)"
    )


# -------------------------------------------------------------------------------- transforms


class ServingInputTransform:
    """The policy's raw observation → the training InputTransform's model sample.

    The raw key is the server's ``"prompt"``; the dataset's record field, which InputTransform
    reads, is ``"instruction"``: this is the one place the name changes.
    """

    def __init__(
        self, transform: InputTransform, privileged: bool = False, image_codec: dict | None = None
    ):
        self.transform = transform
        # The run read the objects' positions (data.privileged_state): without them it would
        # see zeros in their dims and act as if blind, so their absence is refused; a run
        # trained without them never learned those dims, so positions sent to it are dropped.
        self.privileged = privileged
        # The training images' codec (module docstring), applied to every raw image at the
        # size it comes in, as the recorder applied it to the camera's frames; None: none.
        self.image_codec = image_codec

    def _as_stored(self, image: np.ndarray) -> np.ndarray:
        if self.image_codec is None:
            return image
        return roundtrip_image(
            np.ascontiguousarray(image, np.uint8),
            self.image_codec["image_format"],
            self.image_codec["jpeg_quality"],
            self.image_codec.get("jpeg_chroma", LEGACY_JPEG_CHROMA),
        )

    def __call__(self, raw: dict) -> dict:
        privileged = raw.get("privileged") if self.privileged else None
        if self.privileged and privileged is None:
            raise ObservationError(
                "'privileged' is missing: this policy was trained with data.privileged_state "
                "(the objects' positions in the base frame, metres) and cannot act without it"
            )
        sample = self.transform(
            {
                "images": {c: self._as_stored(v) for c, v in raw["images"].items()},
                "pano": self._as_stored(raw["pano"]),
                "state": raw["state"],
                "instruction": raw["prompt"],
                "privileged": privileged,
            }
        )
        return sample["observation"]


def build_transforms(
    norm_stats: dict[str, NormStats],
    model: ModelConfig,
    tokenizer_path: str | Path,
    hidden_state: tuple[str, ...] = (),
    privileged_scale: float = 1.0,
    privileged: bool = False,
    hidden_cameras: tuple[str, ...] = (),
    image_codec: dict | None = None,
) -> tuple[ServingInputTransform, OutputTransform]:
    """The serving transforms: training's InputTransform without augmentation, OutputTransform.
    hidden_state: the run's data.hidden_state (state dims the model was trained without);
    privileged_scale and privileged: its data.privileged_scale and data.privileged_state;
    hidden_cameras: its data.hidden_cameras; image_codec: its training images' codec
    (:func:`resolve_image_codec`), None to pass images as they come."""
    path = Path(tokenizer_path)
    if not path.is_file():
        raise PolicyError(f"tokenizer {path} not found; pass --tokenizer FILE")
    with_state = model.prompt_state
    probe = PromptTokenizer(path, model.max_token_len, with_state=with_state)
    vocab = probe.vocab_size
    if vocab > model.vocab_size:
        raise PolicyError(
            f"tokenizer {path} has {vocab} tokens, more than the model's vocabulary "
            f"({model.vocab_size}): not the tokenizer this model was trained with"
        )
    transform = InputTransform(
        norm_stats=norm_stats,
        image_size=tuple(model.image_size),
        pano_size=tuple(model.pano_size),
        model_action_dim=model.action_dim,
        tokenizer=load_prompt_tokenizer(
            path,
            model.max_token_len,
            strict=prompts_can_fit(probe, model.max_token_len),
            with_state=with_state,
        ),
        augment=None,
        hidden_state=tuple(hidden_state),
        privileged_scale=privileged_scale,
        hidden_cameras=tuple(hidden_cameras),
        # The policy's sampler maps pixels on the device (Observation.in_model_range).
        model_range=False,
    )
    return ServingInputTransform(transform, privileged, image_codec), OutputTransform(norm_stats)


def prompts_can_fit(tokenizer: PromptTokenizer, max_len: int) -> bool:
    """Whether a one-word instruction with a state fits ``max_len`` tokens: if not (the tiny
    debug models), strict tokenizing would refuse every prompt, so serving truncates as
    training did."""
    state = discretize_state(np.zeros(embodiment.STATE_DIM, np.float32))
    prompt = format_prompt("go", state if tokenizer.with_state else None)
    return len(tokenizer.encode(prompt)) <= max_len


def make_transforms_factory(
    checkpoint: str | Path,
    norm_stats: str | None = None,
    tokenizer: str | None = None,
    images_as_stored: bool = False,
):
    """``make_transforms(meta, model_config)`` for ``panovla_jax.policy.load_policy`` of
    ``checkpoint``, with optional overrides of the norm stats and tokenizer files.
    ``images_as_stored``: the observations' images come read back from a dataset already
    (offline evaluation), so the training set's codec is not applied again.

    The factory records where the stats and the tokenizer came from in ``.sources``.
    """
    sources: dict = {}
    run_dir = run_dir_of(checkpoint)

    def make(meta: dict, model: ModelConfig):
        try:
            cfg = TrainConfig.from_json(json.dumps(meta["config"]))
        except (KeyError, ValueError) as e:
            raise PolicyError(f"checkpoint meta holds no usable config: {e}") from None
        stats, stats_source = resolve_norm_stats(meta, cfg, norm_stats, run_dir)
        tok, tok_source = resolve_tokenizer(cfg, tokenizer, run_dir)
        codec, codec_source = resolve_image_codec(cfg, run_dir)
        if images_as_stored:
            codec, codec_source = None, "none (images_as_stored: as the dataset stored them)"
        sources.update(
            norm_stats=stats_source, tokenizer=tok_source, name=cfg.name, image_codec=codec,
            image_codec_source=codec_source,
            privileged_state=cfg.data.privileged_state, hidden_state=cfg.data.hidden_state,
            hidden_cameras=cfg.data.hidden_cameras,
        )  # fmt: skip
        input_t, output_t = build_transforms(
            stats, model, tok, cfg.data.hidden_state, cfg.data.privileged_scale,
            cfg.data.privileged_state, cfg.data.hidden_cameras, codec,
        )  # fmt: skip
        sources["prompts_truncated"] = not input_t.transform.tokenizer.strict
        return input_t, output_t

    make.sources = sources
    return make


# ---------------------------------------------------------------------------------- policies


def load_policy(
    checkpoint: str | Path,
    *,
    step: int | None = None,
    tokenizer: str | None = None,
    norm_stats: str | None = None,
    num_steps: int = 10,
    noise_scale: float = 1.0,
    seed: int = 0,
    images_as_stored: bool = False,
) -> Policy:
    """A run's policy with its training transforms (not yet warm); metadata says what was
    loaded (checkpoint, step, config name, norm-stats, tokenizer and image-codec sources).
    ``images_as_stored``: see :func:`make_transforms_factory`."""
    factory = make_transforms_factory(checkpoint, norm_stats, tokenizer, images_as_stored)
    policy = load_policy_with(
        checkpoint, factory, step=step, num_steps=num_steps, noise_scale=noise_scale, seed=seed
    )
    policy.metadata.update(
        config=factory.sources["name"],
        norm_stats_source=factory.sources["norm_stats"],
        tokenizer_source=factory.sources["tokenizer"],
        # A diagnostic policy that reads the simulator's object positions ("privileged").
        privileged_state=factory.sources["privileged_state"],
        hidden_state=list(factory.sources["hidden_state"]),
        hidden_cameras=list(factory.sources["hidden_cameras"]),
        # How raw images are stored and read back before the transforms (module docstring).
        image_codec=factory.sources["image_codec"],
        image_codec_source=factory.sources["image_codec_source"],
        # True only for a model too short for any prompt with its state (see prompts_can_fit).
        prompts_truncated=factory.sources["prompts_truncated"],
    )
    return policy


def fresh_policy(config_name: str, overrides=(), tokenizer: str | None = None,
                 num_steps: int = 10, noise_scale: float = 1.0,
                 image_codec: dict | None = None) -> Policy:  # fmt: skip
    """A policy of a named config with fresh random weights, for benchmarks that need no
    checkpoint.

    The weights are the model's initialisers under the config's seed, the norm stats are the
    identity, and without a tokenizer file a small SentencePiece model is trained on the spot:
    every prompt is padded to the model's token length, so the tokenizer changes none of the
    work timed. ``image_codec`` ({"image_format", "jpeg_quality"}) makes the input transform
    store each raw image as such a dataset would (what a trained run's policy does), None
    passes images as they come. Raises configs.ConfigError for an unknown config or override.
    """
    cfg = configs.load_config(config_name, list(overrides))
    model = PanoVLAModel(cfg.model)
    params = jax.jit(model.init)(jax.random.key(cfg.seed))
    if tokenizer is None:
        tokenizer = str(tiny_tokenizer(tempfile.mkdtemp()))
    input_t, output_t = build_transforms(
        identity_norm_stats(), cfg.model, tokenizer, image_codec=image_codec
    )
    return Policy(model, params, input_transform=input_t, output_transform=output_t,
                  num_steps=num_steps, noise_scale=noise_scale,
                  metadata={"config": cfg.name, "image_codec": image_codec})  # fmt: skip
