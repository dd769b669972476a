"""The training configuration: one frozen dataclass tree, printed and saved with every run.

Named configs live in `experiments.configs`; command-line overrides change single fields
(`field=value`, `model.method=pi05`, `optimizer.peak_lr=1e-4`).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path

from panovla_jax import embodiment
from panovla_jax.models import encoder_checkpoint
from panovla_jax.models.panovla import ModelConfig
from panovla_jax.training.freeze import NAMED_FILTERS
from panovla_jax.training.optimizer import OptimizerConfig


class ConfigError(ValueError):
    """A config name, field or value that cannot be used; the message says which."""


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where batches come from and how they are prepared."""

    source: str = "dataset"  # "dataset" (ArrayRecord shards) or "synthetic" (fixed fake set)
    dataset: str = ""  # dataset root directory (manifest.json + shards)
    norm_stats: str = ""  # norm_stats.json; empty = <dataset>/norm_stats.json
    tokenizer: str = ""  # SentencePiece model file; empty = <dataset>/tokenizer.model
    num_workers: int = 2  # grain worker processes (0 = in the main process)
    augment: bool = True  # training augmentations (crop/rotate front, colour jitter)
    synthetic_size: int = 32  # examples in the synthetic set (source="synthetic")
    # Object positions (sim extra "privileged_state") in the state's padding dims: the
    # learning diagnostic; needs model.state_token to be read.
    privileged_state: bool = False
    # Metres per input unit of those positions. At 1 a 3 cm error near the stop moves the
    # input by 0.03 while the normalised state spans [-1, 1]; smaller values amplify it.
    privileged_scale: float = 1.0
    # State dims (embodiment.STATE names, e.g. base_x,base_y,base_theta) the policy never sees,
    # in training and serving alike: the test of whether the odometry lets a policy follow the
    # episode's clock instead of the target (experiments/RESULTS.md).
    hidden_state: tuple[str, ...] = ()
    # Local cameras (embodiment.LOCAL_CAMERAS names) the policy never sees, in training and
    # serving alike; all three with privileged_state is the state-only learner, whose only
    # input that changes while the base drives is the target's position.
    hidden_cameras: tuple[str, ...] = ()
    # Each episode's first `early_frames` frames appear `early_repeat` times per epoch (the
    # first decision, e.g. Move Pen's turn, is a few frames of each episode; 0 / 1: uniform).
    early_frames: int = 0
    early_repeat: int = 1
    # The frames within `close_frames` of each gripper close appear `close_repeat` times per
    # epoch (a policy whose arm lags its close grasps the air; 0 / 1: uniform).
    close_frames: int = 0
    close_repeat: int = 1
    # A directory for the frozen encoders' outputs per frame (data_pipeline.feature_cache),
    # computed once and read in place of the pixels: a frozen keypoint encoder's detections,
    # a frozen panorama encoder's pooled cells. "" encodes the pixels at every step.
    feature_cache: str = ""

    def __post_init__(self):
        # Checked here, so that a misspelt name is a config error before a run starts.
        for field, names in (
            ("hidden_state", embodiment.STATE.names),
            ("hidden_cameras", embodiment.LOCAL_CAMERAS),
        ):
            unknown = [n for n in getattr(self, field) if n not in names]
            if unknown:
                raise ValueError(f"{unknown} are not among the names {list(names)}")
        if self.feature_cache and self.augment:
            raise ValueError(
                "data.feature_cache holds the frames unaugmented: set data.augment=false with it"
            )
        for frames, repeat in (("early_frames", "early_repeat"), ("close_frames", "close_repeat")):
            if getattr(self, frames) < 0 or getattr(self, repeat) < 1:
                raise ValueError(
                    f"data.{frames} must be >= 0 and data.{repeat} >= 1, got "
                    f"{getattr(self, frames)} and {getattr(self, repeat)}"
                )


# The commands that write each pretrained-encoder field's directory, for the message when one
# is missing (they live in the experiments package; this module only names them).
ENCODER_MAKERS = {
    "image_encoder": "experiments/keypoint_encoder.sh or experiments.probe_views --save-encoder",
    "pano_encoder": "experiments.pretrain_pano",
}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A training run. Defaults are the paper's recipe (Section V, Training Configuration)."""

    name: str  # registry name; also the default run directory name
    model: ModelConfig = ModelConfig()  # architecture and method
    data: DataConfig = DataConfig()  # data source
    optimizer: OptimizerConfig = OptimizerConfig()  # AdamW, clip, schedule
    batch_size_per_device: int = 64  # the paper: 64 per GPU
    num_train_steps: int = 30_000  # the paper: 30K steps
    seed: int = 0  # params init, flow noise and data order
    frozen: tuple[str, ...] = ("lm", "pano_encoder")  # freeze.NAMED_FILTERS names or regexes
    frozen_dtype: str = "bfloat16"  # storage dtype of frozen params ("" keeps float32)
    fsdp_devices: int = 1  # size of the mesh's fsdp axis (must divide the device count)
    fsdp_min_bytes: int = 4 * 2**20  # arrays smaller than this stay replicated under FSDP
    checkpoint_dir: str = ""  # run directory; empty = runs/<name>
    save_every: int = 1_000  # steps between checkpoints
    keep: int = 3  # checkpoints kept
    log_every: int = 50  # steps between metric lines
    overwrite: bool = False  # allow replacing a run directory of a different config
    pretrained: str = ""  # public π0.5 params checkpoint to start from (empty = random init)
    pano_encoder: str = ""  # pretrained panorama encoder (experiments.pretrain_pano output)
    # Pretrained local-view SigLIP, all but its head (experiments.probe_views --save-encoder);
    # freeze it with frozen=siglip_body, which leaves the fresh head training.
    image_encoder: str = ""
    allow_random_frozen: bool = False  # let frozen groups keep a random init (tests, debugging)

    def random_frozen(self) -> list[tuple[str, str]]:
        """The frozen groups no weights are loaded for: [(group, override that loads them)].

        ``lm`` is loaded by ``pretrained=`` (a π0.5 params checkpoint); ``pano_encoder`` (only
        the panovla method has one) by ``pano_encoder=``; ``siglip_body`` by ``image_encoder=``
        or ``pretrained=``. Groups named by regex are not judged.
        """
        frozen = set(self.frozen)
        out = []
        if {"lm", NAMED_FILTERS["lm"]} & frozen and not self.pretrained:
            out.append(("lm", "pretrained=PATH (a π0.5 params checkpoint)"))
        has_encoder = self.model.method == "panovla"
        if has_encoder and {"pano_encoder", NAMED_FILTERS["pano_encoder"]} & frozen:
            if not self.pano_encoder:
                out.append(("pano_encoder", "pano_encoder=PATH (experiments.pretrain_pano)"))
        body = {"siglip_body", NAMED_FILTERS["siglip_body"]} & frozen
        if body and not (self.image_encoder or self.pretrained):
            out.append(("siglip_body", "image_encoder=PATH (experiments.probe_views)"))
        return out

    def check_frozen_sources(self) -> None:
        """Stop (ValueError naming the override) when a frozen group would stay at its random
        init, unless ``allow_random_frozen``: a frozen random Gemma or panorama encoder trains
        nothing useful and says nothing about it."""
        missing = self.random_frozen()
        if missing and not self.allow_random_frozen:
            groups = ", ".join(g for g, _ in missing)
            how = "; ".join(f"for {g} pass {o}" for g, o in missing)
            raise ValueError(
                f"config {self.name!r} freezes {groups} but loads no weights for it: {how}, "
                "or pass allow_random_frozen=true to train around a random frozen init"
            )

    def check_sources(self) -> None:
        """Stop (ValueError naming the field) before any data loads when the run could not
        start from the weights it names: a frozen group left random (`check_frozen_sources`),
        or an ``image_encoder`` / ``pano_encoder`` directory without its encoder.json."""
        self.check_frozen_sources()
        for field, maker in ENCODER_MAKERS.items():
            path = getattr(self, field)
            if path and not (Path(path) / encoder_checkpoint.META_FILE).is_file():
                raise ValueError(
                    f"{field}={path}: no {encoder_checkpoint.META_FILE} there; make one with "
                    f"{maker}"
                )

    @property
    def run_dir(self) -> str:
        return self.checkpoint_dir or f"runs/{self.name}"

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        """The config `to_json` wrote (checkpoint metas, run.json, config files).

        Raises ConfigError naming the section and field that do not fit.
        """
        try:
            return from_dict(cls, json.loads(text))
        except json.JSONDecodeError as e:
            raise ConfigError(f"config file: not JSON ({e})") from None
        except (TypeError, ValueError, AttributeError) as e:
            if isinstance(e, ConfigError):
                raise
            raise ConfigError(f"config file: {e}") from None


def from_dict(cls, data: dict):
    """One config dataclass (nested sections recursively) from its `asdict` form; JSON lists
    become the tuples the fields declare, optional ones (``tuple[int, int] | None``) included:
    a list left in a ModelConfig makes it unhashable, and jit takes it as a static argument.

    Raises ConfigError naming an unknown field; a value the dataclass refuses raises its own
    TypeError or ValueError."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown field(s) {', '.join(sorted(unknown))}")
    kwargs = {}
    for name in names & set(data):
        v, tp = data[name], hints[name]
        if typing.get_origin(tp) in (typing.Union, types.UnionType):  # X | None: as X
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        if dataclasses.is_dataclass(tp) and v is not None:
            v = from_dict(tp, v)
        elif typing.get_origin(tp) is tuple and v is not None:
            v = tuple(v)
        kwargs[name] = v
    return cls(**kwargs)
