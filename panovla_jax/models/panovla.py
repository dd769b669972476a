"""PanoVLA and the paper's three π0.5 baselines as configurations of one model.

The token sequence, in logical order, is up to three blocks:

  prefix  SigLIP tokens of the local views (plus, for the baselines, of a panorama image) and
          the π0.5 prompt with the discretised state; one bidirectional block (VLM expert).
  pano    PanoVLA only: panorama tokens from the panorama encoder (or SigLIP) through the token
          adapter; a new block that sees the prefix, unseen by it (panorama expert).
  suffix  the H noisy action tokens, time-conditioned through adaptive RMSNorm; a new block
          that sees everything before it (action expert).

Expert indices follow the public π0.5 parameter tree: 0 = VLM, 1 = action expert, 2 = panorama
expert. The Gemma module concatenates the present experts' tokens in expert order, so in a
single training pass the physical order is [prefix, suffix, pano]; masks and RoPE positions are
computed in logical order and permuted, which attention is indifferent to.

At inference the prefix and the panorama block are run once into the KV cache; each Euler step
of the flow runs the action expert alone against it.

Axis letters: b batch, n cameras, t tokens, d width, H action horizon, A padded action dim.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from panovla_jax import embodiment, spherical
from panovla_jax.models import gemma, keypoint_encoder, pano_encoder, siglip
from panovla_jax.models.observation import Observation, fake_observation

# The paper's five methods as presets of two orthogonal choices, which the model and the FLOP
# counter (models/flops.py) read instead of the method's name:
#   pano_route     how the panorama reaches the model: "none"; "extra_image" (resized with
#                  padding, a fourth SigLIP image of the VLM); "stacked_image" (the stacked
#                  panorama views, likewise a fourth image); "expert" (a dedicated panorama
#                  expert, the third block, fed by the token adapter)
#   pano_features  what feeds the adapter on the "expert" route: "ours" (the panorama encoder)
#                  or "siglip" (SigLIP on the ERP's two square halves); None elsewhere
METHOD_PRESETS: dict[str, tuple[str, str | None]] = {
    "pi05": ("none", None),
    "pi05_pano": ("extra_image", None),
    "pi05_stacked_pano": ("stacked_image", None),
    "panovla": ("expert", "ours"),
    "panovla_siglip": ("expert", "siglip"),
}
METHODS = tuple(METHOD_PRESETS)
# Where ModelConfig.pano_aux_dim's head reads: the panorama expert's or the action expert's
# output tokens, or the image tokens the views give before any transformer layer.
AUX_SOURCES = ("pano", "actions", "views")
# Routes that add the panorama to the VLM's images.
IMAGE_ROUTES = ("extra_image", "stacked_image")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture of one model; `method` picks which of the paper's rows it is."""

    method: str = "panovla"  # one of METHODS: a preset of pano_route and pano_features
    vlm_variant: str = "gemma_2b"  # gemma.VARIANTS name of the VLM expert
    action_expert_variant: str = "gemma_300m"  # gemma.VARIANTS name of the action expert
    pano_expert_variant: str = "pano_100m"  # gemma.VARIANTS name of the panorama expert
    # The local views' encoder: a SigLIP "<size>/<patch>", or a keypoint encoder
    # "kp<K>x<C>d<D>[-relu]" (models.keypoint_encoder: convolutions read as K keypoints, K tokens
    # per view)
    siglip_variant: str = "So400m/14"
    pano_encoder_variant: str = "base"  # pano_encoder variant (pano_features "ours" only)
    vocab_size: int = gemma.PALIGEMMA_VOCAB_SIZE  # token vocabulary of the VLM embedder
    action_dim: int = 32  # padded action/state width, as in the public π0.5
    real_action_dim: int = embodiment.ACTION_DIM  # leading dims that carry data (17)
    action_horizon: int = 32  # H: actions per predicted chunk
    max_token_len: int = 200  # prompt length L
    image_size: tuple[int, int] = (224, 224)  # SigLIP input (rows, cols)
    # The panorama's own image size on the image routes (rows, cols), encoded by the same
    # encoder in a pass of its own; None: image_size, as the paper's baselines feed it. For a
    # comparison at equal panorama pixels: a 64x128 ERP squeezed into a 56² image keeps 28x56 of
    # them, while PanoVLA's encoder reads all 64x128. "extra_image" resizes the ERP with padding
    # to it; "stacked_image" renders each of its three views at (rows, cols // 3). Needs an
    # encoder that takes any size with the same token count (a keypoint encoder).
    pano_image_size: tuple[int, int] | None = None
    pano_size: tuple[int, int] = (256, 512)  # ERP input (rows, cols = 2 * rows)
    pano_token_grid: tuple[int, int] = (8, 16)  # adapter's pooled grid: N_p = rows * cols
    adapter_hidden: int = 1024  # hidden width of the token adapter MLP
    # Each panorama token carries its cell's viewing direction (PanoTokenAdapter.directions):
    # otherwise only RoPE's 1-D token order says where a token looks, since the encoder is
    # roll-equivariant and the adapter works per token.
    pano_token_directions: bool = True
    # A learned embedding per panorama token (PanoTokenAdapter.position_embedding).
    pano_token_posemb: bool = False
    # How the adapter pools each cell (PanoTokenAdapter.pooling): "mean" or "mean_max".
    pano_token_pooling: str = "mean"
    # An auxiliary loss beside flow matching (a departure from the paper, off in its models):
    # a linear head on the panorama expert's mean output token regresses the tracked objects'
    # positions in the robot frame (the sim's privileged state, pano_aux_dim values, metres),
    # weighted by pano_aux_weight. It asks the panorama expert to put where the targets are
    # into every token. Tried when the CPU-size policy ignored the target's side; it did not
    # help there, and the 4x8 adapter grid turned out to be the cause (experiments/RESULTS.md).
    pano_aux_dim: int = 0
    pano_aux_weight: float = 0.0
    # Which expert's mean output token that head reads: "pano" (the panorama expert, as above)
    # or "actions" (the action expert's H tokens). With "actions" the loss asks the action
    # expert itself to fetch the targets' positions from the prefix through its attention, the
    # one route from the views to the actions, which the flow loss alone did not teach a VLM
    # trained from scratch (experiments/RESULTS.md, P16-P18).
    # "views": the flattened image tokens, as the probe of experiments.probe_views reads one
    # view (the local views' SigLIP tokens, and the token adapter's panorama tokens where the
    # model has a panorama expert), the one source known before the layers run; see
    # aux_state_scale.
    pano_aux_source: str = "pano"
    # With pano_aux_source "views" and > 0: the head's estimate (metres) divided by this is
    # written into the state's padding dims after its STATE_DIM real ones, where the
    # privileged-state diagnostic puts the true positions (DataConfig.privileged_scale), so the
    # policy reads its own estimate from the pixels through the state's route, the route on
    # which the privileged policies approach while image policies given the same position in
    # the action expert's tokens did not (experiments/RESULTS.md, P18-P19). The estimate
    # enters without its gradient: the head and the views learn it from the auxiliary loss
    # alone, as a probe would. 0: off (the paper's models).
    aux_state_scale: float = 0.0
    dtype: str = "bfloat16"  # compute dtype; parameters stay float32
    remat: bool = True  # rematerialise scanned layers in the backward pass
    remat_policy: str = "nothing_saveable"  # jax.checkpoint_policies name for the scanned layers
    # Attention kernels: "auto" (the measured winner where it runs: gemma.choose_attention,
    # siglip.choose_attention; the einsum on a CPU), "einsum" (the reference), "xla", "cudnn".
    attn_impl: str = "auto"  # Gemma's
    vision_attn_impl: str = "auto"  # SigLIP's ("einsum" there is flax's)
    # Sampling runs the Gemma layer stack as straight-line code instead of a loop over layers:
    # static weight slices instead of per-layer copies; training passes always loop.
    inference_unroll: bool = True
    # Sampling computes the action expert's time conditioning and adaRMS modulations of all
    # flow steps before the loop (they depend on t alone): one batched product per norm
    # instead of a matrix-vector product per layer and step.
    precompute_adarms: bool = True
    # Sampling unrolls the flow steps too (straight-line code for all of them): the weight
    # slices and casts a loop body repeats each step are shared, at the price of a compile
    # about num_steps times larger.
    flow_unroll: bool = False
    # A continuous state token (π0's design: one Dense projection of the padded state [A] at
    # the end of the prefix) beside π0.5's discretised state in the prompt. Off for the paper's
    # models: a VLM trained from scratch has no ordinal sense of the 256 state-bin tokens, so
    # CPU-size models read the state through this token (experiments/RESULTS.md), and the
    # privileged-state diagnostic feeds object poses through the state's padding dims.
    state_token: bool = False
    # π0.5's discretised state in the prompt ("..., State: {17 bins};"); False: the instruction
    # alone, as π0's prompt, for a model that reads the state continuously (state_token or
    # state_to_actions). The bins are ~70 of a CPU-size prompt's ~86 tokens, and the prefix is
    # most of that model's compute (1.75x the steps/s at batch 128 on 2 cores without them).
    prompt_state: bool = True
    # The padded state [A], projected to the action expert's width, added to every action
    # token (as π0 gives its action expert the state token in the suffix). The prefix's state
    # token reaches the action expert only through the VLM's attention, one key/value head of
    # head_dim per layer (16 wide at the CPU size): too narrow a channel for the precision a
    # closed-loop approach needs (experiments/RESULTS.md). Off for the paper's models.
    state_to_actions: bool = False
    # Weight of the base's three dims (embodiment.ACTION.base) in the flow loss, the rest 1.
    # Of the 17 dims the base's are 3, yet a closed-loop stop off by centimetres decides the
    # grasp (experiments/RESULTS.md). The paper's models: 1.
    base_loss_weight: float = 1.0

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; known: {', '.join(METHODS)}")
        if self.pano_size[1] != 2 * self.pano_size[0]:
            raise ValueError(f"pano_size must be (H, 2H), got {self.pano_size}")
        if self.pano_token_pooling not in pano_encoder.POOLINGS:
            raise ValueError(
                f"pano_token_pooling must be one of {pano_encoder.POOLINGS}, "
                f"got {self.pano_token_pooling!r}"
            )
        if self.pano_aux_dim < 0 or self.pano_aux_weight < 0:
            raise ValueError(
                f"pano_aux_dim {self.pano_aux_dim} and pano_aux_weight {self.pano_aux_weight} "
                "must be >= 0"
            )
        if self.pano_aux_source not in AUX_SOURCES:
            raise ValueError(
                f"pano_aux_source must be one of {AUX_SOURCES}, got {self.pano_aux_source!r}"
            )
        if self.pano_aux_dim and self.pano_aux_source == "pano" and not self.uses_pano_expert:
            raise ValueError(
                f"pano_aux_dim with pano_aux_source 'pano' needs a panorama expert; "
                f"{self.method} has none"
            )
        if self.aux_state_scale:
            if not (math.isfinite(self.aux_state_scale) and self.aux_state_scale > 0):
                raise ValueError(f"aux_state_scale must be >= 0, got {self.aux_state_scale}")
            if self.pano_aux_source != "views" or not self.pano_aux_dim:
                raise ValueError(
                    "aux_state_scale needs pano_aux_source 'views' and pano_aux_dim > 0, got "
                    f"{self.pano_aux_source!r} and {self.pano_aux_dim}"
                )
            if not (self.state_token or self.state_to_actions):
                raise ValueError("aux_state_scale needs state_token or state_to_actions to read it")
            if embodiment.STATE_DIM + self.pano_aux_dim > self.action_dim:
                raise ValueError(
                    f"pano_aux_dim {self.pano_aux_dim} does not fit the state's padding "
                    f"({self.action_dim} - {embodiment.STATE_DIM})"
                )
        if not (self.prompt_state or self.state_token or self.state_to_actions):
            raise ValueError(
                "prompt_state=False needs state_token or state_to_actions: otherwise the model "
                "never sees the state"
            )
        if not (math.isfinite(self.base_loss_weight) and self.base_loss_weight > 0):
            raise ValueError(f"base_loss_weight must be > 0, got {self.base_loss_weight}")
        if self.pano_image_size is not None:
            if self.pano_route not in IMAGE_ROUTES:
                raise ValueError(
                    f"pano_image_size is for the image routes {IMAGE_ROUTES}; {self.method} "
                    f"takes the panorama by {self.pano_route!r}"
                )
            if len(self.pano_image_size) != 2 or min(self.pano_image_size) < 1:
                raise ValueError(
                    f"pano_image_size must be (rows, cols) >= 1, got {self.pano_image_size}"
                )
            if self.pano_route == "stacked_image" and self.pano_image_size[1] < 3:
                raise ValueError(
                    f"pano_image_size {self.pano_image_size}: the stacked views need cols >= 3"
                )
            if tuple(self.pano_image_size) != tuple(self.image_size) and not (
                keypoint_encoder.is_variant(self.siglip_variant)
            ):
                raise ValueError(
                    f"pano_image_size {self.pano_image_size} differs from image_size "
                    f"{self.image_size}: SigLIP {self.siglip_variant!r} has a position embedding "
                    "of one size; use a keypoint encoder (siglip_variant 'kp...')"
                )
        if not 0 < self.real_action_dim <= self.action_dim:
            raise ValueError(
                f"real_action_dim {self.real_action_dim} must be in 1..action_dim "
                f"({self.action_dim})"
            )

    @property
    def pano_route(self) -> str:
        """How the panorama reaches the model (see METHOD_PRESETS)."""
        return METHOD_PRESETS[self.method][0]

    @property
    def pano_features(self) -> str | None:
        """What feeds the panorama expert: "ours", "siglip", or None without one."""
        return METHOD_PRESETS[self.method][1]

    @property
    def uses_pano_expert(self) -> bool:
        return self.pano_route == "expert"

    @property
    def num_prefix_images(self) -> int:
        """Images SigLIP encodes for the VLM: the local views, plus the panorama on an image
        route."""
        return len(embodiment.LOCAL_CAMERAS) + (self.pano_route in IMAGE_ROUTES)

    @property
    def num_pano_tokens(self) -> int:
        return self.pano_token_grid[0] * self.pano_token_grid[1]

    def expert_configs(self) -> list[gemma.GemmaConfig]:
        """Expert configs in parameter order: VLM, action, [panorama]."""
        experts = [
            gemma.get_config(self.vlm_variant),
            gemma.get_config(self.action_expert_variant),
        ]
        if self.uses_pano_expert:
            experts.append(gemma.get_config(self.pano_expert_variant))
        return experts

    def fake_observation(self, batch_size: int, rng: jax.Array | None = None) -> Observation:
        return fake_observation(
            batch_size,
            image_size=self.image_size,
            pano_size=self.pano_size,
            action_dim=self.action_dim,
            max_token_len=self.max_token_len,
            vocab_size=self.vocab_size,
            rng=rng,
        )

    def fake_actions(self, batch_size: int, rng: jax.Array | None = None) -> jax.Array:
        rng = jax.random.key(1) if rng is None else rng
        shape = (batch_size, self.action_horizon, self.action_dim)
        return jax.random.uniform(rng, shape, minval=-1.0, maxval=1.0)


def resize_with_pad(images: jax.Array, out_h: int, out_w: int) -> jax.Array:
    """[b, v, w, c] → [b, out_h, out_w, c], aspect kept, padded with -1 (black in [-1, 1])."""
    b, h, w, c = images.shape
    scale = min(out_h / h, out_w / w)
    new_h, new_w = max(1, round(h * scale)), max(1, round(w * scale))
    resized = jax.image.resize(images, (b, new_h, new_w, c), method="bilinear")
    top, left = (out_h - new_h) // 2, (out_w - new_w) // 2
    return jnp.pad(
        resized,
        ((0, 0), (top, out_h - new_h - top), (left, out_w - new_w - left), (0, 0)),
        constant_values=-1.0,
    )


def posemb_sincos(t: jax.Array, width: int, min_period: float, max_period: float) -> jax.Array:
    """Sine-cosine embedding of flow time t [b] → [b, width]."""
    fraction = jnp.linspace(0.0, 1.0, width // 2)
    period = min_period * (max_period / min_period) ** fraction
    angle = t[:, None].astype(jnp.float32) / period[None, :] * 2 * math.pi
    return jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


class PaliGemma(nn.Module):
    """The VLM side, named as in the public tree: `llm` (all experts) and `img` (SigLIP)."""

    config: ModelConfig
    unroll_layers: bool = False  # Gemma layers as straight-line code (same parameters)

    def setup(self):
        cfg = self.config
        experts = cfg.expert_configs()
        self.llm = gemma.Module(
            configs=experts,
            adarms=[False, True] + [False] * (len(experts) - 2),
            vocab_size=cfg.vocab_size,
            embed_dtype=cfg.dtype,
            remat=cfg.remat,
            remat_policy=cfg.remat_policy,
            attn_impl=cfg.attn_impl,
            scan_unroll=experts[0].depth if self.unroll_layers else 1,
        )
        if keypoint_encoder.is_variant(cfg.siglip_variant):
            self.img = keypoint_encoder.Module(variant=cfg.siglip_variant, width=experts[0].width)
        else:
            self.img = siglip.Module(
                variant=cfg.siglip_variant,
                num_classes=experts[0].width,
                dtype_mm=cfg.dtype,
                attn_impl=cfg.vision_attn_impl,
            )


class PanoVLA(nn.Module):
    """All five methods; the config's pano_route and pano_features decide which blocks exist
    and what feeds them."""

    config: ModelConfig
    unroll_layers: bool = False  # see PaliGemma

    def setup(self):
        cfg = self.config
        experts = cfg.expert_configs()
        action_width = experts[1].width
        self.PaliGemma = PaliGemma(cfg, self.unroll_layers)
        self.action_in_proj = nn.Dense(action_width)
        self.action_out_proj = nn.Dense(cfg.action_dim)
        self.time_mlp_in = nn.Dense(action_width)
        self.time_mlp_out = nn.Dense(action_width)
        if cfg.state_token:
            self.state_proj = nn.Dense(experts[0].width)
        if cfg.state_to_actions:
            self.state_action_proj = nn.Dense(action_width)
        if cfg.pano_features == "ours":
            self.pano_encoder = pano_encoder.PanoEncoder(
                pano_encoder.get_config(cfg.pano_encoder_variant)
            )
        if cfg.uses_pano_expert:
            self.pano_adapter = pano_encoder.PanoTokenAdapter(
                grid=cfg.pano_token_grid,
                width=experts[2].width,
                hidden=cfg.adapter_hidden,
                directions=cfg.pano_token_directions,
                position_embedding=cfg.pano_token_posemb,
                pooling=cfg.pano_token_pooling,
            )
        if cfg.pano_aux_dim:
            self.pano_aux_head = nn.Dense(cfg.pano_aux_dim)

    # ----------------------------------------------------------------- blocks
    def _siglip(self, images: jax.Array) -> jax.Array:
        """[b, n, v, w, 3] → [b, n, t, d] SigLIP tokens of n images each."""
        b, n = images.shape[:2]
        tokens, _ = self.PaliGemma.img(images.reshape(b * n, *images.shape[2:]))
        return tokens.reshape(b, n, *tokens.shape[1:])

    def _view_detection_tokens(self, detections: jax.Array) -> jax.Array:
        """[b, n, K, 3] cached keypoint detections → [b, n, K, d]: the tokens ``_siglip`` makes
        of the images they were detected in."""
        b, n = detections.shape[:2]
        tokens, _ = self.PaliGemma.img(None, detections=detections.reshape(b * n, -1, 3))
        return tokens.reshape(b, n, *tokens.shape[1:])

    def _prefix_images(self, obs: Observation) -> list[tuple[jax.Array, jax.Array]]:
        """Images the VLM sees and their masks, in groups of one size: [([b, n, v, w, 3],
        [b, n]), ...]; the local views, and the panorama image (with them where it has their
        size, else in a group of its own at pano_image_size). With ``view_detections`` the
        local views are not among them (embed_views reads the detections)."""
        cfg = self.config
        cached = obs.view_detections is not None
        images = [] if cached else [obs.images[c] for c in embodiment.LOCAL_CAMERAS]
        masks = [] if cached else [obs.image_masks[c] for c in embodiment.LOCAL_CAMERAS]
        groups = []
        if cfg.pano_route in IMAGE_ROUTES:
            out_h, out_w = cfg.pano_image_size or cfg.image_size
            if cfg.pano_route == "extra_image":
                pano = resize_with_pad(obs.pano, out_h, out_w)
            else:
                # Views at the image's size keep the baseline's layout (three square views in
                # one square image); with a size of its own each view is a third of its width.
                view_h, view_w = (out_h, out_w // 3) if cfg.pano_image_size else (out_h, out_w)
                stacked = jax.vmap(lambda e: spherical.stacked_pano(e, view_h, view_w, xp=jnp))(
                    obs.pano
                )
                pano = resize_with_pad(stacked, out_h, out_w)
            if (out_h, out_w) == tuple(cfg.image_size) and images:
                images.append(pano)
                masks.append(obs.pano_mask)
            else:
                groups.append((pano[:, None], obs.pano_mask[:, None]))
        if not images:
            return groups
        return [(jnp.stack(images, axis=1), jnp.stack(masks, axis=1)), *groups]

    def embed_views(self, obs: Observation):
        """→ the VLM's image tokens [b, n·t_img, d_vlm] and their mask [b, n·t_img]."""
        tokens, masks = [], []
        if obs.view_detections is not None:  # the local views, in LOCAL_CAMERAS order
            img_tokens = self._view_detection_tokens(obs.view_detections)  # [b, n, t_img, d]
            b, n, t_img, d = img_tokens.shape
            tokens.append(img_tokens.reshape(b, n * t_img, d))
            view_masks = jnp.stack([obs.image_masks[c] for c in embodiment.LOCAL_CAMERAS], 1)
            masks.append(jnp.repeat(view_masks, t_img, axis=1))
        for images, image_masks in self._prefix_images(obs):
            img_tokens = self._siglip(images)  # [b, n, t_img, d]
            b, n, t_img, d = img_tokens.shape
            tokens.append(img_tokens.reshape(b, n * t_img, d))
            masks.append(jnp.repeat(image_masks, t_img, axis=1))
        return jnp.concatenate(tokens, axis=1), jnp.concatenate(masks, axis=1)

    def embed_context(self, obs: Observation):
        """Everything the action expert reads, embedded: (prefix, pano, state, estimate):
        prefix = embed_prefix's triple; pano = embed_pano's triple or None without a panorama
        expert; state [b, A] the padded state the state routes read (with aux_state_scale the
        views' estimate in its padding dims); estimate [b, pano_aux_dim] the "views" head's
        reading, or None with another source."""
        cfg = self.config
        views = self.embed_views(obs)
        pano = self.embed_pano(obs) if cfg.uses_pano_expert else None
        state, estimate = obs.state, None
        if cfg.pano_aux_dim and cfg.pano_aux_source == "views":
            flat = [views[0].reshape(views[0].shape[0], -1)]
            if pano is not None:
                flat.append(pano[0].reshape(pano[0].shape[0], -1))
            estimate = self.pano_aux_head(jnp.concatenate(flat, axis=1).astype(jnp.float32))
            if cfg.aux_state_scale:
                dims = slice(embodiment.STATE_DIM, embodiment.STATE_DIM + cfg.pano_aux_dim)
                written = jax.lax.stop_gradient(estimate) / cfg.aux_state_scale
                state = state.at[:, dims].set(written.astype(state.dtype))
        return self.embed_prefix(obs, views, state), pano, state, estimate

    def embed_prefix(self, obs: Observation, views, state: jax.Array):
        """→ tokens [b, t, d_vlm], input_mask [b, t], ar_mask [t]. views: embed_views' pair;
        state [b, A] for the state token (embed_context's)."""
        img_tokens, img_mask = views
        b = img_tokens.shape[0]
        txt_tokens = self.PaliGemma.llm.embed(obs.tokenized_prompt)
        parts = [img_tokens.astype(txt_tokens.dtype), txt_tokens]
        masks = [img_mask, obs.tokenized_prompt_mask]
        if self.config.state_token:
            parts.append(self.state_proj(state)[:, None, :].astype(txt_tokens.dtype))
            masks.append(jnp.ones((b, 1), bool))
        tokens = jnp.concatenate(parts, axis=1)
        input_mask = jnp.concatenate(masks, axis=1)
        ar_mask = jnp.zeros((tokens.shape[1],), bool)
        return tokens, input_mask, ar_mask

    def embed_pano(self, obs: Observation):
        """→ tokens [b, N_p, d_pano], input_mask [b, N_p], ar_mask [N_p] (PanoVLA only)."""
        cfg = self.config
        if obs.pano_cells is not None:  # the frozen encoder's cells, pooled (a feature cache)
            tokens = self.pano_adapter(None, pooled=obs.pano_cells)
            n = tokens.shape[1]
            input_mask = jnp.broadcast_to(obs.pano_mask[:, None], (tokens.shape[0], n))
            return tokens, input_mask, jnp.arange(n) == 0
        if cfg.pano_features == "ours":
            features, _ = self.pano_encoder(obs.pano)  # [b, hf, wf, c]
        else:
            # SigLIP as the panorama encoder: the ERP's two square halves side by side.
            p = obs.pano.shape[1]
            halves = jnp.stack([obs.pano[:, :, :p], obs.pano[:, :, p:]], axis=1)
            b = halves.shape[0]
            halves = jax.image.resize(halves, (b, 2, *cfg.image_size, 3), method="bilinear")
            tokens = self._siglip(halves)  # [b, 2, t, d]
            g = int(round(math.sqrt(tokens.shape[2])))
            grid = tokens.reshape(b, 2, g, g, -1)
            features = jnp.concatenate([grid[:, 0], grid[:, 1]], axis=2)  # [b, g, 2g, d]
        tokens = self.pano_adapter(features)
        n = tokens.shape[1]
        input_mask = jnp.broadcast_to(obs.pano_mask[:, None], (tokens.shape[0], n))
        ar_mask = jnp.arange(n) == 0
        return tokens, input_mask, ar_mask

    def embed_suffix_tokens(self, noisy_actions: jax.Array, state: jax.Array | None = None):
        """x_t [b, H, A] (and the padded state [b, A] with ``state_to_actions``) → tokens
        [b, H, d_act], input_mask [b, H], ar_mask [H]."""
        tokens = self.action_in_proj(noisy_actions)
        if self.config.state_to_actions:
            if state is None:
                raise ValueError("a model with state_to_actions needs the state in its suffix")
            tokens = tokens + self.state_action_proj(state)[:, None, :]
        b, h = noisy_actions.shape[:2]
        return tokens, jnp.ones((b, h), bool), jnp.arange(h) == 0

    def embed_suffix(self, noisy_actions: jax.Array, time: jax.Array, state=None):
        """x_t [b, H, A], t [b], state [b, A] or None → tokens [b, H, d_act], input_mask,
        ar_mask [H], cond [b, d_act]."""
        tokens, input_mask, ar_mask = self.embed_suffix_tokens(noisy_actions, state)
        return tokens, input_mask, ar_mask, self.time_condition(time)

    def time_condition(self, time: jax.Array) -> jax.Array:
        """Flow times [n] → the action expert's adaRMS condition [n, d_act]."""
        width = self.config.expert_configs()[1].width
        cond = posemb_sincos(time, width, min_period=4e-3, max_period=4.0)
        cond = nn.swish(self.time_mlp_in(cond))
        return nn.swish(self.time_mlp_out(cond))

    def llm(self, embedded, positions, mask, adarms_cond, kv_cache=None, modulations=None):
        return self.PaliGemma.llm(
            embedded,
            positions,
            mask,
            adarms_cond=adarms_cond,
            kv_cache=kv_cache,
            modulations=modulations,
        )

    def project_actions(self, suffix_out: jax.Array) -> jax.Array:
        """[b, H, d_act] → predicted velocity [b, H, A] in float32."""
        return self.action_out_proj(suffix_out.astype(jnp.float32))

    # ---------------------------------------------------------- full forward
    def __call__(
        self,
        obs: Observation,
        noisy_actions: jax.Array,
        time: jax.Array,
        return_pano_aux: bool = False,
    ):
        """One pass over every block (training): predicted velocity [b, H, A]; with
        ``return_pano_aux`` (a model with ``pano_aux_dim``) also the auxiliary head's
        prediction [b, pano_aux_dim] from the mean output token of the expert
        ``pano_aux_source`` names."""
        dtype = jnp.dtype(self.config.dtype)
        (prefix, prefix_mask, prefix_ar), pano, state, estimate = self.embed_context(obs)
        suffix, suffix_mask, suffix_ar, cond = self.embed_suffix(noisy_actions, time, state)
        blocks = [(prefix, prefix_mask, prefix_ar)]
        if pano is not None:
            blocks.append(pano)
        blocks.append((suffix, suffix_mask, suffix_ar))
        input_mask = jnp.concatenate([m for _, m, _ in blocks], axis=1)
        ar_mask = jnp.concatenate([a for _, _, a in blocks], axis=0)
        mask = gemma.make_attn_mask(input_mask, ar_mask)  # [b, T, T], logical order
        positions = gemma.positions_from_mask(input_mask)  # [b, T]

        # Permute logical [prefix, (pano), suffix] into expert order [prefix, suffix, (pano)].
        lengths = [blk[0].shape[1] for blk in blocks]
        starts = [sum(lengths[:i]) for i in range(len(lengths))]
        ranges = [jnp.arange(s, s + n) for s, n in zip(starts, lengths)]
        expert_order = [ranges[0], ranges[-1]] + ([ranges[1]] if len(blocks) == 3 else [])
        perm = jnp.concatenate(expert_order)
        mask = mask[:, perm][:, :, perm]
        positions = positions[:, perm]

        embedded = [prefix.astype(dtype), suffix.astype(dtype)]
        conds = [None, cond]
        if len(blocks) == 3:
            embedded.append(blocks[1][0].astype(dtype))
            conds.append(None)
        outputs, _ = self.llm(embedded, positions, mask, conds)
        velocity = self.project_actions(outputs[1])
        if not return_pano_aux:
            return velocity
        if estimate is not None:
            return velocity, estimate
        read = outputs[2] if self.config.pano_aux_source == "pano" else outputs[1]
        mean = read.astype(jnp.float32).mean(axis=1)  # [b, d_pano or d_act]
        return velocity, self.pano_aux_head(mean)


@dataclasses.dataclass(frozen=True)
class PanoVLAModel:
    """Functional interface over the Linen module: init, compute_loss, sample_actions."""

    config: ModelConfig

    @property
    def module(self) -> PanoVLA:
        return PanoVLA(self.config)

    @property
    def inference_module(self) -> PanoVLA:
        """The module the KV-cached sampler runs: the same parameters, layers unrolled when
        `config.inference_unroll`, and under ``attn_impl="auto"`` the einsum in Gemma.

        Gemma's "auto" gives cuDNN to every whole pass, the sampler's prefix fill included; at
        batch 1 that fill was slower with it: the chunk took 32.90 ms against 31.19 ms with the
        einsum (H200, round 5 of BENCHMARKS.md), while training gained 8.6%. A named kernel is
        kept, so ``attn_impl=cudnn`` still times cuDNN in sampling.
        """
        cfg = self.config
        if cfg.attn_impl == "auto":
            cfg = dataclasses.replace(cfg, attn_impl="einsum")
        return PanoVLA(cfg, unroll_layers=cfg.inference_unroll)

    def init(self, rng: jax.Array, batch_size: int = 1) -> dict:
        """Fresh float32 parameters (every block of the method)."""
        obs = self.config.fake_observation(batch_size)
        actions = self.config.fake_actions(batch_size)
        time = jnp.full((batch_size,), 0.5)
        aux = bool(self.config.pano_aux_dim)  # the head's parameters exist only if it runs
        # Jitted: flax's init runs the whole forward pass, which op by op takes 2-3x as long
        # as compiling it once (tiny models on a CPU); inside another jit it is inlined.
        init = jax.jit(lambda r, o, a, t: self.module.init(r, o, a, t, return_pano_aux=aux))
        return init(rng, obs, actions, time)["params"]

    def param_shapes(self) -> dict:
        """Parameter shapes without allocating (jax.ShapeDtypeStruct leaves)."""
        return jax.eval_shape(lambda r: self.init(r), jax.random.key(0))

    def cacheable_features(self) -> dict[str, str]:
        """What of an observation a feature cache can hold for this model, by Observation field:
        "view_detections" with a keypoint local-view encoder, "pano_cells" with the panorama
        expert on the panorama encoder ("ours"); each is valid only while the parameters it is
        computed from (:meth:`feature_param_prefixes`) stay frozen."""
        cfg = self.config
        out = {}
        if keypoint_encoder.is_variant(cfg.siglip_variant):
            out["view_detections"] = "the keypoint encoder's detections of the local views"
        if cfg.uses_pano_expert and cfg.pano_features == "ours":
            out["pano_cells"] = "the panorama encoder's features, pooled by the token adapter"
        return out

    @staticmethod
    def feature_param_prefixes(field: str) -> tuple[str, ...]:
        """'/'-joined parameter paths (prefixes) a cached ``field`` is a function of."""
        if field == "view_detections":
            body = "PaliGemma/img/"
            return tuple(body + n for n in ("conv_", "keypoint_maps/", "log_temperature"))
        if field == "pano_cells":
            return ("pano_encoder/",)
        raise KeyError(f"no cacheable field {field!r}; known: view_detections, pano_cells")

    def frozen_features(self, params: dict, observation: Observation, fields) -> dict:
        """The cacheable ``fields`` (:meth:`cacheable_features`) of a pixel observation:
        "view_detections" [b, n_cam, K, 3] (LOCAL_CAMERAS order), "pano_cells" [b, gh, gw, c].
        Fed back as the observation's fields they give the same tokens as the pixels."""
        known = self.cacheable_features()
        unknown = [f for f in fields if f not in known]
        if unknown:
            raise ValueError(
                f"{self.config.method} ({self.config.siglip_variant}) cannot cache {unknown}; "
                f"it can cache {sorted(known) or 'nothing'}"
            )

        def run(mdl: PanoVLA):
            out = {}
            if "view_detections" in fields:
                views = jnp.stack([observation.images[c] for c in embodiment.LOCAL_CAMERAS], 1)
                b, n = views.shape[:2]
                _, inter = mdl.PaliGemma.img(views.reshape(b * n, *views.shape[2:]))
                out["view_detections"] = inter["detections"].reshape(b, n, -1, 3)
            if "pano_cells" in fields:
                features, _ = mdl.pano_encoder(observation.pano)
                out["pano_cells"] = mdl.pano_adapter.pool(features)
            return out

        return nn.apply(run, self.module)({"params": params})

    def compute_loss(
        self,
        params: dict,
        rng: jax.Array,
        observation: Observation,
        actions: jax.Array,
        action_mask: jax.Array | None = None,
        pano_target: jax.Array | None = None,
    ) -> jax.Array:
        """Conditional flow-matching loss (scalar), padded dims and steps masked out.

        actions: [b, H, A] normalised, zero-padded; action_mask: [b, H] chunk validity.
        t ~ Beta(1.5, 1)·0.999 + 0.001, x_t = t·noise + (1 − t)·actions, u = noise − actions.
        pano_target [b, pano_aux_dim]: with ``pano_aux_dim`` the loss adds pano_aux_weight
        times the auxiliary head's mean squared error (see ModelConfig.pano_aux_dim).
        """
        cfg = self.config
        noise_rng, time_rng = jax.random.split(rng)
        b = actions.shape[0]
        noise = jax.random.normal(noise_rng, actions.shape)
        time = jax.random.beta(time_rng, 1.5, 1.0, (b,)) * 0.999 + 0.001
        t = time[:, None, None]
        x_t = t * noise + (1.0 - t) * actions
        u_t = noise - actions
        if cfg.pano_aux_dim:
            if pano_target is None or pano_target.shape != (b, cfg.pano_aux_dim):
                got = None if pano_target is None else tuple(pano_target.shape)
                raise ValueError(f"pano_aux_dim {cfg.pano_aux_dim} needs pano_target [{b}, "
                                 f"{cfg.pano_aux_dim}], got {got}")  # fmt: skip
            v_t, aux = self.module.apply(
                {"params": params}, observation, x_t, time, return_pano_aux=True
            )
            aux_loss = jnp.mean(jnp.square(aux - pano_target.astype(jnp.float32)))
        else:
            v_t = self.module.apply({"params": params}, observation, x_t, time)
            aux_loss = 0.0
        dim_mask = jnp.arange(cfg.action_dim) < cfg.real_action_dim  # [A]
        step_mask = jnp.ones(actions.shape[:2], bool) if action_mask is None else action_mask
        mask = (step_mask[:, :, None] & dim_mask[None, None, :]).astype(jnp.float32)
        weight = jnp.ones((cfg.action_dim,), jnp.float32)
        if cfg.base_loss_weight != 1.0:
            weight = weight.at[embodiment.ACTION.base].set(cfg.base_loss_weight)
        sq = jnp.square(v_t - u_t) * mask * weight
        # Normalised by the unweighted count, so that a weight of 1 is the plain mean.
        flow_loss = jnp.sum(sq) / jnp.maximum(jnp.sum(mask), 1.0)
        return flow_loss + cfg.pano_aux_weight * aux_loss

    def auxiliary_prediction(self, params: dict, rng: jax.Array, observation: Observation):
        """The auxiliary position head's reading [b, pano_aux_dim] (a model with
        ``pano_aux_dim``), at flow time 1: the noisy chunk is pure noise, as at the sampler's
        first step (a head on the panorama expert does not read it at all)."""
        cfg = self.config
        if not cfg.pano_aux_dim:
            raise ValueError("this model has no auxiliary head (pano_aux_dim is 0)")
        b = observation.state.shape[0]
        noise = jax.random.normal(rng, (b, cfg.action_horizon, cfg.action_dim))
        _, aux = self.module.apply(
            {"params": params}, observation, noise, jnp.ones((b,)), return_pano_aux=True
        )
        return aux

    def encode_context(self, params: dict, observation: Observation):
        """Prefix (and panorama block) into the KV cache: (kv_cache, context_mask [b, s],
        state [b, A]), the state the action expert reads (the observation's, with
        aux_state_scale the views' estimate in its padding dims)."""
        module = self.inference_module
        variables = {"params": params}
        dtype = jnp.dtype(self.config.dtype)

        def run(mdl: PanoVLA):
            (prefix, prefix_mask, prefix_ar), pano_block, state, _ = mdl.embed_context(observation)
            mask = gemma.make_attn_mask(prefix_mask, prefix_ar)
            positions = gemma.positions_from_mask(prefix_mask)
            experts = [prefix.astype(dtype), None] + [None] * self.config.uses_pano_expert
            _, cache = mdl.llm(experts, positions, mask, [None] * len(experts))
            context_mask = prefix_mask
            if pano_block is not None:
                pano, pano_mask, pano_ar = pano_block
                both_mask = jnp.concatenate([prefix_mask, pano_mask], axis=1)
                both_ar = jnp.concatenate([prefix_ar, pano_ar], axis=0)
                n = pano.shape[1]
                mask = gemma.make_attn_mask(both_mask, both_ar)[:, -n:, :]
                positions = gemma.positions_from_mask(both_mask)[:, -n:]
                _, cache = mdl.llm(
                    [None, None, pano.astype(dtype)], positions, mask, [None] * 3, cache
                )
                context_mask = both_mask
            return cache, context_mask, state

        return nn.apply(run, module)(variables)

    def flow_modulations(self, params: dict, times: jax.Array, batch_size: int):
        """The action expert's adaRMS modulations at flow times [n] for a batch of b:
        {"pre_attention_norm": [l, n, b, m], "pre_ffw_norm": [l, n, b, m],
        "final_norm": [n, b, m]} (gemma.Module.modulations)."""

        def run(mdl: PanoVLA):
            cond = mdl.time_condition(jnp.repeat(times, batch_size))  # [n * b, d_act]
            cond = cond.reshape(times.shape[0], batch_size, -1)
            return mdl.PaliGemma.llm.modulations(1, cond)

        return nn.apply(run, self.inference_module)({"params": params})

    def denoise_step(self, params, kv_cache, context_mask, x_t, time, modulations=None, state=None):
        """Velocity [b, H, A] at x_t, t [b], running the action expert alone on the cache.

        modulations: the action expert's modulations at this t ([l, b, m] per layer norm,
        [b, m] final; a step of `flow_modulations`), or None to compute them from t here.
        state: the observation's padded state [b, A] (read only with ``state_to_actions``).
        """
        dtype = jnp.dtype(self.config.dtype)
        n_experts = 2 + self.config.uses_pano_expert

        def run(mdl: PanoVLA):
            if modulations is None:
                suffix, suffix_mask, suffix_ar, cond = mdl.embed_suffix(x_t, time, state)
            else:  # the condition is folded into the modulations
                suffix, suffix_mask, suffix_ar = mdl.embed_suffix_tokens(x_t, state)
                cond = None
            h = suffix.shape[1]
            # Suffix tokens see every real context token and their own block.
            full_mask = jnp.concatenate([context_mask, suffix_mask], axis=1)
            full_ar = jnp.concatenate(
                [jnp.zeros((context_mask.shape[1],), bool), suffix_ar], axis=0
            )
            mask = gemma.make_attn_mask(full_mask, full_ar)[:, -h:, :]
            positions = gemma.positions_from_mask(full_mask)[:, -h:]
            experts = [None, suffix.astype(dtype)] + [None] * (n_experts - 2)
            conds = [None, cond] + [None] * (n_experts - 2)
            mods = [None, modulations] + [None] * (n_experts - 2)
            outputs, _ = mdl.llm(experts, positions, mask, conds, kv_cache, mods)
            return mdl.project_actions(outputs[1])

        return nn.apply(run, self.inference_module)({"params": params})

    def sample_actions(
        self,
        params: dict,
        rng: jax.Array,
        observation: Observation,
        num_steps: int = 10,
        noise_scale: float = 1.0,
    ) -> jax.Array:
        """Euler integration of the flow from noise at t = 1 to actions at t = 0: [b, H, A].

        noise_scale multiplies the starting noise (a sampling temperature): 1 samples the
        learned distribution, 0 integrates from its centre, one deterministic chunk per
        observation (on Move Pen it did not make policies more precise: RESULTS.md).
        """
        cfg = self.config
        b = observation.batch_size
        kv_cache, context_mask, state = self.encode_context(params, observation)
        x = noise_scale * jax.random.normal(rng, (b, cfg.action_horizon, cfg.action_dim))
        dt = -1.0 / num_steps
        mods = None
        if cfg.precompute_adarms:
            mods = self.flow_modulations(params, 1.0 + jnp.arange(num_steps) * dt, b)

        def body(i, x):
            time = jnp.full((b,), 1.0 + i * dt)
            step_mods = None
            if mods is not None:
                step_mods = {k: (m[i] if k == "final_norm" else m[:, i]) for k, m in mods.items()}
            v = self.denoise_step(params, kv_cache, context_mask, x, time, step_mods, state)
            return x + dt * self._pin_padding(v, x, time)

        return jax.lax.fori_loop(0, num_steps, body, x, unroll=num_steps if cfg.flow_unroll else 1)

    def sample_actions_uncached(
        self, params: dict, rng: jax.Array, observation: Observation, num_steps: int = 10
    ) -> jax.Array:
        """Reference sampler recomputing the whole sequence at every step (tests only)."""
        cfg = self.config
        b = observation.batch_size
        x = jax.random.normal(rng, (b, cfg.action_horizon, cfg.action_dim))
        dt = -1.0 / num_steps
        for i in range(num_steps):
            time = jnp.full((b,), 1.0 + i * dt)
            v = self.module.apply({"params": params}, observation, x, time)
            x = x + dt * self._pin_padding(v, x, time)
        return x

    def _pin_padding(self, v: jax.Array, x: jax.Array, time: jax.Array) -> jax.Array:
        """Velocity with padded dims replaced by their exact flow (actions there are 0).

        The loss never supervises padded dims, so the network's velocity there is arbitrary;
        integrating it would feed off-distribution inputs back into the model. With zero
        targets x_t = t·noise, whose velocity is x_t / t: the padded dims then follow the
        training distribution exactly.
        """
        dim_mask = jnp.arange(self.config.action_dim) < self.config.real_action_dim
        return jnp.where(dim_mask, v, x / time[:, None, None])
