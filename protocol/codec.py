"""msgpack with strict settings, and numpy arrays as `{"shape", "dtype", "data"}` maps.

Decoding never trusts the sender: a message must be one map with string keys, sizes are bounded, and an
array's byte length must match its shape and dtype before numpy sees it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import msgpack
import numpy as np

from protocol.errors import ErrorCode, ProtocolError, bad_argument

# dtypes an array may travel as; anything else is refused rather than guessed.
ARRAY_DTYPES = frozenset({"uint8", "int8", "int16", "int32", "int64", "float16", "float32", "float64"})
MAX_ARRAY_DIMS = 5
# Decoding cost bounded by what the bytes are for, not by how small msgpack can write them: a one-byte empty
# array becomes a Python list of ~60 bytes, so a message may hold at most this many maps and arrays
# (the largest legitimate one, a step_many reply for 256 environments, holds about 1,300) and arrays of at
# most MAX_ELEMENTS elements; msgpack itself refuses nesting deeper than its stack.
MAX_CONTAINERS = 65_536
MAX_ELEMENTS = 1 << 20


class _TooMany(Exception):
    pass


def pack(message: dict[str, Any]) -> bytes:
    """Serialise one message map. numpy arrays must already be encoded with `encode_image`."""
    return msgpack.packb(message, use_bin_type=True)


def unpack(body: bytes | bytearray | memoryview, max_size: int | None = None) -> dict[str, Any]:
    """Parse one message body; raise `ProtocolError(bad_message)` unless it is a map with string keys."""
    limit = max_size if max_size is not None else len(body)
    containers = 0

    def count(container: Any) -> Any:
        nonlocal containers
        containers += 1
        if containers > MAX_CONTAINERS:
            raise _TooMany
        return container

    try:
        message = msgpack.unpackb(
            body,
            raw=False,
            strict_map_key=True,
            max_bin_len=limit,
            max_str_len=limit,
            max_array_len=min(limit, MAX_ELEMENTS),
            max_map_len=min(limit, MAX_ELEMENTS),
            max_ext_len=0,
            list_hook=count,
            object_hook=count,
        )
    except _TooMany:
        message = f"a message holds at most {MAX_CONTAINERS} maps and arrays"
        raise ProtocolError(ErrorCode.BAD_MESSAGE, message) from None
    except Exception as exc:  # msgpack raises a zoo of types for garbage; all mean the same here.
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"body is not valid msgpack: {exc}") from None
    if not isinstance(message, dict):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"a message must be a msgpack map, got {type(message).__name__}")
    for key in message:
        if not isinstance(key, str):
            raise ProtocolError(ErrorCode.BAD_MESSAGE, f"message keys must be strings, got {key!r}")
    return message


def encode_image(array: np.ndarray) -> dict[str, Any]:
    """Encode an array (an RGB frame, or a batch of them) for the wire, without copying if contiguous."""
    if array.dtype.name not in ARRAY_DTYPES:
        raise bad_argument(f"cannot send dtype {array.dtype.name}; use one of {sorted(ARRAY_DTYPES)}")
    shape = list(array.shape)
    flat = np.ascontiguousarray(array).reshape(-1)  # a view when the array is already contiguous
    return {"shape": shape, "dtype": array.dtype.name, "data": memoryview(flat).cast("B")}


def decode_image(
    field: object,
    *,
    name: str = "image",
    shape: Sequence[int | None] | None = None,
    dtype: str | None = "uint8",
) -> np.ndarray:
    """Decode and validate an encoded array; the result is a read-only view of the message bytes.

    `shape` may hold `None` for a free dimension (`(None, 90, 120, 3)` for a batch). Every mismatch is a
    `bad_argument` error that names the field and what was expected.
    """
    if not isinstance(field, dict):
        raise bad_argument(f"{name} must be a map with shape, dtype and data, got {type(field).__name__}")
    missing = [key for key in ("shape", "dtype", "data") if key not in field]
    if missing:
        raise bad_argument(f"{name} lacks {', '.join(missing)}")
    got_shape, got_dtype, data = field["shape"], field["dtype"], field["data"]
    if (
        not isinstance(got_shape, list)
        or len(got_shape) > MAX_ARRAY_DIMS
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in got_shape)
    ):
        raise bad_argument(f"{name}.shape must be a list of at most {MAX_ARRAY_DIMS} non-negative ints")
    if got_dtype not in ARRAY_DTYPES:
        raise bad_argument(f"{name}.dtype {got_dtype!r} is not one of {sorted(ARRAY_DTYPES)}")
    if dtype is not None and got_dtype != dtype:
        raise bad_argument(f"{name} has dtype {got_dtype}, expected {dtype}")
    if shape is not None and (
        len(shape) != len(got_shape)
        or any(want is not None and want != got for want, got in zip(shape, got_shape, strict=True))
    ):
        want = tuple("N" if d is None else d for d in shape)
        raise bad_argument(f"{name} has shape {tuple(got_shape)}, expected {want}")
    if not isinstance(data, bytes | bytearray):
        raise bad_argument(f"{name}.data must be binary, got {type(data).__name__}")
    itemsize = np.dtype(got_dtype).itemsize
    expected = math.prod(got_shape) * itemsize  # exact: a shape of 2**60 is a mismatch, not an overflow
    if len(data) != expected:
        raise bad_argument(
            f"{name}.data has {len(data)} bytes, but shape {tuple(got_shape)} of {got_dtype} needs {expected}"
        )
    return np.frombuffer(data, dtype=got_dtype).reshape(got_shape)
