"""Length-prefixed frames: a 4-byte unsigned big-endian length N, then N bytes of body.

The receiver checks N against its limit before reading a byte of the body, so a hostile prefix such as
0xFFFFFFFF costs nothing. A stream cannot be resynchronised after a bad prefix: the connection must close.
"""

from __future__ import annotations

import asyncio
import socket
import struct
from typing import Any

from protocol.codec import pack, unpack
from protocol.errors import ErrorCode, ProtocolError

HEADER = struct.Struct(">I")
# A batch of 64 RGB frames at 160x120 (3.7 MB) with room for the envelope; servers may set their own.
DEFAULT_MAX_MESSAGE = 8 * 1024 * 1024


class ConnectionClosed(ConnectionError):
    """The peer closed the stream; `partial` tells whether it did so in the middle of a message."""

    def __init__(self, partial: bool) -> None:
        self.partial = partial
        super().__init__("peer closed the connection" + (" mid-message" if partial else ""))


def too_large(length: int, limit: int) -> ProtocolError:
    """The error for a length prefix over the limit."""
    return ProtocolError(
        ErrorCode.MESSAGE_TOO_LARGE, f"message of {length} bytes is over this receiver's limit of {limit} bytes"
    )


SMALL_MESSAGE = 65536  # below this, header and body go out as one buffer (one system call)


def frame(message: dict[str, Any]) -> list[bytes]:
    """One message as the buffers to write in order: header and body joined when small, else apart
    (joining would copy a large body only to save a system call)."""
    body = pack(message)
    header = HEADER.pack(len(body))
    return [header + body] if len(body) < SMALL_MESSAGE else [header, body]


# --- blocking sockets -------------------------------------------------------------------------------


def send_message(sock: socket.socket, message: dict[str, Any]) -> None:
    """Write one message; handles partial writes."""
    for chunk in frame(message):
        sock.sendall(chunk)


def _recv_exact(sock: socket.socket, n: int, started: bool) -> bytearray:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise ConnectionClosed(partial=started or got > 0)
        got += k
    return buf


def recv_message(sock: socket.socket, max_size: int = DEFAULT_MAX_MESSAGE) -> dict[str, Any]:
    """Read one message; raises `ConnectionClosed`, or `ProtocolError` for an oversize or bad body."""
    (length,) = HEADER.unpack(_recv_exact(sock, HEADER.size, started=False))
    if length > max_size:
        raise too_large(length, max_size)
    return unpack(_recv_exact(sock, length, started=True), max_size)


class SocketReader:
    """Buffered message reader for a blocking socket: one `recv` usually brings header and body together.

    Saves a system call per message over `recv_message`, which matters at tens of thousands of messages
    per second. Not thread-safe; one reader per socket.
    """

    def __init__(self, sock: socket.socket, max_size: int = DEFAULT_MAX_MESSAGE, chunk: int = 1 << 18) -> None:
        self.sock = sock
        self.max_size = max_size
        self.chunk = chunk
        self.buffer = bytearray()
        self._scratch = bytearray(chunk)

    def _fill(self, need: int) -> None:
        while len(self.buffer) < need:
            with memoryview(self._scratch) as scratch:
                k = self.sock.recv_into(scratch)
                if k == 0:
                    raise ConnectionClosed(partial=bool(self.buffer))
                self.buffer += scratch[:k]

    def read(self) -> dict[str, Any]:
        """The next message."""
        self._fill(HEADER.size)
        (length,) = HEADER.unpack_from(self.buffer)
        if length > self.max_size:
            raise too_large(length, self.max_size)
        end = HEADER.size + length
        self._fill(end)
        with memoryview(self.buffer) as view, view[HEADER.size : end] as body:
            message = unpack(body, self.max_size)
        del self.buffer[:end]
        return message


# --- asyncio streams --------------------------------------------------------------------------------


async def read_message(reader: asyncio.StreamReader, max_size: int = DEFAULT_MAX_MESSAGE) -> dict[str, Any]:
    """Read one message from a stream; same errors as `recv_message`."""
    try:
        header = await reader.readexactly(HEADER.size)
    except asyncio.IncompleteReadError as exc:
        raise ConnectionClosed(partial=bool(exc.partial)) from None
    (length,) = HEADER.unpack(header)
    if length > max_size:
        raise too_large(length, max_size)
    try:
        body = await reader.readexactly(length)
    except asyncio.IncompleteReadError:
        raise ConnectionClosed(partial=True) from None
    return unpack(body, max_size)


def write_message(writer: asyncio.StreamWriter, message: dict[str, Any]) -> None:
    """Queue one message on a stream; the caller awaits `writer.drain()` for back-pressure."""
    writer.writelines(frame(message))
