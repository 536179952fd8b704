"""Run a `Server` on its own event loop in a background thread (tests, notebooks, embedding)."""

from __future__ import annotations

import asyncio
import threading

from protocol.server import Server


class ServerThread:
    """`with ServerThread(server) as (host, port): ...` serves on 127.0.0.1 and shuts down on exit."""

    def __init__(self, server: Server, host: str = "127.0.0.1", port: int = 0) -> None:
        self.server = server
        self._host, self._port = host, port
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name=f"{server.kind}-server", daemon=True)
        self.address: tuple[str, int] | None = None

    def start(self) -> tuple[str, int]:
        """Start serving; returns the bound address."""
        self._thread.start()
        future = asyncio.run_coroutine_threadsafe(self.server.start(self._host, self._port), self._loop)
        self.address = future.result(timeout=10)
        return self.address

    def stop(self, grace: float = 5.0) -> None:
        """Shut the server down gracefully and stop the thread."""
        if self._loop.is_running():
            asyncio.run_coroutine_threadsafe(self.server.shutdown(grace), self._loop).result(timeout=grace + 5)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5)
        self._loop.close()

    def __enter__(self) -> tuple[str, int]:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
