"""Model FLOPs of one training sample and one action chunk, counted analytically.

Counting rules (what "model FLOPs" means in this project's MFU figures):
- A dense matmul of a weight with P entries applied to t tokens is 2·P·t FLOPs; gathers
  (embeddings) and elementwise work are not counted. Attention adds 4·T_q·T_k·heads·head_dim
  per layer (scores and weighted sum) over the full key range each query block sees.
- Backward of a trainable layer costs 2× its forward (activation and weight gradients).
- A frozen layer that gradients must pass through (the VLM expert: SigLIP below it trains)
  costs 1× its forward in the backward pass (activation gradients, no weight gradients).
- A frozen module with nothing trainable below it (the panorama encoder at the input) costs
  its forward only.
- Rematerialisation is not counted: it is an implementation cost, not model work.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from panovla_jax.models import gemma, keypoint_encoder, siglip
from panovla_jax.models.panovla import ModelConfig


def _expert_layer_params(cfg: gemma.GemmaConfig, adarms_cond: int = 0) -> int:
    """Matmul weights of one layer of one expert (norm Dense layers for adaRMS included)."""
    d, f, n, k, h = cfg.width, cfg.mlp_dim, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
    attn = n * d * h + 2 * k * d * h + n * h * d
    mlp = 3 * d * f
    norms = 2 * adarms_cond * 3 * d if adarms_cond else 0
    return attn + mlp + norms


@dataclasses.dataclass(frozen=True)
class FlopCount:
    forward: float  # model FLOPs of one forward pass
    train: float  # forward + backward under the counting rules above
    detail: dict  # per-part forward FLOPs
    tokens: dict  # tokens per block: prefix, pano, action


def _image_encoder_forward(
    cfg: ModelConfig, vlm_width: int, size: tuple[int, int] | None = None
) -> tuple[float, int]:
    """(forward FLOPs of one image through the image encoder and its head, its tokens); the
    image is a local view's size unless ``size`` (rows, cols) says otherwise."""
    h, w = size or cfg.image_size
    if keypoint_encoder.is_variant(cfg.siglip_variant):
        k, c, depth, _ = keypoint_encoder.decode_variant(cfg.siglip_variant)
        hidden = keypoint_encoder.Module.hidden
        convs = 9 * (3 + 2) * c + (depth - 1) * 9 * c * c + c * k  # MACs per pixel
        soft_argmax = 3 * k  # the coordinates and the log-sum-exp per pixel
        tokens = k * (3 * hidden + hidden * vlm_width)
        return 2.0 * (h * w * (convs + soft_argmax) + tokens), k
    vit = siglip.decode_variant(cfg.siglip_variant)
    patch = vit.patch_size
    img_tokens = (h // patch) * (w // patch)
    vit_layer = 4 * vit.width * vit.width + 2 * vit.width * vit.mlp_dim
    vit_params = vit.depth * vit_layer + patch * patch * 3 * vit.width
    vit_params += vit.width * vlm_width  # head into the VLM width
    fwd = 2 * vit_params * img_tokens + vit.depth * 4 * img_tokens**2 * vit.width
    return float(fwd), img_tokens


def count(
    cfg: ModelConfig,
    *,
    num_images: int | None = None,
    prompt_tokens: int | None = None,
    frozen: tuple[str, ...] = ("lm", "pano_encoder"),
    pano_encoder_forward: float = 0.0,
) -> FlopCount:
    """Per-sample FLOPs of `cfg`. `pano_encoder_forward` comes from XLA's cost analysis of the
    encoder (convolutions are not counted here)."""
    experts = cfg.expert_configs()
    if num_images is None:
        num_images = cfg.num_prefix_images
    prompt = cfg.max_token_len if prompt_tokens is None else prompt_tokens
    per_image, img_tokens = _image_encoder_forward(cfg, experts[0].width)
    siglip_fwd = num_images * per_image
    if cfg.pano_image_size and num_images:  # (set on the image routes only: ModelConfig)
        # The panorama's image at its own size: the same token count, other pixels.
        pano_fwd, _ = _image_encoder_forward(cfg, experts[0].width, cfg.pano_image_size)
        siglip_fwd += pano_fwd - per_image
    if cfg.pano_features == "siglip":  # the local-view encoder also encodes the ERP's halves
        siglip_fwd += 2 * per_image
    t_prefix = num_images * img_tokens + prompt + int(cfg.state_token)
    t_pano = cfg.num_pano_tokens if cfg.uses_pano_expert else 0
    t_act = cfg.action_horizon

    depth = experts[0].depth
    heads_dim = experts[0].num_heads * experts[0].head_dim
    lm_fwd = 2 * depth * _expert_layer_params(experts[0]) * t_prefix
    act_fwd = 2 * depth * _expert_layer_params(experts[1], adarms_cond=experts[1].width) * t_act
    pano_fwd = 2 * depth * _expert_layer_params(experts[2]) * t_pano if t_pano else 0
    # Each block attends to itself and to every block before it.
    attn_prefix = 4 * depth * t_prefix * t_prefix * heads_dim
    attn_pano = 4 * depth * t_pano * (t_prefix + t_pano) * heads_dim
    attn_act = 4 * depth * t_act * (t_prefix + t_pano + t_act) * heads_dim
    aw = experts[1].width
    proj_fwd = 2 * t_act * (2 * cfg.action_dim * aw) + 2 * 2 * aw * aw
    adapter_fwd = 0
    if cfg.uses_pano_expert:
        adapter_fwd = 2 * t_pano * (cfg.adapter_hidden * (experts[2].width + 1))

    detail = {
        "siglip": siglip_fwd,
        "vlm_expert": lm_fwd,
        "pano_expert": pano_fwd,
        "action_expert": act_fwd,
        "attention": attn_prefix + attn_pano + attn_act,
        "projections": proj_fwd + adapter_fwd,
        "pano_encoder": pano_encoder_forward,
    }
    forward = float(sum(detail.values()))
    lm_frozen = "lm" in frozen
    enc_frozen = "pano_encoder" in frozen
    train = (
        3 * (siglip_fwd + act_fwd + pano_fwd + proj_fwd + adapter_fwd)
        + (2 if lm_frozen else 3) * (lm_fwd + attn_prefix)
        + 3 * (attn_pano + attn_act)
        + (1 if enc_frozen else 3) * pano_encoder_forward
    )
    tokens = {"prefix": t_prefix, "pano": t_pano, "action": t_act}
    return FlopCount(forward=forward, train=float(train), detail=detail, tokens=tokens)


def sample_flops(cfg: ModelConfig, num_steps: int = 10, **kw) -> float:
    """FLOPs of one KV-cached action chunk: context once, the action expert num_steps times."""
    c = count(cfg, **kw)
    d = c.detail
    experts = cfg.expert_configs()
    t_ctx = c.tokens["prefix"] + c.tokens["pano"]
    heads_dim = experts[0].num_heads * experts[0].head_dim
    t_act = c.tokens["action"]
    attn_step = 4 * experts[0].depth * t_act * (t_ctx + t_act) * heads_dim
    context = d["siglip"] + d["vlm_expert"] + d["pano_expert"] + d["pano_encoder"]
    context += d["attention"] - attn_step
    step = d["action_expert"] + attn_step + d["projections"]
    return float(context + num_steps * step)


def xla_flops(fn, *args) -> float:
    """FLOPs XLA's cost analysis reports for jit(fn)(*args) (0 when unavailable)."""
    compiled = jax.jit(fn).lower(*args).compile()
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list):
        analysis = analysis[0] if analysis else {}
    return float(np.sum([v for k, v in (analysis or {}).items() if k == "flops"]))
