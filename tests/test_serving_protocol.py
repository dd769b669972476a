"""The msgpack-numpy wire format: what goes out comes back equal, and what cannot be decoded
or must not be (object dtypes, inconsistent array maps) is refused with the reason."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from panovla_jax.serving import protocol

DTYPES = st.sampled_from(["<f4", "<f8", "<f2", "|u1", "<i4", "<i8", "|b1", "<u2"])


@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(dtype=DTYPES.map(np.dtype), shape=hnp.array_shapes(min_dims=0, max_dims=4,
                                                                 min_side=0, max_side=5)),
    st.text(max_size=20),
)  # fmt: skip
def test_arrays_scalars_and_text_round_trip(array, text):
    scalar = array.dtype.type(array.flat[0]) if array.size else np.int8(0)
    message = {"a": array, "nested": {"s": scalar, "t": text, "l": [1, 2.5, None]}}
    back = protocol.unpackb(protocol.packb(message))
    assert back["a"].dtype == array.dtype and back["a"].shape == array.shape
    np.testing.assert_array_equal(back["a"], array)
    assert back["nested"]["t"] == text and back["nested"]["l"] == [1, 2.5, None]
    s = back["nested"]["s"]
    assert s == scalar or (np.isnan(s) and np.isnan(scalar))
    # np.float64 is a Python float, which msgpack sends as a plain float (so does openpi).
    if not isinstance(scalar, float):
        assert s.dtype == scalar.dtype


def test_non_contiguous_arrays_travel_in_c_order():
    a = np.arange(12, dtype=np.float32).reshape(3, 4).T
    np.testing.assert_array_equal(protocol.unpackb(protocol.packb(a)), a)


def test_object_and_complex_arrays_are_not_sent():
    for bad in (np.array([object()]), np.zeros(2, np.complex64)):
        with pytest.raises(ValueError, match="cannot send"):
            protocol.packb(bad)


def _array_map(**fields):
    base = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4", b"shape": [2]}
    base.update({k.encode(): v for k, v in fields.items()})
    return msgpack.packb(base)


@pytest.mark.parametrize(
    "message, reason",
    [
        (_array_map(dtype="|O"), "not allowed"),
        (_array_map(dtype="<c8"), "not allowed"),
        (_array_map(dtype="nonsense"), "unknown array dtype"),
        (_array_map(shape=[3]), "needs 12 bytes"),
        (_array_map(shape=[-1]), "non-negative"),
        (_array_map(shape="2"), "list of non-negative ints"),
        (_array_map(data="text"), "must be bytes"),
        (msgpack.packb({b"__ndarray__": True, b"shape": [1]}), "missing data, dtype"),
        (msgpack.packb({b"__npgeneric__": True, b"data": "x", b"dtype": "<f4"}), "not a <f4"),
        (b"\xc1", "not msgpack"),
        (msgpack.packb(1) + b"\x00", "trailing"),
    ],
)
def test_bad_messages_are_refused_with_the_reason(message, reason):
    with pytest.raises(protocol.DecodeError, match=reason):
        protocol.unpackb(message)
