"""An asyncio server base: one envelope for every op of every server of this project.

A server registers handlers by op name; each handler takes the connection's `Session` and the request map
and returns the reply's fields, or an awaitable of them. The base does the framing, the `hello` handshake,
errors as data, back-pressure, idle timeouts and graceful shutdown. A handler that raises answers
`internal` to its own client and nobody else notices.

Connections are `asyncio.Protocol`s rather than streams: a synchronous handler is answered straight from
`data_received`, with no task switch, which is what keeps a simulator step over TCP close to its
in-process cost. Requests on one connection are handled in order, one at a time; an async handler holds
its connection's queue (not the event loop) until it completes.
"""

from __future__ import annotations

import asyncio
import collections
import inspect
import signal
import socket
import ssl
import sys
import traceback
from collections import Counter
from collections.abc import Awaitable, Callable
from typing import Any

from protocol.codec import unpack
from protocol.envelope import PROTOCOL_VERSION, error_reply, field, ok_reply, parse_request
from protocol.errors import ErrorCode, ProtocolError
from protocol.framing import DEFAULT_MAX_MESSAGE, HEADER, frame, too_large
from protocol.security import is_loopback, token_matches

Reply = dict[str, Any] | None
Handler = Callable[[Any, dict[str, Any]], Reply | Awaitable[Reply]]

# The environment variable holding a predictor's control token, for the server (`--control-token`'s default)
# and for the agent, which sends it with `load_model`.
CONTROL_TOKEN_ENV = "ACTIVENAV_CONTROL_TOKEN"

# Close a connection with nothing sent, queued or running for this long (s); the servers' CLIs use it too.
DEFAULT_IDLE_TIMEOUT = 600.0

# Stop reading a connection when this many of its requests, or this many bytes of them, wait to be handled
# (pipelining clients); it is read again when half of that is left.
MAX_QUEUED_PER_CONNECTION = 64
MAX_QUEUED_BYTES = 32 * 2**20
# ... and all connections together: past this, a connection that adds to the queues is paused too, until the
# server's queued bytes are down to half of it.
MAX_SERVER_QUEUED_BYTES = 256 * 2**20
# Most connections a server holds at once; one more is answered `overloaded` and closed.
DEFAULT_MAX_CONNECTIONS = 512
# A connection that has not said hello this long after connecting is closed (s).
HELLO_TIMEOUT = 10.0
# One connection's queued requests are handled for at most this long (s) before the event loop turns to the
# others (round robin): 300 pipelined resets cannot hold everyone else's single step.
TURN_BUDGET_S = 0.002


def _event_loop_runner() -> Callable[[Awaitable[None]], None]:
    """uvloop where installed (it roughly halves the per-message cost of the event loop), else asyncio."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run  # type: ignore[return-value]
    return uvloop.run  # type: ignore[return-value]


class Session:
    """State of one connection. Servers subclass it; `close()` runs when the connection ends."""

    def __init__(self, peer: str) -> None:
        self.peer = peer
        self.client: str | None = None  # the name the client gave in hello
        self.greeted = False

    def close(self) -> None:
        """Release what the session holds. Called once, whatever ended the connection."""


class Server:
    """Base of every server: subclass, set `kind`/`version`, register ops, maybe override `new_session`."""

    kind = "server"
    version = "0.1.0"

    def __init__(
        self,
        *,
        max_message: int = DEFAULT_MAX_MESSAGE,
        idle_timeout: float = DEFAULT_IDLE_TIMEOUT,
        max_connections: int = DEFAULT_MAX_CONNECTIONS,
        hello_timeout: float = HELLO_TIMEOUT,
        tls: ssl.SSLContext | None = None,
        access_token: str | None = None,
    ) -> None:
        self.tls = tls  # `protocol.security.server_context`: every connection speaks TLS
        self.access_token = access_token or None  # every hello must carry it (`access_token`)
        self.max_message = max_message
        self.idle_timeout = idle_timeout
        self.max_connections = max_connections
        self.hello_timeout = hello_timeout
        self.ops: dict[str, Handler] = {}
        self.counters: Counter[str] = Counter()
        self.address: tuple[str, int] | None = None
        self._server: asyncio.base_events.Server | None = None
        self._connections: set[_Connection] = set()
        self._closing = False
        self.queued_bytes = 0  # requests read but not handled yet, all connections together
        self._starved: set[_Connection] = set()  # paused because the server's queues were full
        self.register("hello", self._hello)

    # --- extension points ---------------------------------------------------------------------------

    def register(self, op: str, handler: Handler) -> None:
        """Serve `op` with `handler(session, request) -> reply fields`; sync or async."""
        self.ops[op] = handler

    def new_session(self, peer: str) -> Session:
        """The state object for a new connection."""
        return Session(peer)

    def limits(self) -> dict[str, Any]:
        """What the `hello` reply advertises under `limits`; subclasses add their own."""
        return {
            "max_message": self.max_message,
            "idle_timeout_s": self.idle_timeout,
            "hello_timeout_s": self.hello_timeout,
            "max_connections": self.max_connections,
            "max_queued_requests": MAX_QUEUED_PER_CONNECTION,
            "max_queued_bytes": MAX_QUEUED_BYTES,
            "max_server_queued_bytes": MAX_SERVER_QUEUED_BYTES,
        }

    async def on_shutdown(self) -> None:
        """Hook for subclasses that hold resources beyond connections (worker threads, models)."""

    # --- lifecycle ------------------------------------------------------------------------------------

    async def start(self, host: str = "127.0.0.1", port: int = 0, *, reuse_port: bool = False) -> tuple[str, int]:
        """Bind and start accepting; returns the bound `(host, port)` (port 0 picks a free one)."""
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(
            lambda: _Connection(self), host, port, reuse_port=reuse_port or None, backlog=512, ssl=self.tls
        )
        sockname = self._server.sockets[0].getsockname()
        self.address = (sockname[0], sockname[1])
        if not is_loopback(self.address[0]) and self.tls is None and self.access_token is None:
            print(f"{self.kind}: bound to {self.address[0]}, beyond loopback, with neither TLS (--tls-cert, --tls-key) "
                  "nor an access token (--access-token): anyone who reaches it can use it, in the clear",
                  file=sys.stderr, flush=True)  # fmt: skip
        return self.address

    async def shutdown(self, grace: float = 10.0) -> None:
        """Stop accepting, let in-flight requests finish (up to `grace` seconds), close every connection."""
        self._closing = True
        if self._server is not None:
            self._server.close()
        closed = [conn.closed for conn in self._connections]
        for conn in list(self._connections):
            conn.close_when_idle()
        if closed:
            _, pending = await asyncio.wait(closed, timeout=grace)
            if pending:
                for conn in list(self._connections):
                    conn.abort()
        await self.on_shutdown()

    def run(self, host: str = "127.0.0.1", port: int = 0, *, reuse_port: bool = False, announce: bool = True) -> None:
        """Serve until SIGINT or SIGTERM. Prints `listening on HOST:PORT` as the first line on stdout."""

        async def main() -> None:
            bound_host, bound_port = await self.start(host, port, reuse_port=reuse_port)
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            if announce:
                print(f"listening on {bound_host}:{bound_port}", flush=True)
            await stop.wait()
            await self.shutdown()

        _event_loop_runner()(main())

    # --- requests -----------------------------------------------------------------------------------------

    def handle(self, session: Session, message: dict[str, Any]) -> dict[str, Any] | Awaitable[dict[str, Any]]:
        """Turn one request into its reply (or an awaitable of it). Never raises."""
        raw_id = message.get("id")
        request_id = raw_id if isinstance(raw_id, int) and not isinstance(raw_id, bool) else None
        op = "?"
        try:
            request_id, op = parse_request(message)
            if not session.greeted and op != "hello":
                raise ProtocolError(ErrorCode.NOT_READY, f"send 'hello' before '{op}'")
            handler = self.ops.get(op)
            if handler is None:
                raise ProtocolError(
                    ErrorCode.UNKNOWN_OP, f"unknown op '{op}'; this {self.kind} serves {sorted(self.ops)}"
                )
            result = handler(session, message)
            if inspect.isawaitable(result):
                return self._complete(session, request_id, op, result)
            self.counters["requests"] += 1
            return ok_reply(request_id, result)
        except Exception as exc:
            return self._failure(session, request_id, op, exc)

    async def _complete(self, session: Session, request_id: int, op: str, result: Awaitable[Reply]) -> dict[str, Any]:
        try:
            fields = await result
        except Exception as exc:
            return self._failure(session, request_id, op, exc)
        self.counters["requests"] += 1
        return ok_reply(request_id, fields)

    def _failure(self, session: Session, request_id: int | None, op: str, exc: Exception) -> dict[str, Any]:
        if isinstance(exc, ProtocolError):
            self.counters[f"error.{exc.code}"] += 1
            return error_reply(request_id, exc)
        self.counters["error.internal"] += 1
        print(f"{self.kind}: op '{op}' from {session.peer} failed:", file=sys.stderr)
        traceback.print_exception(exc, file=sys.stderr)
        message = f"'{op}' failed inside the server: {type(exc).__name__}: {exc}"
        return error_reply(request_id, ProtocolError(ErrorCode.INTERNAL, message))

    def _hello(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        version = field(request, "protocol", int)
        if version != PROTOCOL_VERSION:
            raise ProtocolError(
                ErrorCode.PROTOCOL_VERSION,
                f"this {self.kind} speaks protocol {PROTOCOL_VERSION}, the client asked for {version}; "
                "upgrade the older side",
            )
        session.client = field(request, "client", str)
        if self.access_token is not None and not token_matches(self.access_token, request.get("access_token")):
            self.counters["refused_tokens"] += 1
            raise ProtocolError(ErrorCode.NOT_ALLOWED, f"this {self.kind} wants an access token in hello "
                                "(field 'access_token'; clients send $ACTIVENAV_ACCESS_TOKEN)")  # fmt: skip
        session.greeted = True
        return {
            "server": self.kind,
            "version": self.version,
            "protocol": PROTOCOL_VERSION,
            "limits": self.limits(),
            "ops": sorted(self.ops),
        }


class _Connection(asyncio.Protocol):
    """One client: reassembles frames, handles requests in order, writes replies."""

    def __init__(self, server: Server) -> None:
        self.server = server
        self.loop = asyncio.get_running_loop()
        self.closed: asyncio.Future[None] = self.loop.create_future()
        self.transport: asyncio.Transport | None = None
        self.session: Session | None = None
        self.buffer = bytearray()
        # requests in order; a body that could not be read is queued as its error, to be answered in turn
        self.queue: collections.deque[dict[str, Any] | ProtocolError] = collections.deque()
        self.busy = False  # an async handler is running
        self.write_paused = False
        self.read_paused = False
        self.closing = False
        self.drain_then_close = False
        self.last_activity = self.loop.time()  # the last whole request received, or reply sent
        self.idle_timer: asyncio.TimerHandle | None = None
        self.sizes: collections.deque[int] = collections.deque()  # the queued requests' sizes in bytes
        self.queued_bytes = 0
        self.scheduled = False  # a `_process` turn is waiting in the event loop

    # transport callbacks

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        sock = transport.get_extra_info("socket")
        if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        peer = transport.get_extra_info("peername")
        if len(self.server._connections) >= self.server.max_connections:
            self.server.counters["error.overloaded"] += 1
            message = f"this {self.server.kind} holds {self.server.max_connections} connections, its maximum"
            self._send(error_reply(None, ProtocolError(ErrorCode.OVERLOADED, message)))
            self._close()
            return
        self.session = self.server.new_session(f"{peer[0]}:{peer[1]}" if peer else "?")
        self.server._connections.add(self)
        self.server.counters["connections"] += 1
        self.idle_timer = self.loop.call_later(min(self.server.hello_timeout, self.server.idle_timeout),
                                               self._check_idle)  # fmt: skip

    def data_received(self, data: bytes) -> None:
        if self.session is None or self.closing:
            return  # refused at connect, or closing: nothing more is read
        buffer = self.buffer
        buffer += data
        limit = self.server.max_message
        start = 0
        while len(buffer) - start >= HEADER.size:
            (length,) = HEADER.unpack_from(buffer, start)
            if length > limit:
                # The stream cannot be resynchronised after an oversize prefix: answer, then close.
                self._send(error_reply(None, too_large(length, limit)))
                self.server.counters["error.message_too_large"] += 1
                self.buffer = bytearray()
                self._close()
                return
            end = start + HEADER.size + length
            if len(buffer) < end:
                break
            with memoryview(buffer) as view:
                body = view[start + HEADER.size : end]
                self.last_activity = self.loop.time()  # a whole request: trickled bytes do not count
                self.queued_bytes += length
                self.server.queued_bytes += length
                self.sizes.append(length)
                try:
                    self.queue.append(unpack(body, limit))
                except ProtocolError as exc:
                    self.server.counters[f"error.{exc.code}"] += 1
                    self.queue.append(exc)
                finally:
                    body.release()
            start = end
        if start:
            del buffer[:start]
        over_server = self.server.queued_bytes > MAX_SERVER_QUEUED_BYTES
        if (
            len(self.queue) > MAX_QUEUED_PER_CONNECTION or self.queued_bytes > MAX_QUEUED_BYTES or over_server
        ) and not self.read_paused:
            self.read_paused = True
            self.transport.pause_reading()  # type: ignore[union-attr]
            if over_server:
                self.server._starved.add(self)
                self.server.counters["paused_for_server_queue"] += 1
        self._process()

    def eof_received(self) -> bool | None:
        self.close_when_idle()
        return True  # keep the transport open until our replies are written

    def connection_lost(self, exc: Exception | None) -> None:
        self.closing = True
        self.queue.clear()
        self.sizes.clear()
        self._unqueue(self.queued_bytes)
        self.server._starved.discard(self)
        if self.idle_timer is not None:
            self.idle_timer.cancel()
        self.server._connections.discard(self)
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                traceback.print_exc(file=sys.stderr)
        if not self.closed.done():
            self.closed.set_result(None)

    def pause_writing(self) -> None:
        self.write_paused = True

    def resume_writing(self) -> None:
        self.write_paused = False
        self._process()

    # request processing

    def _process(self) -> None:
        self.scheduled = False
        deadline = self.loop.time() + TURN_BUDGET_S
        while self.queue and not self.busy and not self.write_paused and not self.closing:
            if self.loop.time() > deadline:  # the others' turn: continue after what the loop has ready
                if not self.scheduled:
                    self.scheduled = True
                    self.loop.call_soon(self._process)
                return
            message = self.queue.popleft()
            self._unqueue(self.sizes.popleft())
            if isinstance(message, ProtocolError):
                self._send(error_reply(None, message))
                continue
            assert self.session is not None
            reply = self.server.handle(self.session, message)
            if isinstance(reply, dict):
                self._send(reply)
            else:
                self.busy = True
                self.loop.create_task(self._finish(reply))
                return
        self._maybe_resume()
        if (self.server._closing or self.drain_then_close) and not self.busy and not self.queue:
            self._close()

    def _unqueue(self, size: int) -> None:
        """`size` bytes of this connection's queue were handled (or dropped); wake the starved ones when the
        server's queues are down to half their limit."""
        self.queued_bytes -= size
        server = self.server
        server.queued_bytes -= size
        if server._starved and server.queued_bytes <= MAX_SERVER_QUEUED_BYTES // 2:
            starved, server._starved = server._starved, set()
            for conn in starved:
                conn._maybe_resume()

    def _maybe_resume(self) -> None:
        """Read this connection again if it was paused and its queue (and the server's) is down to half."""
        if (self.read_paused and len(self.queue) <= MAX_QUEUED_PER_CONNECTION // 2 and not self.closing
                and self.queued_bytes <= MAX_QUEUED_BYTES // 2 and self not in self.server._starved
                and self.server.queued_bytes <= MAX_SERVER_QUEUED_BYTES // 2):  # fmt: skip
            self.read_paused = False
            self.transport.resume_reading()  # type: ignore[union-attr]

    async def _finish(self, pending: Awaitable[dict[str, Any]]) -> None:
        reply = await pending
        self.busy = False
        if not self.closing:
            self._send(reply)
            self._process()

    def _send(self, message: dict[str, Any]) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        self.last_activity = self.loop.time()
        self.transport.writelines(frame(message))

    # closing

    def _check_idle(self) -> None:
        assert self.session is not None
        if not self.session.greeted and not self.closing:
            self.server.counters["hello_timeouts"] += 1
            self._close()
            return
        idle = self.loop.time() - self.last_activity
        if idle >= self.server.idle_timeout and not self.busy and not self.queue:
            self.server.counters["idle_timeouts"] += 1
            self._close()
        else:
            wait = max(self.server.idle_timeout - idle, 0.05)
            self.idle_timer = self.loop.call_later(wait, self._check_idle)

    def close_when_idle(self) -> None:
        """Finish what is queued or running, then close (shutdown, or the client sent EOF)."""
        self.drain_then_close = True
        if not self.busy and not self.queue:
            self._close()

    def _close(self) -> None:
        if not self.closing and self.transport is not None:
            self.closing = True
            self.transport.close()  # flushes what is buffered, then connection_lost

    def abort(self) -> None:
        """Drop the connection at once (shutdown grace exceeded)."""
        if self.transport is not None:
            self.transport.abort()
