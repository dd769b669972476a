"""A convolutional image encoder that answers with spatial keypoints (spatial soft-argmax).

Where a from-scratch ViT must learn from a few hundred layouts that a target one pixel wide at
one place in the image means one place on the table, a stack of full-resolution convolutions is
the same detector at every pixel (translation equivariance), and a spatial soft-argmax turns
each of its K feature maps into the expected image coordinates of what it responds to
(Levine, Finn et al., "End-to-end training of deep visuomotor policies", 2016). A fixed camera
then maps those coordinates to the target's position by one smooth function, which is what the
policy or a probe has to learn from the data.

Measured on Move Pen (experiments/RESULTS.md, 2026-12-24): it can represent a detector that
places the pen to 1.5–2.1 cm at 56²; from a random start it did not find one in the CPU's 3,000
steps (3.7 cm at best), and did in 20,000 on an H200 (1.3 cm held-out, 80% within 3 cm: the
"-relu" bank kp64x32d1 read by an MLP, trained on the frames near the pen).

image [b, h, w, 3] in [-1, 1] → convolutions at stride 1 (no pooling: a one-pixel pen must not be
averaged away) with the pixel's own normalised coordinates appended (so a map may also say
where it is) → K keypoint maps → per map a softmax over the h·w pixels with a learned
temperature (or, for "-relu" variants, the weights of its positive part) → (x, y) expected
coordinates in [-1, 1] and how strongly the map found its feature anywhere → per keypoint a
shared layer plus the keypoint's own learned embedding, then a head to ``width`` → tokens
[b, K, width].

Einsum axis letters: b batch, p pixel (h·w flattened), k keypoint, c coordinate (x, y).
"""

from __future__ import annotations

import re

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array

# A variant is "kp<K>x<C>d<D>[-relu]": K keypoints, C channels in each of D convolution layers;
# each map read by the spatial soft-argmax, or with "-relu" by the centroid of its positive part.
_VARIANT = re.compile(r"kp(\d+)x(\d+)d(\d+)(-relu)?")
# What a keypoint map answers: its expected (x, y) in [-1, 1] and how strongly it fired.
DETECTION_DIM = 3


def decode_variant(variant: str) -> tuple[int, int, int, str]:
    """Variant "kp16x32d3" → (keypoints 16, channels 32, depth 3, weighting "softmax");
    "kp64x32d1-relu" → (64, 32, 1, "relu"). ValueError naming the variant."""
    m = _VARIANT.fullmatch(variant)
    if not m or min(int(g) for g in m.groups()[:3]) < 1:
        raise ValueError(
            f"unknown keypoint-encoder variant {variant!r}; expected 'kp<K>x<C>d<D>[-relu]' with "
            "K keypoints, C channels and D >= 1 convolution layers, e.g. 'kp16x32d3'"
        )
    k, c, d = (int(g) for g in m.groups()[:3])
    return k, c, d, "relu" if m.group(4) else "softmax"


def is_variant(variant: str) -> bool:
    """Whether ``variant`` names a keypoint encoder (rather than a SigLIP "<size>/<patch>")."""
    return _VARIANT.fullmatch(variant) is not None


def pixel_grid(h: int, w: int) -> Array:
    """[h, w, 2] each pixel centre's (x, y) in [-1, 1], x to the right, y down."""
    ys = (jnp.arange(h, dtype=jnp.float32) + 0.5) / h * 2.0 - 1.0
    xs = (jnp.arange(w, dtype=jnp.float32) + 0.5) / w * 2.0 - 1.0
    return jnp.stack(jnp.meshgrid(xs, ys, indexing="xy"), axis=-1)


def spatial_soft_argmax(maps: Array, temperature: Array) -> tuple[Array, Array]:
    """maps [b, h, w, k] logits, temperature [k] > 0 → (expected coordinates [b, k, 2] in
    [-1, 1] under softmax(maps / temperature) over the pixels, log-sum-exp [b, k])."""
    b, h, w, k = maps.shape
    logits = maps.reshape(b, h * w, k) / temperature
    weights = jax.nn.softmax(logits, axis=1)  # [b, p, k]
    coords = jnp.einsum("bpk,pc->bkc", weights, pixel_grid(h, w).reshape(h * w, 2))
    return coords, jax.nn.logsumexp(logits, axis=1) - jnp.log(h * w)


def relu_centroid(maps: Array) -> tuple[Array, Array]:
    """maps [b, h, w, k] → (centroid [b, k, 2] in [-1, 1] of each map's positive part (0 where
    it has none), log of its total positive mass + 1e-3 [b, k]).

    The total, not the mean over the pixels: a detector that fires on the pen's few pixels then
    reads near 0 and one that finds nothing at log(1e-3), where the mean's log put both near
    its floor (about -14 at 56²); with the mean the probe's keypoint head did not move in 1,500
    steps (9.8 cm near, the mean predictor 10.5), with the total it reached 6.8 cm
    (experiments/RESULTS.md, 2026-12-24, seventh session)."""
    b, h, w, k = maps.shape
    weights = jax.nn.relu(maps.reshape(b, h * w, k))
    mass = weights.sum(axis=1) + 1e-3  # [b, k]
    moments = jnp.einsum("bpk,pc->bkc", weights, pixel_grid(h, w).reshape(h * w, 2))
    return moments / mass[..., None], jnp.log(mass)


class Module(nn.Module):
    """Keypoint encoder: image [b, h, w, 3] in [-1, 1] → (tokens [b, K, width], intermediates).

    Everything but ``head`` is independent of ``width``, so that an encoder trained by a probe
    loads into a policy of any VLM width with its head fresh (as a SigLIP's does)."""

    variant: str = "kp16x32d3"  # "kp<K>x<C>d<D>[-relu]", see decode_variant
    width: int = 64  # token width: the head's output (the VLM width in a policy)
    hidden: int = 64  # width of the per-keypoint feature MLP before the head
    # exp(-2): sharp enough at initialisation that each map's argmax moves its coordinates
    # (at 1 the softmax over the pixels is flat and the gradient with it; measured).
    log_temperature_init: float = -2.0

    @nn.compact
    def __call__(
        self, image: Array | None, train: bool = False, detections: Array | None = None
    ) -> tuple[Array, dict[str, Array]]:
        """image [b, h, w, 3] → (tokens [b, K, width], {"coords" [b, K, 2] in [-1, 1],
        "presence" [b, K] how strongly each map fired: the second output of
        spatial_soft_argmax or relu_centroid; "detections" [b, K, DETECTION_DIM] both
        together}).

        ``detections`` [b, K, DETECTION_DIM] (an earlier call's, e.g. a feature cache's) replaces
        the image: the convolutions, the part a frozen encoder spends its time in, are skipped
        and the same tokens come out."""
        del train  # no dropout or batch statistics: the encoder is the same in both modes
        keypoints, channels, depth, weighting = decode_variant(self.variant)
        if detections is None:
            feats = self._detect(image, keypoints, channels, depth, weighting)
        else:
            if detections.ndim != 3 or detections.shape[1:] != (keypoints, DETECTION_DIM):
                raise ValueError(
                    f"keypoint encoder {self.variant}: detections must be "
                    f"[b, {keypoints}, {DETECTION_DIM}], got {detections.shape}"
                )
            feats = jnp.asarray(detections, jnp.float32)
        coords, presence = feats[..., :2], feats[..., 2]
        # The MLP is shared by the keypoints; attention downstream needs to know which is which.
        identity = self.param(
            "keypoint_embedding", nn.initializers.normal(0.02), (keypoints, self.hidden)
        )
        hidden = nn.gelu(nn.Dense(self.hidden, name="token_in")(feats) + identity)
        tokens = nn.Dense(self.width, name="head")(hidden)
        return tokens, {"coords": coords, "presence": presence, "detections": feats}

    def _detect(self, image: Array, keypoints: int, channels: int, depth: int, weighting: str):
        """image [b, h, w, 3] → detections [b, K, DETECTION_DIM]: (x, y, presence) per map."""
        if image is None or image.ndim != 4 or image.shape[-1] != 3:
            got = None if image is None else image.shape
            raise ValueError(f"keypoint encoder expects images [b, h, w, 3], got {got}")
        b, h, w, _ = image.shape
        grid = jnp.broadcast_to(pixel_grid(h, w), (b, h, w, 2))
        x = jnp.concatenate([jnp.asarray(image, jnp.float32), grid], axis=-1)
        for i in range(depth):
            x = nn.gelu(nn.Conv(channels, (3, 3), padding="SAME", name=f"conv_{i}")(x))
        maps = nn.Conv(keypoints, (1, 1), name="keypoint_maps")(x)  # [b, h, w, K]
        if weighting == "softmax":
            log_t = self.param(
                "log_temperature", nn.initializers.constant(self.log_temperature_init), (keypoints,)
            )
            coords, presence = spatial_soft_argmax(maps, jnp.exp(log_t))
        else:  # "relu": a thresholded detector's centroid
            coords, presence = relu_centroid(maps)
        return jnp.concatenate([coords, presence[..., None]], axis=-1)
