"""Clients: a blocking `Client` for scripts and agents, an `AsyncClient` for many requests in flight.

Both say `hello` on connect, number their requests, and raise `ProtocolError` (with the server's code) for
an error reply. A peer that is not one of ours, or that goes away, is a clear `ConnectionError`.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import socket
import ssl
from typing import Any

from protocol.envelope import PROTOCOL_VERSION
from protocol.errors import ErrorCode, ProtocolError
from protocol.framing import (
    DEFAULT_MAX_MESSAGE,
    ConnectionClosed,
    SocketReader,
    read_message,
    send_message,
    write_message,
)
from protocol.security import access_token, client_context, speaks_tls


def parse_address(address: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """`"host:port"` or `":port"` or `"port"` → `(host, port)`; a clear ValueError otherwise."""
    host, sep, port = address.rpartition(":")
    if not sep:
        host, port = "", address
    host = host.strip("[]") or default_host
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"address {address!r} is not host:port with a port in 1..65535")
    return host, int(port)


def _check_hello(reply: dict[str, Any], address: str, expect: str | None) -> dict[str, Any]:
    if expect is not None and reply.get("server") != expect:
        raise ConnectionError(f"{address} is a {reply.get('server')!r} server, expected {expect!r}")
    return reply


def _hello(name: str, token: str | None) -> dict[str, Any]:
    token = token or access_token()
    return {"protocol": PROTOCOL_VERSION, "client": name, **({"access_token": token} if token else {})}


def _speaks_tls(address: str) -> str:
    return (f"{address} speaks TLS: connect with --tls-ca FILE (or $ACTIVENAV_TLS_CA) naming the CA that signed its "
            "certificate, or $ACTIVENAV_TLS=1 for the system's CAs")  # fmt: skip


def _tls_failure(address: str, exc: BaseException) -> str:
    if isinstance(exc, ssl.SSLCertVerificationError):
        return (f"TLS with {address} failed: its certificate did not verify ({exc.verify_message}); --tls-ca "
                "(or $ACTIVENAV_TLS_CA) must name the CA that signed it")  # fmt: skip
    reason = getattr(exc, "reason", None) or str(exc)
    return f"TLS with {address} failed: {reason} (does it speak TLS? a plaintext server does not answer in TLS)"


class Client:
    """A blocking connection to one server.

    `request(op, **fields)` sends and waits; `send()` + `receive(id)` pipeline several requests. Replies
    that arrive for other ids while waiting are kept until asked for.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        name: str = "client",
        timeout: float | None = 30.0,
        connect_timeout: float = 5.0,
        max_message: int = DEFAULT_MAX_MESSAGE,
        expect: str | None = None,
        tls: ssl.SSLContext | bool | None = True,
        access_token: str | None = None,
    ) -> None:
        """`tls`: a context, True for `security.client_context()` (TLS where `$ACTIVENAV_TLS_CA` or
        `$ACTIVENAV_TLS` asks for it), None or False for plaintext; `access_token` (default
        `$ACTIVENAV_ACCESS_TOKEN`) goes in `hello`."""
        self.address = f"{host}:{port}"
        self.label = f"the {expect} at {self.address}" if expect else self.address  # for messages
        self.max_message = max_message
        context = client_context() if tls is True else tls or None
        try:
            self.sock = socket.create_connection((host, port), timeout=connect_timeout)
        except OSError as exc:
            raise ConnectionError(f"cannot connect to {self.address}: {exc.strerror or exc}") from None
        if context is not None:
            try:
                self.sock = context.wrap_socket(self.sock, server_hostname=host)
            except (ssl.SSLError, OSError) as exc:
                self.sock.close()
                raise ConnectionError(_tls_failure(self.address, exc)) from None
        self.sock.settimeout(timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._reader = SocketReader(self.sock, max_message)
        self._ids = itertools.count(1)
        self._stash: dict[int, dict[str, Any]] = {}
        self._ops: dict[int, str] = {}  # the op of each request not answered yet
        try:
            self.server_info = _check_hello(self.request("hello", **_hello(name, access_token)), self.address, expect)
        except ConnectionError:
            self.sock.close()
            if context is None and speaks_tls(host, port):
                raise ConnectionError(_speaks_tls(self.address)) from None
            raise
        except BaseException:
            self.sock.close()
            raise
        self.label = f"the {self.server_info.get('server', 'server')} at {self.address}"

    @classmethod
    def connect(cls, address: str, **kwargs: Any) -> Client:
        """Connect to `"host:port"`."""
        host, port = parse_address(address)
        return cls(host, port, **kwargs)

    def send(self, op: str, **fields: Any) -> int:
        """Send one request without waiting; returns its id."""
        request_id = next(self._ids)
        try:
            send_message(self.sock, {"id": request_id, "op": op, **fields})
        except OSError as exc:
            raise ConnectionError(f"lost connection to {self.label} while sending '{op}': {exc}") from None
        self._ops[request_id] = op
        return request_id

    def receive(self, request_id: int) -> dict[str, Any]:
        """Wait for the reply to `request_id`; its fields on success, `ProtocolError` on an error reply."""
        while request_id not in self._stash:
            try:
                reply = self._reader.read()
            except TimeoutError:
                op = self._ops.get(request_id, "?")
                raise TimeoutError(f"no reply to '{op}' from {self.label} within {self.sock.gettimeout()} s (raise "
                                   "the client's timeout if the server is just slow)") from None  # fmt: skip
            except ConnectionClosed:
                raise ConnectionError(f"{self.label} closed the connection") from None
            except ProtocolError as exc:
                raise ConnectionError(f"{self.label} does not speak this protocol: {exc.message}") from None
            except OSError as exc:
                raise ConnectionError(f"lost connection to {self.label}: {exc}") from None
            reply_id = reply.get("id")
            if not isinstance(reply_id, int):
                # An error the server could not tie to a request (oversize or unreadable message).
                raise ProtocolError.from_wire(reply.get("error"))
            self._stash[reply_id] = reply
        reply = self._stash.pop(request_id)
        self._ops.pop(request_id, None)
        if not reply.get("ok"):
            raise ProtocolError.from_wire(reply.get("error"))
        return reply

    def request(self, op: str, **fields: Any) -> dict[str, Any]:
        """Send one request and wait for its reply."""
        return self.receive(self.send(op, **fields))

    def close(self) -> None:
        """Close the connection (idempotent)."""
        self.sock.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncClient:
    """An asyncio connection: any number of requests in flight, replies routed to their callers by id."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, address: str, max_message: int):
        self.address = address
        self.max_message = max_message
        self.server_info: dict[str, Any] = {}
        self._reader, self._writer = reader, writer
        self._ids = itertools.count(1)
        self._waiting: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._failure: BaseException | None = None
        self._pump = asyncio.get_running_loop().create_task(self._read_replies())

    @classmethod
    async def connect(
        cls,
        host: str,
        port: int,
        *,
        name: str = "client",
        connect_timeout: float = 5.0,
        max_message: int = DEFAULT_MAX_MESSAGE,
        expect: str | None = None,
        tls: ssl.SSLContext | bool | None = True,
        access_token: str | None = None,
    ) -> AsyncClient:
        """Open a connection and say hello (`tls` and `access_token` as for `Client`)."""
        address = f"{host}:{port}"
        context = client_context() if tls is True else tls or None
        try:
            async with asyncio.timeout(connect_timeout):
                reader, writer = await asyncio.open_connection(host, port, limit=2**16, ssl=context,
                                                               server_hostname=host if context else None)  # fmt: skip
        except ssl.SSLError as exc:
            raise ConnectionError(_tls_failure(address, exc)) from None
        except (OSError, TimeoutError) as exc:
            raise ConnectionError(f"cannot connect to {address}: {exc}") from None
        client = cls(reader, writer, address, max_message)
        try:
            client.server_info = _check_hello(await client.request("hello", **_hello(name, access_token)), address,
                                              expect)  # fmt: skip
        except ConnectionError:
            await client.close()
            if context is None and await asyncio.to_thread(speaks_tls, host, port):
                raise ConnectionError(_speaks_tls(address)) from None
            raise
        except BaseException:
            await client.close()
            raise
        return client

    async def request(self, op: str, *, timeout: float | None = 30.0, **fields: Any) -> dict[str, Any]:
        """Send one request and await its reply; `ProtocolError` on an error reply."""
        if self._failure is not None:
            raise ConnectionError(f"connection to {self.address} is gone: {self._failure}")
        request_id = next(self._ids)
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._waiting[request_id] = future
        try:
            write_message(self._writer, {"id": request_id, "op": op, **fields})
            await self._writer.drain()
            async with asyncio.timeout(timeout):
                reply = await future
        except OSError as exc:
            raise ConnectionError(f"lost connection to {self.address}: {exc}") from None
        except TimeoutError:
            raise TimeoutError(f"no reply to '{op}' from {self.address} within {timeout} s") from None
        finally:
            self._waiting.pop(request_id, None)
        if not reply.get("ok"):
            raise ProtocolError.from_wire(reply.get("error"))
        return reply

    async def _read_replies(self) -> None:
        try:
            while True:
                reply = await read_message(self._reader, self.max_message)
                reply_id = reply.get("id")
                if not isinstance(reply_id, int):
                    raise ProtocolError.from_wire(reply.get("error"))
                future = self._waiting.get(reply_id)
                if future is not None and not future.done():
                    future.set_result(reply)
        except (ConnectionClosed, OSError, ProtocolError, asyncio.CancelledError) as exc:
            if isinstance(exc, ProtocolError) and exc.code == ErrorCode.BAD_MESSAGE:
                exc = ConnectionError(f"{self.address} does not speak this protocol: {exc.message}")
            self._failure = exc if not isinstance(exc, asyncio.CancelledError) else ConnectionError("closed")
            for future in self._waiting.values():
                if not future.done():
                    failure = self._failure
                    future.set_exception(
                        failure if isinstance(failure, ProtocolError) else ConnectionError(f"{self.address}: {failure}")
                    )

    async def close(self) -> None:
        """Close the connection and fail whatever is still waiting."""
        self._pump.cancel()
        self._writer.close()
        with contextlib.suppress(OSError, asyncio.CancelledError):
            await self._writer.wait_closed()
