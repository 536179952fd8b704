"""Codec and framing: round trips of every message shape, and the checks on what arrives."""

from __future__ import annotations

import socket

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from protocol import ErrorCode, ProtocolError, decode_image, encode_image, pack, unpack
from protocol.framing import HEADER, SocketReader, recv_message, send_message

scalars = st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats(allow_nan=False) | st.text()
values = st.recursive(
    scalars | st.binary(),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=20,
)
messages = st.dictionaries(st.text(max_size=12), values, max_size=8)


@given(messages)
def test_message_round_trip(message: dict) -> None:
    assert unpack(pack(message)) == message


@settings(max_examples=60)
@given(
    hnp.arrays(
        dtype=st.sampled_from([np.uint8, np.int16, np.int32, np.int64, np.float16, np.float32, np.float64]),
        shape=hnp.array_shapes(min_dims=0, max_dims=4, max_side=6),
    )
)
def test_array_round_trip(array: np.ndarray) -> None:
    decoded = decode_image(unpack(pack({"a": encode_image(array)}))["a"], dtype=None)
    assert decoded.dtype == array.dtype and decoded.shape == array.shape
    np.testing.assert_array_equal(decoded, array)


def test_non_contiguous_array_is_encoded_correctly() -> None:
    frame = np.arange(90 * 120 * 3, dtype=np.uint8).reshape(90, 120, 3)[:, ::2]
    decoded = decode_image(unpack(pack({"a": encode_image(frame)}))["a"])
    np.testing.assert_array_equal(decoded, frame)


@pytest.mark.parametrize(
    ("field", "shape", "match"),
    [
        ({"shape": [90, 120, 3], "dtype": "uint8", "data": b"\0" * 10}, None, "has 10 bytes"),
        ({"shape": [90, 120, 4], "dtype": "uint8", "data": b"\0" * 43200}, (90, 120, 3), r"shape \(90, 120, 4\)"),
        ({"shape": [2, 2], "dtype": "object", "data": b"\0" * 4}, None, "dtype 'object'"),
        ({"shape": [2, 2], "dtype": "float32", "data": b"\0" * 16}, None, "expected uint8"),
        ({"shape": [-1], "dtype": "uint8", "data": b""}, None, "non-negative"),
        ({"shape": [2], "dtype": "uint8"}, None, "lacks data"),
        ({"shape": [2], "dtype": "uint8", "data": "ab"}, None, "must be binary"),
        ([1, 2, 3], None, "must be a map"),
    ],
)
def test_bad_images_are_refused_with_a_clear_message(field: object, shape: tuple | None, match: str) -> None:
    with pytest.raises(ProtocolError, match=match) as info:
        decode_image(field, shape=shape)
    assert info.value.code == ErrorCode.BAD_ARGUMENT


@pytest.mark.parametrize(
    "body",
    [b"\xc1", msgpack.packb([1, 2, 3]), msgpack.packb(7), msgpack.packb({1: 2}), b"", b"\x81\xa1a"],
)
def test_bodies_that_are_not_string_keyed_maps_are_bad_messages(body: bytes) -> None:
    with pytest.raises(ProtocolError) as info:
        unpack(body)
    assert info.value.code == ErrorCode.BAD_MESSAGE


def test_blocking_framing_handles_partial_reads_and_limits() -> None:
    a, b = socket.socketpair()
    with a, b:
        message = {"id": 1, "op": "x", "blob": b"\x07" * 100_000}
        send_message(a, message)
        assert recv_message(b) == message
        # Dribble a message in one byte at a time: the reader must reassemble it.
        body = pack({"id": 2, "op": "y"})
        for byte in HEADER.pack(len(body)) + body:
            a.sendall(bytes([byte]))
        assert SocketReader(b).read() == {"id": 2, "op": "y"}
        a.sendall(HEADER.pack(2**32 - 1))
        with pytest.raises(ProtocolError) as info:
            recv_message(b, max_size=1024)
        assert info.value.code == ErrorCode.MESSAGE_TOO_LARGE


def test_reply_fields_cannot_overwrite_the_envelope() -> None:
    from protocol.envelope import ok_reply

    reply = ok_reply(7, {"id": 99, "ok": False, "error": {"code": "x"}, "frame": 1})
    assert reply == {"id": 7, "ok": True, "frame": 1}
