"""TensorBoard scalar event files, written without TensorFlow, torch or protobuf.

The agent never imports torch, and tensorboardX imports it as soon as it is installed, so the agent's
curves (`active`'s one point per iteration) are written by this module: an event file is a sequence of
TFRecords (`uint64 length`, masked CRC-32C of the length, the bytes, masked CRC-32C of the bytes), each an
`Event` protocol buffer — the first one names the file version, the rest carry `Summary` values with a tag
and a float. Only the few fields a scalar needs are encoded, by hand. TensorBoard (`tensorboard --logdir`)
and its `EventAccumulator` read them like any other event file (a test reads them back).
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Mapping

from protocol.atomicfile import atomic_write


def _crc32c_table() -> list[int]:
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli), as TFRecord uses."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked(data: bytes) -> bytes:
    crc = crc32c(data)
    return struct.pack("<I", (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF)


def record(data: bytes) -> bytes:
    """One TFRecord holding `data`."""
    length = struct.pack("<Q", len(data))
    return length + _masked(length) + data + _masked(data)


def _varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1  # int64 fields: negative numbers as ten bytes, as protobuf does
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited field (wire type 2)."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def event(wall_time: float, step: int, *, file_version: str | None = None,
          scalars: Mapping[str, float] | None = None) -> bytes:  # fmt: skip
    """An `Event` message: wall_time (1, double), step (2, int64), file_version (3) or summary (5) of
    `Value`s, each a tag (1) and a simple_value (2, float)."""
    out = b"\x09" + struct.pack("<d", wall_time) + b"\x10" + _varint(step)
    if file_version is not None:
        out += _field(3, file_version.encode())
    if scalars:
        values = b"".join(
            _field(1, _field(1, tag.encode()) + b"\x15" + struct.pack("<f", float(value)))
            for tag, value in scalars.items()
        )
        out += _field(5, values)
    return out


def write_scalars(directory: str, name: str, step: int, scalars: Mapping[str, float | None],
                  wall_time: float | None = None) -> str:  # fmt: skip
    """Write one event file `DIRECTORY/events.out.tfevents.NAME.activenav` holding `scalars` (None values left out)
    at `step`, atomically; the same `name` again replaces it (a re-made step is not counted twice).
    Returns its path."""
    wall_time = time.time() if wall_time is None else wall_time
    values = {k: float(v) for k, v in scalars.items() if v is not None and v != ""}
    data = record(event(wall_time, 0, file_version="brain.Event:2")) + record(event(wall_time, step, scalars=values))
    path = os.path.join(directory, f"events.out.tfevents.{name}.activenav")
    atomic_write(path, data)
    return path
