"""Typed model inputs: the observation and action structures every method consumes.

One observation layout serves all five methods; each method decides which parts it reads (the
π0.5 baseline ignores the panorama, PanoVLA routes it through the panorama expert). The data
loader, the policy and the server all produce exactly this structure.

Shapes (b batch, v image rows, w image columns, H action horizon, A padded action dim,
L prompt tokens, P panorama rows; the panorama has 2P columns):
  images[cam]            float32 [b, v, w, 3] in [-1, 1]
  image_masks[cam]       bool    [b]
  pano                   float32 [b, P, 2P, 3] in [-1, 1] (equirectangular)
  pano_mask              bool    [b]
  state                  float32 [b, A] normalised, zero-padded
  tokenized_prompt       int32   [b, L]
  tokenized_prompt_mask  bool    [b, L]
  actions                float32 [b, H, A] normalised, zero-padded
  action_mask            bool    [b, H] chunk validity (False past the episode end)

A policy's observation may carry images and pano as uint8 [0, 255] instead, a quarter of the
bytes to copy to the device; :meth:`Observation.in_model_range` maps them to [-1, 1] inside the
compiled function, before the model reads them.
"""

from __future__ import annotations

from collections.abc import Mapping

import flax.struct
import jax
import jax.numpy as jnp

from panovla_jax import embodiment


@flax.struct.dataclass
class Observation:
    images: dict[str, jax.Array]  # camera name -> [b, v, w, 3]
    image_masks: dict[str, jax.Array]  # camera name -> [b]
    pano: jax.Array  # [b, P, 2P, 3]
    pano_mask: jax.Array  # [b]
    state: jax.Array  # [b, A]
    tokenized_prompt: jax.Array  # [b, L]
    tokenized_prompt_mask: jax.Array  # [b, L]
    # A frozen encoder's outputs computed once per frame (data_pipeline.feature_cache), standing
    # in for the pixels they came from: None where the model reads the pixels. With them the
    # images (or the pano) may be absent: images {} and pano None.
    view_detections: jax.Array | None = None  # [b, n_cam, K, 3] keypoint detections per view
    pano_cells: jax.Array | None = None  # [b, gh, gw, c] the adapter's pooled panorama cells

    @property
    def batch_size(self) -> int:
        return self.state.shape[0]

    def in_model_range(self) -> Observation:
        """This observation with uint8 images and pano [0, 255] mapped to float32 [-1, 1], as
        the data pipeline's ``to_model_range`` maps them on the host; float ones pass as they
        are. Call it inside the jitted function, where the map fuses into the first read."""

        def to_range(x):
            if x is None or x.dtype != jnp.uint8:
                return x
            return x.astype(jnp.float32) / 127.5 - 1.0

        return self.replace(
            images={c: to_range(x) for c, x in self.images.items()}, pano=to_range(self.pano)
        )

    @classmethod
    def from_dict(cls, data: Mapping) -> Observation:
        """Builds an observation from the loader's nested dict, naming any missing key."""
        detections, cells = data.get("view_detections"), data.get("pano_cells")
        required = (
            *(("images",) if detections is None else ()),
            "image_masks",
            *(("pano",) if cells is None else ()),
            "pano_mask",
            "state",
            "tokenized_prompt",
            "tokenized_prompt_mask",
        )
        missing = [k for k in required if k not in data]
        if missing:
            raise KeyError(f"observation is missing {', '.join(missing)}")
        images = data.get("images") or {}
        if detections is None:
            cams = [c for c in embodiment.LOCAL_CAMERAS if c not in images]
            if cams:
                raise KeyError(f"observation.images is missing camera(s) {', '.join(cams)}")
        return cls(
            images={c: images[c] for c in embodiment.LOCAL_CAMERAS if c in images},
            image_masks={c: data["image_masks"][c] for c in embodiment.LOCAL_CAMERAS},
            pano=data.get("pano"),
            pano_mask=data["pano_mask"],
            state=data["state"],
            tokenized_prompt=data["tokenized_prompt"],
            tokenized_prompt_mask=data["tokenized_prompt_mask"],
            view_detections=detections,
            pano_cells=cells,
        )


def fake_observation(
    batch_size: int,
    *,
    image_size: tuple[int, int],
    pano_size: tuple[int, int],
    action_dim: int,
    max_token_len: int,
    vocab_size: int,
    rng: jax.Array | None = None,
) -> Observation:
    """Random observation of the given sizes (tests, benchmarks, AOT compilation)."""
    rng = jax.random.key(0) if rng is None else rng
    keys = jax.random.split(rng, 6)
    b = batch_size
    images = {
        c: jax.random.uniform(k, (b, *image_size, 3), minval=-1.0, maxval=1.0)
        for c, k in zip(embodiment.LOCAL_CAMERAS, jax.random.split(keys[0], 3))
    }
    prompt_len = max(1, max_token_len // 2)
    return Observation(
        images=images,
        image_masks={c: jnp.ones((b,), bool) for c in embodiment.LOCAL_CAMERAS},
        pano=jax.random.uniform(keys[1], (b, pano_size[0], pano_size[1], 3), minval=-1, maxval=1),
        pano_mask=jnp.ones((b,), bool),
        state=jax.random.uniform(keys[2], (b, action_dim), minval=-1.0, maxval=1.0),
        tokenized_prompt=jax.random.randint(keys[3], (b, max_token_len), 0, vocab_size),
        tokenized_prompt_mask=jnp.broadcast_to(
            jnp.arange(max_token_len) < prompt_len, (b, max_token_len)
        ),
    )
