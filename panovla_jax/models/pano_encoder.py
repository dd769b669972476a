"""Panorama encoder E_p (a stand-in for MTPano) and the token adapter A_ψ (paper §IV).

The encoder takes an ERP panorama, appends spherical geometry channels, runs a multi-stage
ConvNeXt-style backbone whose every spatial convolution pads circularly in longitude, and feeds
two small decoders: a segmentation branch and a depth branch. The intermediate features of both
branches, concatenated along channels, are the dense panoramic representation; the adapter
pools it to a fixed grid (a constant number of tokens whatever the panorama resolution) and maps
each cell into the panorama expert's width with a two-layer MLP.

With ``absolute_azimuth=False`` nothing in the network depends on absolute longitude, so rolling
the ERP by a multiple of the total stride rolls every dense output by the same angle. With
``absolute_azimuth=True`` sin/cos longitude channels tell it where "forward" is.

Einsum axis letters: b batch, h/w feature rows/columns, i/j pooled grid rows/columns,
c channels.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from panovla_jax import spherical

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
_LATITUDE_PADDINGS = ("replicate", "zero")


@dataclasses.dataclass(frozen=True)
class PanoEncoderConfig:
    """Architecture of the panorama encoder."""

    widths: tuple[int, ...] = (64, 128, 256, 384)  # channels of each backbone stage
    depths: tuple[int, ...] = (2, 2, 6, 2)  # ConvNeXt blocks per stage
    strides: tuple[int, ...] = (4, 2, 2, 2)  # downsampling at the start of each stage
    block_kernel: int = 7  # depthwise kernel size of the blocks (odd)
    mlp_ratio: int = 4  # hidden width of a block's pointwise MLP, as a multiple of its width
    decoder_width: int = 128  # channels of each branch's intermediate features
    decoder_convs: int = 2  # 3x3 conv + norm + gelu layers in each branch after the fusion
    output_stride: int = 8  # stride of the dense outputs; one of the stages' cumulative strides
    # Segmentation classes of the pretraining labels: at least the simulator's 14
    # (sim.scene.SEG_CLASSES); the loss ignores a label past them, so pretrain_pano refuses one.
    seg_classes: int = 16
    absolute_azimuth: bool = False  # add sin/cos longitude channels (breaks roll equivariance)
    latitude_padding: str = "replicate"  # padding beyond the poles: "replicate" or "zero"
    dtype: str = "float32"  # computation dtype ("float32" or "bfloat16"); params stay float32

    def __post_init__(self):
        n = len(self.widths)
        if n == 0 or len(self.depths) != n or len(self.strides) != n:
            raise ValueError(
                "PanoEncoderConfig: widths, depths and strides need one entry per stage; got "
                f"widths={self.widths}, depths={self.depths}, strides={self.strides}"
            )
        if any(s < 1 for s in self.strides):
            raise ValueError(f"PanoEncoderConfig: strides must be >= 1; got {self.strides}")
        if self.block_kernel < 1 or self.block_kernel % 2 == 0:
            raise ValueError(
                f"PanoEncoderConfig: block_kernel must be odd; got {self.block_kernel}"
            )
        if self.output_stride not in self.cumulative_strides:
            raise ValueError(
                f"PanoEncoderConfig: output_stride={self.output_stride} is not one of the stages' "
                f"cumulative strides {self.cumulative_strides}"
            )
        if self.latitude_padding not in _LATITUDE_PADDINGS:
            raise ValueError(
                f"PanoEncoderConfig: latitude_padding={self.latitude_padding!r}; "
                f"choose one of {_LATITUDE_PADDINGS}"
            )
        if self.dtype not in _DTYPES:
            raise ValueError(
                f"PanoEncoderConfig: dtype={self.dtype!r}; choose one of {tuple(_DTYPES)}"
            )
        if self.seg_classes < 1:
            raise ValueError(f"PanoEncoderConfig: seg_classes must be >= 1; got {self.seg_classes}")

    @property
    def cumulative_strides(self) -> tuple[int, ...]:
        """Stride of each stage's output relative to the ERP."""
        return tuple(int(np.prod(self.strides[: i + 1])) for i in range(len(self.strides)))

    @property
    def total_stride(self) -> int:
        """Stride of the last stage; rolls by multiples of it commute with the encoder."""
        return self.cumulative_strides[-1]

    @property
    def feature_dim(self) -> int:
        """Channels of the dense representation (segmentation + depth features)."""
        return 2 * self.decoder_width

    @property
    def compute_dtype(self):
        return _DTYPES[self.dtype]


VARIANTS = {
    # 8,048,401 parameters; a 256x512 ERP gives 32x64 dense features of 256 channels.
    "base": PanoEncoderConfig(),
    # The `small` tier: three stages (stride 8 before the decoder) for 64x128 to 128x256 ERPs.
    "small": PanoEncoderConfig(
        widths=(16, 32, 64),
        depths=(1, 1, 1),
        strides=(2, 2, 2),
        block_kernel=5,
        mlp_ratio=2,
        decoder_width=32,
        decoder_convs=1,
        output_stride=4,
    ),
    # 4 stages would be wasted on test-sized panoramas: two stages, total stride 4.
    "tiny": PanoEncoderConfig(
        widths=(8, 16),
        depths=(1, 1),
        strides=(2, 2),
        block_kernel=3,
        mlp_ratio=2,
        decoder_width=8,
        decoder_convs=1,
        output_stride=2,
    ),
}


def get_config(name: str) -> PanoEncoderConfig:
    """The named encoder variant; raises KeyError listing the known ones."""
    try:
        return VARIANTS[name]
    except KeyError:
        raise KeyError(
            f"unknown panorama encoder variant {name!r}; known: {', '.join(VARIANTS)}"
        ) from None


def spherical_pad(x, pad_h: int, pad_w: int, latitude_padding: str = "replicate"):
    """Pad an ERP feature map [b, h, w, c] → [b, h + 2·pad_h, w + 2·pad_w, c].

    Longitude wraps around (circular); beyond the poles rows are replicated or zero.
    """
    if pad_w:
        x = jnp.pad(x, ((0, 0), (0, 0), (pad_w, pad_w), (0, 0)), mode="wrap")
    if pad_h:
        mode = "edge" if latitude_padding == "replicate" else "constant"
        x = jnp.pad(x, ((0, 0), (pad_h, pad_h), (0, 0), (0, 0)), mode=mode)
    return x


class SphericalConv(nn.Module):
    """Conv with circular padding in longitude: [b, h, w, c] → [b, ceil(h/s), ceil(w/s), f].

    Output pixel j sees input pixels j·s − k//2 … j·s + k//2 (mod w), so rolling the input by
    m·s columns rolls the output by m.
    """

    features: int
    kernel_size: int
    stride: int = 1
    groups: int = 1
    latitude_padding: str = "replicate"
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        if self.kernel_size % 2 == 0:
            raise ValueError(f"SphericalConv: kernel_size must be odd; got {self.kernel_size}")
        pad = (self.kernel_size - 1) // 2
        x = spherical_pad(x, pad, pad, self.latitude_padding)
        return nn.Conv(
            self.features,
            (self.kernel_size, self.kernel_size),
            strides=(self.stride, self.stride),
            padding="VALID",
            feature_group_count=self.groups,
            dtype=self.dtype,
        )(x)


class _Block(nn.Module):
    """ConvNeXt block: depthwise spherical conv, norm, pointwise MLP, residual. [b,h,w,c]."""

    config: PanoEncoderConfig

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        dtype = cfg.compute_dtype
        width = x.shape[-1]
        y = SphericalConv(
            width,
            cfg.block_kernel,
            groups=width,
            latitude_padding=cfg.latitude_padding,
            dtype=dtype,
        )(x)
        y = nn.LayerNorm(dtype=dtype)(y)
        y = nn.Dense(cfg.mlp_ratio * width, dtype=dtype)(y)
        y = nn.gelu(y)
        y = nn.Dense(width, dtype=dtype)(y)
        return x + y


class _Decoder(nn.Module):
    """Fuses backbone stages at the output stride: list of [b, h_i, w_i, c_i] → [b, h, w, d]."""

    config: PanoEncoderConfig

    @nn.compact
    def __call__(self, stage_features):
        cfg = self.config
        dtype = cfg.compute_dtype
        fused = None
        for feats, stride in zip(stage_features, cfg.cumulative_strides):
            if stride < cfg.output_stride:
                continue
            lateral = nn.Dense(cfg.decoder_width, dtype=dtype, name=f"lateral_s{stride}")(feats)
            factor = stride // cfg.output_stride
            # Nearest upsampling commutes exactly with longitude rolls (bilinear resizing would
            # clamp at the ±π seam).
            lateral = jnp.repeat(jnp.repeat(lateral, factor, axis=1), factor, axis=2)
            fused = lateral if fused is None else fused + lateral
        for _ in range(cfg.decoder_convs):
            fused = SphericalConv(
                cfg.decoder_width, 3, latitude_padding=cfg.latitude_padding, dtype=dtype
            )(fused)
            fused = nn.LayerNorm(dtype=dtype)(fused)
            fused = nn.gelu(fused)
        return fused


def geometry_channels(height: int, width: int, absolute_azimuth: bool):
    """Spherical geometry channels of an ERP: [H, W, 2] (sin, cos latitude), plus sin/cos
    longitude ([H, W, 4]) when ``absolute_azimuth``."""
    lon, lat = spherical.erp_angles(height, width, xp=jnp)
    channels = [jnp.sin(lat), jnp.cos(lat)]
    if absolute_azimuth:
        channels += [jnp.sin(lon), jnp.cos(lon)]
    return jnp.stack(channels, axis=-1)


class PanoEncoder(nn.Module):
    """ERP [b, H, 2H, 3] in [-1, 1] → (features [b, H/os, 2H/os, 2·decoder_width], aux).

    aux: seg_logits [b, h, w, seg_classes] (float32), depth [b, h, w, 1] (float32, > 0),
    seg_features and depth_features [b, h, w, decoder_width]; os = config.output_stride.
    """

    config: PanoEncoderConfig

    @nn.compact
    def __call__(self, erp):
        cfg = self.config
        dtype = cfg.compute_dtype
        if erp.ndim != 4 or erp.shape[-1] != 3:
            raise ValueError(f"PanoEncoder: expected ERP [b, H, 2H, 3]; got shape {erp.shape}")
        _, height, width, _ = erp.shape
        if width != 2 * height:
            raise ValueError(f"PanoEncoder: ERP width must be twice its height; got {erp.shape}")
        if height % cfg.total_stride:
            raise ValueError(
                f"PanoEncoder: ERP height {height} must be a multiple of the total stride "
                f"{cfg.total_stride} (for exact longitude wrap-around at every stage)"
            )
        geometry = geometry_channels(height, width, cfg.absolute_azimuth)
        geometry = jnp.broadcast_to(geometry, erp.shape[:3] + geometry.shape[-1:])
        x = jnp.concatenate([erp, geometry.astype(erp.dtype)], axis=-1).astype(dtype)

        stage_features = []
        for i, (stage_width, depth, stride) in enumerate(zip(cfg.widths, cfg.depths, cfg.strides)):
            x = SphericalConv(
                stage_width,
                2 * stride - 1,
                stride=stride,
                latitude_padding=cfg.latitude_padding,
                dtype=dtype,
                name=f"down_{i}",
            )(x)
            x = nn.LayerNorm(dtype=dtype, name=f"down_norm_{i}")(x)
            for j in range(depth):
                x = _Block(cfg, name=f"stage_{i}_block_{j}")(x)
            stage_features.append(x)

        seg_features = _Decoder(cfg, name="seg_decoder")(stage_features)
        depth_features = _Decoder(cfg, name="depth_decoder")(stage_features)
        seg_logits = nn.Dense(cfg.seg_classes, dtype=dtype, name="seg_head")(seg_features)
        depth_raw = nn.Dense(1, dtype=dtype, name="depth_head")(depth_features)
        depth = jax.nn.softplus(depth_raw.astype(jnp.float32)) + 1e-4
        features = jnp.concatenate([seg_features, depth_features], axis=-1)
        aux = dict(
            seg_logits=seg_logits.astype(jnp.float32),
            depth=depth,
            seg_features=seg_features,
            depth_features=depth_features,
        )
        return features, aux


# How PanoTokenAdapter may pool each grid cell (see its ``pooling``).
POOLINGS = ("mean", "mean_max")


def _pool_bins(n_in: int, n_out: int) -> list[tuple[int, int]]:
    """The [start, end) of each bin of adaptive pooling along one axis, as torch's."""
    return [((i * n_in) // n_out, -((-(i + 1) * n_in) // n_out)) for i in range(n_out)]


def adaptive_pool_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] averaging weights of adaptive average pooling along one axis.

    Bin i covers [floor(i·n_in/n_out), ceil((i+1)·n_in/n_out)), as torch's adaptive_avg_pool2d,
    so bins may overlap when n_out does not divide n_in.
    """
    matrix = np.zeros((n_out, n_in), dtype=np.float32)
    for i, (start, end) in enumerate(_pool_bins(n_in, n_out)):
        matrix[i, start:end] = 1.0 / (end - start)
    return matrix


def adaptive_avg_pool(x, grid: tuple[int, int]):
    """Adaptive average pooling [b, h, w, c] → [b, gh, gw, c] (float32 accumulation)."""
    rows = jnp.asarray(adaptive_pool_matrix(x.shape[1], grid[0]))
    cols = jnp.asarray(adaptive_pool_matrix(x.shape[2], grid[1]))
    pooled = jnp.einsum("ih,bhwc,jw->bijc", rows, x.astype(jnp.float32), cols)
    return pooled.astype(x.dtype)


def adaptive_max_pool(x, grid: tuple[int, int]):
    """Adaptive max pooling [b, h, w, c] → [b, gh, gw, c], over the average pool's bins."""
    rows = jnp.stack([x[:, s:e].max(axis=1) for s, e in _pool_bins(x.shape[1], grid[0])], 1)
    return jnp.stack([rows[:, :, s:e].max(axis=2) for s, e in _pool_bins(x.shape[2], grid[1])], 2)


class PanoTokenAdapter(nn.Module):
    """Dense features [b, h, w, c] → panorama tokens [b, gh·gw, width] (row-major grid order).

    Adaptive average pooling to ``grid`` gives a token count independent of the panorama
    resolution; a two-layer gelu MLP maps each cell into the panorama expert's width.

    With ``directions`` each cell's mean viewing direction in the rig frame (3 channels, the
    ERP's unit rays pooled like the features) joins its features before the MLP. Without it a
    token does not say where it looks: a roll-equivariant encoder's features carry no absolute
    azimuth, the MLP is per token, and the experts' RoPE gives only the tokens' 1-D order, so a
    scene and its mirror image (the target on the left or on the right table) reach the
    experts as nearly the same set of tokens (experiments/RESULTS.md).
    """

    width: int  # hidden size of the panorama expert
    grid: tuple[int, int] = (8, 16)  # pooled (rows, columns); Np = rows · columns tokens
    hidden: int | None = None  # MLP hidden width; None means ``width``
    dtype: str = "float32"  # computation dtype
    directions: bool = False  # append each cell's pooled viewing direction to its features
    # a learned embedding per grid cell added to its token (as ViTs add theirs), so that an
    # attention key can say which cell it comes from at full rank
    position_embedding: bool = False
    # "mean" (the paper's adaptive average pooling) or "mean_max": the cell's maximum of each
    # feature beside its mean, so that a target a few feature pixels wide is not averaged away
    pooling: str = "mean"

    def pool(self, features):
        """Dense features [b, h, w, c] → the pooled cells [b, gh, gw, c'] the MLP reads (c' = c,
        + 3 with ``directions``, doubled by "mean_max"). No parameters: for a frozen encoder it
        is a function of the frame alone, which a feature cache may store."""
        if features.ndim != 4:
            raise ValueError(
                f"PanoTokenAdapter: expected features [b, h, w, c]; got {features.shape}"
            )
        if self.directions:
            b, h, w, _ = features.shape
            rays = spherical.erp_rays(h, w, xp=jnp).astype(features.dtype)  # [h, w, 3]
            rays = jnp.broadcast_to(rays[None], (b, h, w, 3))
            features = jnp.concatenate([features, rays], axis=-1)  # [b, h, w, c + 3]
        pooled = adaptive_avg_pool(features, self.grid)  # [b, gh, gw, c (+ 3)]
        if self.pooling not in POOLINGS:
            raise ValueError(f"pooling must be 'mean' or 'mean_max', got {self.pooling!r}")
        if self.pooling == "mean_max":
            pooled = jnp.concatenate([pooled, adaptive_max_pool(features, self.grid)], axis=-1)
        return pooled

    @nn.compact
    def __call__(self, features, pooled=None):
        """features [b, h, w, c], or ``pooled`` [b, gh, gw, c'] (:meth:`pool`'s, e.g. cached)
        in their place → tokens [b, gh·gw, width]."""
        dtype = _DTYPES[self.dtype]
        if pooled is None:
            pooled = self.pool(features)
        elif pooled.ndim != 4 or tuple(pooled.shape[1:3]) != tuple(self.grid):
            raise ValueError(
                f"PanoTokenAdapter: pooled cells must be [b, {self.grid[0]}, {self.grid[1]}, c]; "
                f"got {pooled.shape}"
            )
        tokens = pooled.reshape(pooled.shape[0], -1, pooled.shape[-1]).astype(dtype)
        tokens = nn.Dense(self.hidden or self.width, dtype=dtype, name="mlp_in")(tokens)
        tokens = nn.gelu(tokens)
        tokens = nn.Dense(self.width, dtype=dtype, name="mlp_out")(tokens)
        if self.position_embedding:
            init = nn.initializers.normal(1.0 / math.sqrt(self.width))
            table = self.param("pos_embedding", init, (tokens.shape[1], self.width))
            tokens = tokens + table.astype(dtype)[None]
        return tokens


def _downsample_labels(seg_labels, depth, valid, factor: int, n_classes: int):
    """ERP-resolution labels [b, H, W] → output resolution [b, H/f, W/f].

    Segmentation takes the label of each f×f block's centre pixel; depth is the geometric mean
    of the valid (positive) depths in the block. Returns (seg, seg_valid, log_depth, depth_valid).
    """
    b, height, width = seg_labels.shape
    h, w = height // factor, width // factor
    centre = factor // 2
    seg = seg_labels[:, centre::factor, centre::factor]
    seg_valid = valid[:, centre::factor, centre::factor] & (seg >= 0) & (seg < n_classes)

    depth_ok = valid & (depth > 0)
    log_depth = jnp.log(jnp.where(depth_ok, depth, 1.0))
    blocks = lambda a: a.reshape(b, h, factor, w, factor).sum(axis=(2, 4))
    count = blocks(depth_ok.astype(jnp.float32))
    log_depth_mean = blocks(jnp.where(depth_ok, log_depth, 0.0)) / jnp.maximum(count, 1.0)
    return seg, seg_valid, log_depth_mean, count > 0


def pano_pretrain_loss(
    aux,
    seg_labels,
    depth,
    valid,
    seg_weight: float = 1.0,
    depth_weight: float = 1.0,
    class_weights: jax.Array | None = None,
):
    """Dense pretraining loss of the encoder's two branches.

    aux: the encoder's aux dict (seg_logits [b, h, w, K], depth [b, h, w, 1]).
    seg_labels [b, H, W] int (out-of-range labels are ignored), depth [b, H, W] float (metres,
    non-positive ignored), valid [b, H, W] bool, at ERP resolution, an integer multiple f of the
    outputs' resolution. Loss = seg_weight · cross entropy + depth_weight · |log depth error|,
    each averaged over valid pixels weighted by cos(latitude) of the output rows.
    class_weights [K] (optional) also weight each pixel's cross entropy by its label's class,
    so that small classes (a pen covers ~0.1% of an ERP) are not drowned by walls and floor;
    seg_accuracy stays the plain pixel accuracy.
    Returns (loss scalar, metrics dict of scalars).
    """
    logits = aux["seg_logits"].astype(jnp.float32)
    pred_depth = aux["depth"][..., 0].astype(jnp.float32)
    b, h, w, n_classes = logits.shape
    if seg_labels.shape != depth.shape or seg_labels.shape != valid.shape:
        raise ValueError(
            f"pano_pretrain_loss: seg_labels {seg_labels.shape}, depth {depth.shape} and valid "
            f"{valid.shape} must have the same shape [b, H, W]"
        )
    _, height, width = seg_labels.shape
    factor = height // h
    if factor < 1 or height != factor * h or width != factor * w:
        raise ValueError(
            f"pano_pretrain_loss: label resolution {height}x{width} is not an integer multiple "
            f"of the output resolution {h}x{w}"
        )
    seg, seg_valid, log_depth, depth_valid = _downsample_labels(
        seg_labels, depth, valid, factor, n_classes
    )
    lat_weight = spherical.erp_latitude_weights(h, xp=jnp)[None, :, None]  # [1, h, 1]
    seg_w = lat_weight * seg_valid
    depth_w = lat_weight * depth_valid
    seg_norm = jnp.maximum(seg_w.sum(), 1e-6)
    depth_norm = jnp.maximum(depth_w.sum(), 1e-6)

    log_probs = jax.nn.log_softmax(logits, axis=-1)
    safe_seg = jnp.clip(seg, 0, n_classes - 1)
    cross_entropy = -jnp.take_along_axis(log_probs, safe_seg[..., None], axis=-1)[..., 0]
    ce_w = seg_w
    if class_weights is not None:
        ce_w = seg_w * jnp.asarray(class_weights, jnp.float32)[safe_seg]
    seg_loss = (ce_w * cross_entropy).sum() / jnp.maximum(ce_w.sum(), 1e-6)
    seg_accuracy = (seg_w * (jnp.argmax(logits, axis=-1) == seg)).sum() / seg_norm

    log_error = jnp.log(pred_depth) - log_depth
    depth_loss = (depth_w * jnp.abs(log_error)).sum() / depth_norm
    abs_rel = jnp.abs(jnp.expm1(log_error))  # |pred - gt| / gt
    depth_abs_rel = (depth_w * abs_rel).sum() / depth_norm

    loss = seg_weight * seg_loss + depth_weight * depth_loss
    metrics = dict(
        seg_loss=seg_loss,
        seg_accuracy=seg_accuracy,
        depth_log_l1=depth_loss,
        depth_abs_rel=depth_abs_rel,
    )
    return loss, metrics


def count_params(params) -> int:
    """Number of scalars in a parameter tree."""
    return int(sum(math.prod(p.shape) for p in jax.tree_util.tree_leaves(params)))
