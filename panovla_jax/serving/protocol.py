"""The wire format of the openpi policy protocol: msgpack with numpy arrays.

Byte-compatible with ``openpi_client.msgpack_numpy`` (openpi-client 0.1.2), so the public client
and this server understand each other:

- an ``np.ndarray`` travels as the map ``{b"__ndarray__": True, b"data": <raw bytes, C order>,
  b"dtype": <dtype.str, e.g. "<f4">, b"shape": [dims]}``;
- a numpy scalar (``np.generic``) as ``{b"__npgeneric__": True, b"data": <item>,
  b"dtype": <dtype.str>}``;
- everything else as plain msgpack (str as str, bytes as bin, tuples as arrays).

Object, void and complex dtypes are refused on both sides, as openpi does. Decoding here is
stricter than openpi's, because the server decodes what anyone on the network sends: only bool,
integer, float and fixed-width string dtypes are accepted, the byte count must match the shape,
and every problem is a :class:`DecodeError` naming it (instead of a stray TypeError). Decoded
arrays are read-only views of the message bytes (as with openpi); copy before writing.
"""

from __future__ import annotations

import msgpack
import numpy as np

_NDARRAY = b"__ndarray__"
_NPGENERIC = b"__npgeneric__"
# dtype kinds that may cross the wire: bool, signed/unsigned int, float, bytes, unicode.
_WIRE_KINDS = frozenset("biufSU")


class DecodeError(ValueError):
    """A message that is not valid msgpack-numpy; the text says what is wrong with it."""


def _encode(obj):
    """msgpack ``default`` hook: numpy arrays and scalars → their tagged maps."""
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(
            f"cannot send numpy dtype {obj.dtype} (object, void and complex are refused)"
        )
    if isinstance(obj, np.ndarray):
        return {
            _NDARRAY: True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": obj.shape,
        }
    if isinstance(obj, np.generic):
        return {_NPGENERIC: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode an object of type {type(obj).__name__}")


def _wire_dtype(text) -> np.dtype:
    if isinstance(text, bytes):
        text = text.decode("ascii", "replace")
    if not isinstance(text, str):
        raise DecodeError(f"array dtype must be a string, got {type(text).__name__}")
    try:
        dtype = np.dtype(text)
    except TypeError:
        raise DecodeError(f"unknown array dtype {text!r}") from None
    if dtype.kind not in _WIRE_KINDS:
        raise DecodeError(f"array dtype {text!r} is not allowed (kind {dtype.kind!r})")
    return dtype


def _decode(obj: dict):
    """msgpack ``object_hook``: tagged maps → numpy arrays and scalars; other maps unchanged."""
    if _NDARRAY in obj:
        missing = [k.decode() for k in (b"data", b"dtype", b"shape") if k not in obj]
        if missing:
            raise DecodeError(f"array map is missing {', '.join(missing)}")
        data, shape = obj[b"data"], obj[b"shape"]
        dtype = _wire_dtype(obj[b"dtype"])
        if not isinstance(data, bytes):
            raise DecodeError(f"array data must be bytes, got {type(data).__name__}")
        if not isinstance(shape, list | tuple) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
        ):
            raise DecodeError(f"array shape must be a list of non-negative ints, got {shape!r}")
        expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if len(data) != expected:
            raise DecodeError(
                f"array of shape {tuple(shape)} and dtype {dtype.str} needs {expected} bytes, "
                f"message has {len(data)}"
            )
        return np.ndarray(buffer=data, dtype=dtype, shape=tuple(shape))
    if _NPGENERIC in obj:
        if b"data" not in obj or b"dtype" not in obj:
            raise DecodeError("numpy scalar map needs data and dtype")
        dtype = _wire_dtype(obj[b"dtype"])
        try:
            return dtype.type(obj[b"data"])
        except (TypeError, ValueError, OverflowError) as e:
            raise DecodeError(f"numpy scalar {obj[b'data']!r} is not a {dtype.str}: {e}") from None
    return obj


def packb(obj) -> bytes:
    """One message as bytes (nested dicts/lists of numpy arrays, scalars, str, numbers)."""
    return msgpack.packb(obj, default=_encode)


class Packer:
    """Reusable packer (one per connection, as openpi's clients keep one)."""

    def __init__(self):
        self._packer = msgpack.Packer(default=_encode)

    def pack(self, obj) -> bytes:
        return self._packer.pack(obj)


def unpackb(data: bytes):
    """Decode one message; raises :class:`DecodeError` naming what is wrong with it."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"expected a binary message, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_decode)
    except DecodeError:
        raise
    except msgpack.ExtraData:
        raise DecodeError("message has trailing bytes after one msgpack object") from None
    except (ValueError, TypeError, msgpack.UnpackException) as e:
        # FormatError, StackError, out-of-data (ValueError), unhashable map keys (TypeError).
        raise DecodeError(f"not msgpack ({type(e).__name__}: {e})") from None
