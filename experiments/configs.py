"""Named training configs and command-line overrides.

Launch: `python -m experiments.train --config NAME [field=value ...]`.

- `debug`: tiny PanoVLA on a fixed synthetic set; runs on a CPU in about a minute, and the loss
  falls. `debug_<method>` is the same for each of the five methods.
- `<method>`: full size (Gemma-2B VLM, Gemma-300M action expert, SigLIP So400m/14, 100M
  panorama expert for PanoVLA), the paper's recipe: AdamW, clip 1.0, 5K warmup to 5e-5,
  30K steps, bf16, 64 per device, LM and panorama encoder frozen. Set data.dataset=DIR.
- `<method>_<task>`: the same, fine-tuned per task on `data/<task>` (the paper trains one
  policy per task).
- `panovla_<size>_<task>` and `panovla_siglip_<size>_<task>`: the expert-size ablation grid of
  Table II (sizes 50m, 100m, 200m, 300m).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path

from panovla_jax.models.panovla import METHODS, ModelConfig
from panovla_jax.training.config import ConfigError, DataConfig, TrainConfig
from panovla_jax.training.optimizer import OptimizerConfig
from sim import tasks as task_registry

TASKS = tuple(task_registry.TASKS)  # the per-task configs follow the simulator's task registry
PANO_EXPERT_SIZES = ("50m", "100m", "200m", "300m")
# The same grid at the CPU tier (`experiments.ablate --base-config cpu_panovla_<task> --experts
# ...`): gemma.VARIANTS in the full sizes' pattern.
CPU_PANO_EXPERTS = tuple(f"tiny_pano_{size}" for size in PANO_EXPERT_SIZES)


TINY_MODEL = ModelConfig(
    method="panovla",
    vlm_variant="tiny_vlm",
    action_expert_variant="tiny_action",
    pano_expert_variant="tiny_pano",
    siglip_variant="tiny/14",
    pano_encoder_variant="tiny",
    vocab_size=512,
    action_horizon=8,
    max_token_len=48,
    image_size=(28, 28),
    pano_size=(16, 32),
    pano_token_grid=(2, 4),
    adapter_hidden=32,
    dtype="float32",
    remat=False,
)


def _debug(method: str, name: str | None = None) -> TrainConfig:
    return TrainConfig(
        name=name or f"debug_{method}",
        model=dataclasses.replace(TINY_MODEL, method=method),
        data=DataConfig(source="synthetic", num_workers=0, augment=False, synthetic_size=16),
        optimizer=OptimizerConfig(peak_lr=3e-3, warmup_steps=20),
        batch_size_per_device=8,
        num_train_steps=300,
        save_every=100,
        log_every=25,
        frozen_dtype="",
        # Tests and smoke runs freeze the tiny VLM and panorama encoder at their random init on
        # purpose (the frozen-parameter paths); real runs load them (`pretrained=`, ...).
        allow_random_frozen=True,
    )


# The CPU recipe (experiments/RESULTS.md): the tiny geometry with a wider action expert, the
# 32-step chunk, room for the whole prompt (~110 tokens with the 17 state bins) and a continuous
# state token (a VLM trained from scratch has no ordinal sense of the 256 bin tokens), and the
# state added to the action tokens (the prefix token alone reaches the action expert through
# one 16-wide key/value head per layer).
CPU_MODEL = dataclasses.replace(
    TINY_MODEL,
    action_expert_variant="mini_action",
    action_horizon=32,
    max_token_len=128,
    state_token=True,
    state_to_actions=True,
)

# The `small` tier (≈ 6-9 M parameters): minutes on one GPU, the reduced-size closed-loop runs.
SMALL_MODEL = ModelConfig(
    vlm_variant="small_vlm",
    action_expert_variant="small_action",
    pano_expert_variant="small_pano",
    siglip_variant="mini/8",
    pano_encoder_variant="small",
    vocab_size=512,
    action_horizon=32,
    max_token_len=128,
    image_size=(56, 56),
    pano_size=(64, 128),
    # The paper's grid: a cell is 8x8 ERP pixels, so the pen holder (2-12 px at 64x128) is as
    # large a part of its cell as at the paper's 256x512 with 32x32-pixel cells. At 4x8 the
    # average pool diluted it four times more, and the policy ignored the panorama
    # (experiments/RESULTS.md, 2026-12-19).
    pano_token_grid=(8, 16),
    adapter_hidden=256,
    dtype="float32",
    remat=False,
    state_token=True,
    state_to_actions=True,
)


def _cpu(method: str, task: str | None = None) -> TrainConfig:
    """Trains on a 2-core CPU in under an hour; no pretrained weights exist at this size, so
    everything trains (nothing frozen) from scratch."""
    return TrainConfig(
        name=f"cpu_{method}" if task is None else f"cpu_{method}_{task}",
        model=dataclasses.replace(CPU_MODEL, method=method),
        data=DataConfig(dataset=f"data/{task}" if task else "", num_workers=0, augment=False),
        optimizer=OptimizerConfig(peak_lr=1e-3, warmup_steps=200, decay_steps=12_000),
        batch_size_per_device=32,
        num_train_steps=12_000,
        save_every=4_000,
        log_every=500,
        frozen=(),
        frozen_dtype="",
    )


def _small(method: str, task: str | None = None) -> TrainConfig:
    """The `small` tier on one GPU, trained from scratch (no pretrained weights at this size)."""
    return TrainConfig(
        name=f"small_{method}" if task is None else f"small_{method}_{task}",
        model=dataclasses.replace(SMALL_MODEL, method=method),
        data=DataConfig(dataset=f"data/{task}" if task else "", num_workers=4, augment=False),
        optimizer=OptimizerConfig(peak_lr=5e-4, warmup_steps=300, decay_steps=8_000),
        batch_size_per_device=64,
        num_train_steps=8_000,
        save_every=4_000,
        log_every=500,
        frozen=(),
        frozen_dtype="",
    )


# The `kp` tier: the image recipe that completes Move Pen (experiments/RESULTS.md, G8): the CPU
# model at 56² local views read by the pretrained keypoint encoder, the paper's 8x16 panorama
# grid on a 64x128 ERP, the instruction-only prompt, the first decision weighted. 16,000 steps
# take 3-6 minutes on one H100/H200; on the 2-core CPU about 1 s a step.
KP_MODEL = dataclasses.replace(
    CPU_MODEL,
    siglip_variant="kp64x32d1-relu",
    image_size=(56, 56),
    pano_size=(64, 128),
    pano_token_grid=(8, 16),
    # The state reaches the model by its token and the action tokens; without the 17 bins the
    # prompt is the instruction alone (<= 24 tokens), the prefix's cost a fraction of it.
    prompt_state=False,
    max_token_len=24,
)
# The image-route baselines read the panorama at PanoVLA's pixels (64x128 = 8,192): the ERP
# whole, or three 52x52 stacked views (8,112); squeezed into a 56² image they kept 28x56.
KP_PANO_IMAGE = {"pi05_pano": (64, 128), "pi05_stacked_pano": (52, 156)}


def _kp(method: str, task: str | None = None) -> TrainConfig:
    """The `kp` tier (KP_MODEL) on one GPU; its local-view encoder is the one
    experiments/keypoint_encoder.sh saves (``image_encoder=``, trained on), its panorama encoder
    (panovla) the one experiments.pretrain_pano saves (``pano_encoder=``, frozen)."""
    return TrainConfig(
        name=f"kp_{method}" if task is None else f"kp_{method}_{task}",
        model=dataclasses.replace(
            KP_MODEL, method=method, pano_image_size=KP_PANO_IMAGE.get(method)
        ),
        data=DataConfig(
            dataset=f"data/{task}" if task else "",
            num_workers=4,
            augment=False,
            # Move Pen's turn at frame 0 is about 1 in 190 of an episode's frames; weighted
            # alike, no seed's panorama steered it (RESULTS.md, G5/G6), x20 two of three did.
            early_frames=4,
            early_repeat=20,
        ),
        optimizer=OptimizerConfig(peak_lr=1e-3, warmup_steps=200, decay_steps=16_000),
        batch_size_per_device=32,
        num_train_steps=16_000,
        save_every=2_000,
        log_every=500,
        image_encoder="runs/keypoint_encoder/encoder",
        frozen=("pano_encoder",) if method == "panovla" else (),
        frozen_dtype="",
    )


def _full(
    method: str, task: str | None = None, pano_size: str = "100m", name: str | None = None
) -> TrainConfig:
    name = name or (method if task is None else f"{method}_{task}")
    return TrainConfig(
        name=name,
        # flow_unroll: -3.8 ms at batch 1 on an H200 (BENCHMARKS.md, round 7), for a compile
        # about 40 s longer: the serving path's winner. The CPU tiers keep the loop, whose
        # compile the tests and the demo pay many times.
        model=ModelConfig(method=method, pano_expert_variant=f"pano_{pano_size}", flow_unroll=True),
        data=DataConfig(dataset=f"data/{task}" if task else ""),
    )


def _build_registry() -> dict[str, typing.Callable[[], TrainConfig]]:
    reg: dict[str, typing.Callable[[], TrainConfig]] = {"debug": lambda: _debug("panovla", "debug")}
    for m in METHODS:
        reg[f"debug_{m}"] = lambda m=m: _debug(m)
        reg[m] = lambda m=m: _full(m)
        reg[f"cpu_{m}"] = lambda m=m: _cpu(m)
        reg[f"small_{m}"] = lambda m=m: _small(m)
        reg[f"kp_{m}"] = lambda m=m: _kp(m)
        for t in TASKS:
            reg[f"{m}_{t}"] = lambda m=m, t=t: _full(m, t)
            reg[f"cpu_{m}_{t}"] = lambda m=m, t=t: _cpu(m, t)
            reg[f"small_{m}_{t}"] = lambda m=m, t=t: _small(m, t)
            reg[f"kp_{m}_{t}"] = lambda m=m, t=t: _kp(m, t)
    for m in ("panovla", "panovla_siglip"):
        for size in PANO_EXPERT_SIZES:
            for t in TASKS:
                name = f"{m}_{size}_{t}"
                reg[name] = lambda m=m, s=size, t=t, n=name: _full(m, t, s, n)
    return reg


REGISTRY = _build_registry()


def get_config(name: str) -> TrainConfig:
    if name not in REGISTRY:
        close = [n for n in REGISTRY if name.split("_")[0] in n][:8]
        hint = f"; similar: {', '.join(close)}" if close else ""
        raise ConfigError(f"unknown config {name!r}{hint}. `--list` shows all {len(REGISTRY)}")
    return REGISTRY[name]()


def _convert(value: str, tp, path: str):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value.lower() in ("none", "null"):
            return None
        return _convert(value, args[0], path)
    if tp is bool:
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{path}: expected true/false, got {value!r}")
    if tp in (int, float):
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(f"{path}: expected {tp.__name__}, got {value!r}") from None
    if tp is str:
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        items = [v for v in value.strip("()[] ").split(",") if v.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v.strip(), args[0], path) for v in items)
        if len(items) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} comma-separated values, got {value!r}")
        return tuple(_convert(v.strip(), a, path) for v, a in zip(items, args))
    raise ConfigError(f"{path}: cannot set a field of type {tp} from the command line")


def _set(cfg, keys: list[str], value: str, path: str):
    if not dataclasses.is_dataclass(cfg):
        raise ConfigError(f"{path}: {'.'.join(keys)} is not a config section")
    hints = typing.get_type_hints(type(cfg))
    fields = {f.name for f in dataclasses.fields(cfg)}
    key = keys[0]
    if key not in fields:
        raise ConfigError(
            f"unknown field {path!r}; {type(cfg).__name__} has: {', '.join(sorted(fields))}"
        )
    if len(keys) == 1:
        new = _convert(value, hints[key], path)
    else:
        new = _set(getattr(cfg, key), keys[1:], value, path)
    try:
        return dataclasses.replace(cfg, **{key: new})
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{path}={value}: {e}") from None


def apply_overrides(cfg: TrainConfig, overrides: typing.Sequence[str]) -> TrainConfig:
    """`a.b=value` strings applied in order; errors name the field and the value."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form field=value")
        path, value = item.split("=", 1)
        cfg = _set(cfg, path.strip().split("."), value.strip(), path.strip())
    return cfg


def load_config(name_or_file: str, overrides: typing.Sequence[str] = ()) -> TrainConfig:
    """A registered config, or a config JSON file (``<run>/run.json`` holds one under
    "config"), with ``field=value`` overrides applied. Raises ConfigError."""
    path = Path(name_or_file)
    if path.suffix == ".json" and path.exists():
        try:
            raw = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path}: not JSON ({e})") from None
        cfg = TrainConfig.from_json(json.dumps(raw.get("config", raw)))
    else:
        cfg = get_config(name_or_file)
    return apply_overrides(cfg, list(overrides))
