"""The byte format of one frame record, and the image codec it uses.

A record is ``MAGIC`` (4 bytes) + CRC-32 of the payload (4 bytes, little endian) + a msgpack map:

    {"episode": int, "frame": int, "timestamp": float,
     "state": array, "action": array, "images": {camera: encoded bytes}, "pano": encoded bytes,
     "extras": {name: array}}

where an ``array`` is ``{"dtype": numpy dtype string, "shape": [..], "data": raw C-order bytes}``,
so arrays come back bit-exact. The checksum makes a flipped byte an error instead of a wrong frame.
"""

from __future__ import annotations

import struct
import zlib

import cv2
import msgpack
import numpy as np

from panovla_jax import embodiment

MAGIC = b"PVF1"
_HEADER = struct.Struct("<4sI")
IMAGE_FORMATS = ("jpeg", "png")
# JPEG chroma sampling: "444" keeps colour at full resolution; "420" (libjpeg's default) halves
# it both ways, which erases the colour of a target a few pixels wide -- Move Pen's blue pen
# lost its colour in all 205 front views near the stop at 28^2, 91% at 56^2
# (experiments/RESULTS.md, 2026-12-24). Datasets written before the option are "420".
_SAMPLING = {
    "444": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
    "420": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420,
}
JPEG_CHROMAS = tuple(_SAMPLING)
DEFAULT_JPEG_CHROMA = "444"


class RecordError(ValueError):
    """A record's bytes do not decode: bad magic, checksum or payload."""


def encode_image(
    rgb: np.ndarray,
    image_format: str,
    jpeg_quality: int = 95,
    jpeg_chroma: str = DEFAULT_JPEG_CHROMA,
) -> bytes:
    """Encode one [h, w, 3] uint8 RGB image as JPEG (``jpeg_chroma`` sampling, see
    ``JPEG_CHROMAS``) or PNG bytes."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if image_format == "jpeg":
        if jpeg_chroma not in _SAMPLING:
            raise ValueError(f"jpeg_chroma must be one of {JPEG_CHROMAS}, got {jpeg_chroma!r}")
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        ok, buf = cv2.imencode(
            ".jpg", bgr, params + [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, _SAMPLING[jpeg_chroma]]
        )
    elif image_format == "png":
        ok, buf = cv2.imencode(".png", bgr)
    else:
        raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {image_format!r}")
    if not ok:
        raise ValueError(f"OpenCV could not encode a {rgb.shape} image as {image_format}")
    return buf.tobytes()


# JPEG can decode straight to 1/2, 1/4, 1/8 size in the DCT domain, several times faster.
_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4}
_REDUCED[8] = cv2.IMREAD_REDUCED_COLOR_8


def roundtrip_image(
    rgb: np.ndarray,
    image_format: str,
    jpeg_quality: int = 95,
    jpeg_chroma: str = DEFAULT_JPEG_CHROMA,
) -> np.ndarray:
    """[h, w, 3] uint8 RGB → the same image as a dataset recorded in ``image_format`` would
    read it back: JPEG's artifacts at ``jpeg_quality`` and ``jpeg_chroma``; PNG is lossless, so
    the image itself."""
    if image_format == "png":
        return rgb
    return decode_image(encode_image(rgb, image_format, jpeg_quality, jpeg_chroma))


def decode_image(data: bytes, reduce: int = 1) -> np.ndarray:
    """Decode JPEG/PNG bytes to a [h, w, 3] uint8 RGB image, optionally at 1/reduce size
    (reduce in 1, 2, 4, 8; sides round up); raises RecordError if unreadable."""
    if reduce not in _REDUCED:
        raise ValueError(f"reduce must be one of {sorted(_REDUCED)}, got {reduce}")
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _REDUCED[reduce])
    if bgr is None:
        raise RecordError(f"image bytes ({len(data)} bytes) do not decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def pack_array(arr: np.ndarray) -> dict:
    arr = np.ascontiguousarray(arr)
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


def unpack_array(obj: dict) -> np.ndarray:
    dtype = np.dtype(obj["dtype"])
    shape = tuple(obj["shape"])
    data = obj["data"]
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(data) != expected:
        raise RecordError(
            f"array of {shape} {dtype} needs {expected} bytes, record has {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def encode_frame(
    *,
    episode: int,
    frame: int,
    timestamp: float,
    state: np.ndarray,  # [17] float32
    action: np.ndarray,  # [17] float32
    images: dict[str, bytes],  # camera -> encoded image
    pano: bytes,  # encoded ERP image
    extras: dict[str, np.ndarray],  # name -> per-frame array
) -> bytes:
    payload = msgpack.packb(
        {
            "episode": int(episode),
            "frame": int(frame),
            "timestamp": float(timestamp),
            "state": pack_array(state),
            "action": pack_array(action),
            "images": dict(images),
            "pano": pano,
            "extras": {k: pack_array(v) for k, v in extras.items()},
        },
        use_bin_type=True,
    )
    return _HEADER.pack(MAGIC, zlib.crc32(payload)) + payload


def _check_finite(field: str, x: np.ndarray, names) -> None:
    bad = np.flatnonzero(~np.isfinite(np.asarray(x, np.float64)))
    if bad.size:
        where = ", ".join(
            f"{names[i] if names is not None and x.ndim == 1 else i} ({x.flat[i]})" for i in bad[:4]
        )
        raise RecordError(f"field {field!r} has non-finite values at {where}")


def decode_frame(
    record: bytes, *, decode_images: bool = True, reduce: dict[str, int] | None = None
) -> dict:
    """Record bytes -> frame dict.

    Keys: episode_index, frame_index, timestamp (float), state [17], action [17],
    images {camera: [h, w, 3] uint8, or the encoded bytes if not decode_images},
    pano ([H, 2H, 3] uint8 or bytes), extras {name: array}.
    reduce: per view ("pano" or a camera) a JPEG decode reduction factor (see decode_image).
    """
    if len(record) < _HEADER.size:
        raise RecordError(f"record is {len(record)} bytes, shorter than its header")
    magic, crc = _HEADER.unpack_from(record)
    if magic != MAGIC:
        raise RecordError(f"bad magic {magic!r} (expected {MAGIC!r})")
    payload = memoryview(record)[_HEADER.size :]
    if zlib.crc32(payload) != crc:
        raise RecordError("checksum mismatch: the record is corrupted")
    try:
        obj = msgpack.unpackb(payload, raw=False)
        state = unpack_array(obj["state"])
        action = unpack_array(obj["action"])
        extras = {k: unpack_array(v) for k, v in obj["extras"].items()}
        images, pano = obj["images"], obj["pano"]
        out = {
            "episode_index": int(obj["episode"]),
            "frame_index": int(obj["frame"]),
            "timestamp": float(obj["timestamp"]),
            "state": state,
            "action": action,
            "extras": extras,
        }
    except (KeyError, TypeError, ValueError, msgpack.UnpackException) as e:
        if isinstance(e, RecordError):
            raise
        raise RecordError(f"payload does not decode: {e!r}") from e
    # The writer refuses non-finite episodes, but a record written around it (or by an older
    # tool) checksums fine; a NaN must not reach statistics or training unnoticed.
    _check_finite("state", out["state"], embodiment.STATE.names)
    _check_finite("action", out["action"], embodiment.ACTION.names)
    if not np.isfinite(out["timestamp"]):
        raise RecordError(f"field 'timestamp' is {out['timestamp']}")
    for name, value in out["extras"].items():
        if np.asarray(value).dtype.kind == "f":
            _check_finite(f"extras[{name!r}]", np.asarray(value), None)
    if decode_images:
        reduce = reduce or {}
        out["images"] = {c: decode_image(data, reduce.get(c, 1)) for c, data in images.items()}
        out["pano"] = decode_image(pano, reduce.get("pano", 1))
    else:
        out["images"] = dict(images)
        out["pano"] = pano
    return out
