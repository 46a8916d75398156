"""An asyncio websocket server speaking openpi's policy protocol, with one episode state per connection.

Protocol (openpi-client 0.1.2): on connect the server sends one binary msgpack metadata map; each binary
msgpack observation then gets one binary reply map with ``"actions"`` ``[horizon, action_dim]`` and
``"server_timing"``; a text frame is an error the client raises with. ``GET /healthz`` answers 200.

Decoding, validation and inference run in a thread pool, so the event loop keeps serving other robots
while one request computes and a client that reads slowly only stalls its own connection.
"""

from __future__ import annotations

import asyncio
import errno
import hmac
import logging
import signal
import socket
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from http import HTTPStatus
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from echo_vla.serve import codec
from echo_vla.serve.codec import ProtocolError
from echo_vla.serve.protocol import PolicyService
from echo_vla.serve.session import BoundaryConfig, Session

__all__ = ["ServerConfig", "PolicyServer", "BackgroundServer", "ListenError", "check_port_free"]

log = logging.getLogger("echo_vla.serve")

SHUTDOWN_REASON = "server shutting down"


class ListenError(OSError):
    """The server could not bind its address (port in use, no permission, unknown host)."""


def _listen_error(host: str, port: int, exc: OSError) -> ListenError:
    reason = exc.strerror or str(exc)
    hint = " (another server is using it: pick another --port, or --port 0 for a free one)" \
        if exc.errno == errno.EADDRINUSE else ""
    err = ListenError(f"cannot listen on {host}:{port}: {reason}{hint}")
    err.errno = exc.errno
    return err


def check_port_free(host: str, port: int) -> None:
    """Raise :class:`ListenError` now if ``host:port`` cannot be bound (checked again when serving starts)."""
    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        family, _, _, _, addr = infos[0]
        with socket.socket(family, socket.SOCK_STREAM) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio's server does
            sock.bind(addr)
    except OSError as exc:
        raise _listen_error(host, port, exc) from None


@dataclass
class ServerConfig:
    """Where and how to listen. Loopback unless told otherwise."""

    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    max_message_bytes: int = 16 * 2**20  # two 224x224x3 uint8 images are ~0.3 MB
    max_connections: int = 64  # further clients get HTTP 503 "too many connections"
    # A connection that sends nothing for this long is closed (1000, "idle timeout"), so clients that
    # connect and go quiet cannot hold every slot; None disables it. Pings do not count as messages.
    idle_timeout_s: float | None = 120.0
    # episode boundaries for clients that never send reset / episode_id (openpi's LIBERO example)
    boundaries: BoundaryConfig = field(default_factory=BoundaryConfig)
    workers: int = 16  # threads mostly wait on the batcher; one per robot keeps batches full
    shutdown_timeout_s: float = 10.0


class PolicyServer:
    """Serve a :class:`PolicyService` to openpi-compatible websocket clients."""

    def __init__(self, service: PolicyService, config: ServerConfig | None = None) -> None:
        self.service = service
        self.config = config or ServerConfig()
        self.port: int | None = None
        self._spec = service.observation_spec()
        self._pack_metadata()  # fail at start, not on the first connection, if it cannot be sent
        self._executor = ThreadPoolExecutor(max_workers=self.config.workers, thread_name_prefix="echo-serve")
        self._server: Server | None = None
        self._stopping: asyncio.Event | None = None
        self._open: set[ServerConnection] = set()
        self._busy: set[ServerConnection] = set()
        self.stats = {"connections": 0, "requests": 0, "errors": 0, "rejected": 0, "idle_closed": 0}

    # --- HTTP side: health and authentication -------------------------------------------------------
    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path.split("?", 1)[0] == "/healthz":
            return connection.respond(HTTPStatus.OK, "ok\n")
        if self._stopping is not None and self._stopping.is_set():
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, f"{SHUTDOWN_REASON}\n")
        if self.config.api_key:
            header = request.headers.get("Authorization")
            if header is None:
                self.stats["rejected"] += 1
                return connection.respond(
                    HTTPStatus.UNAUTHORIZED, "missing API key: send the header 'Authorization: Api-Key <key>'\n"
                )
            scheme, _, key = header.partition(" ")
            if scheme != "Api-Key" or not hmac.compare_digest(key.strip().encode(), self.config.api_key.encode()):
                self.stats["rejected"] += 1
                log.warning("refused %s: invalid API key", connection.remote_address)
                return connection.respond(HTTPStatus.UNAUTHORIZED, "invalid API key\n")
        if len(self._open) >= self.config.max_connections:
            self.stats["rejected"] += 1
            return connection.respond(
                HTTPStatus.SERVICE_UNAVAILABLE, f"too many connections (limit {self.config.max_connections})\n"
            )
        return None

    # --- one websocket connection --------------------------------------------------------------------
    def _pack_metadata(self) -> bytes:
        meta = dict(self.service.metadata())
        meta.setdefault("episode_boundaries", self.config.boundaries.describe())
        return codec.pack(meta)

    def _respond(self, session: Session, raw: bytes | str) -> bytes | str:
        """Worker thread: one frame in, one frame out (binary reply or text error)."""
        try:
            return codec.pack(session.handle(raw))
        except ProtocolError as exc:
            session.errors += 1
            return f"invalid request: {exc}"
        except ValueError as exc:  # a policy refusing its input
            session.errors += 1
            return f"invalid observation: {exc}"
        except Exception as exc:  # keep serving; the policy contract leaves episode state untouched
            session.errors += 1
            log.error("%s: inference failed\n%s", session.label, traceback.format_exc())
            return f"internal error: {type(exc).__name__}: {exc}"

    async def _handler(self, conn: ServerConnection) -> None:
        assert self._stopping is not None
        loop = asyncio.get_running_loop()
        # Opening a session builds per-robot state (an EchoMemory view): off the loop, like inference.
        policy = await loop.run_in_executor(self._executor, self.service.open_session)
        # built per connection: the memory counts and version move as robots commit and the bank consolidates
        metadata = await loop.run_in_executor(self._executor, self._pack_metadata)
        session = Session(policy, self._spec, label=f"{conn.remote_address}", boundaries=self.config.boundaries)
        self._open.add(conn)
        self.stats["connections"] += 1
        log.info("%s: connected", session.label)
        try:
            await conn.send(metadata)
            while True:
                try:
                    # recv() is cancellation-safe: a timeout loses no message
                    raw = await asyncio.wait_for(conn.recv(), self.config.idle_timeout_s)
                except asyncio.TimeoutError:  # noqa: UP041 - distinct from TimeoutError before Python 3.11
                    self.stats["idle_closed"] += 1
                    log.info("%s: idle for %.0f s, closing", session.label, self.config.idle_timeout_s)
                    await conn.close(1000, f"idle timeout: no message for {self.config.idle_timeout_s:g} s")
                    break
                received = time.perf_counter()
                self._busy.add(conn)
                if self._stopping.is_set():
                    self.stats["rejected"] += 1
                    await conn.send(f"{SHUTDOWN_REASON}: request rejected")
                    break
                reply = await loop.run_in_executor(self._executor, self._respond, session, raw)
                await conn.send(reply)
                session.sent(received)
                self.stats["requests"] += 1
                self.stats["errors"] += isinstance(reply, str)
                self._busy.discard(conn)
                if self._stopping.is_set():
                    break
        except ConnectionClosed:
            pass
        finally:
            self._busy.discard(conn)
            self._open.discard(conn)
            # An episode cut off by a disconnect never passed its check: discard its pending memories.
            try:
                await loop.run_in_executor(self._executor, session.close)
            except Exception:
                log.error("%s: closing the episode failed\n%s", session.label, traceback.format_exc())
            if self._stopping.is_set():
                await conn.close(1001, SHUTDOWN_REASON)
            log.info("%s: disconnected after %d requests (%d errors)", session.label, session.requests, session.errors)

    # --- lifecycle -------------------------------------------------------------------------------------
    async def start(self) -> int:
        """Bind and start accepting; returns the bound port (useful with port 0)."""
        self._stopping = asyncio.Event()
        try:
            self._server = await serve(
                self._handler,
                self.config.host,
                self.config.port,
                process_request=self._process_request,
                compression=None,
                max_size=self.config.max_message_bytes,
                server_header="echo-vla",
            )
        except OSError as exc:
            raise _listen_error(self.config.host, self.config.port, exc) from None
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("serving on ws://%s:%d", self.config.host, self.port)
        return self.port

    def request_stop(self) -> None:
        """Begin a graceful shutdown (safe to call from a signal handler on the loop)."""
        if self._stopping is not None:
            self._stopping.set()

    async def _shutdown(self) -> None:
        assert self._server is not None
        log.info("shutting down: %d connection(s), %d busy", len(self._open), len(self._busy))
        self._server.close(close_connections=False)  # stop accepting; open handlers keep running
        # Idle connections close now; busy ones finish the request in flight, send its reply, then close.
        for conn in list(self._open - self._busy):
            asyncio.create_task(conn.close(1001, SHUTDOWN_REASON))
        try:
            await asyncio.wait_for(self._server.wait_closed(), self.config.shutdown_timeout_s)
        except TimeoutError:
            log.warning("shutdown timeout: closing %d connection(s) that are still busy", len(self._open))
            for conn in list(self._open):
                conn.transport.abort()
            await self._server.wait_closed()
        self._executor.shutdown(wait=True)
        self.service.close()
        log.info("shut down: %s", self.stats)

    async def serve_until_stopped(self, on_ready: Callable[[int], Any] | None = None) -> None:
        port = await self.start()
        if on_ready is not None:
            on_ready(port)
        assert self._stopping is not None
        await self._stopping.wait()
        await self._shutdown()

    def run(self, on_ready: Callable[[int], Any] | None = None) -> None:
        """Blocking entry point; SIGTERM and SIGINT shut down gracefully."""

        async def main() -> None:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self.request_stop)
            await self.serve_until_stopped(on_ready)

        asyncio.run(main())


class BackgroundServer:
    """Run a :class:`PolicyServer` on its own event-loop thread (tests, benchmarks, notebooks).

    ``with BackgroundServer(service, ServerConfig(port=0)) as srv: PolicyClient(srv.url)``; leaving the
    block shuts the server down gracefully, exactly as SIGTERM does.
    """

    def __init__(self, service: PolicyService, config: ServerConfig | None = None) -> None:
        import threading

        self.server = PolicyServer(service, config)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="echo-serve-loop", daemon=True)

    def _main(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            await self.server.serve_until_stopped(lambda _port: self._ready.set())

        try:
            asyncio.run(main())
        except BaseException as exc:  # surfaced to the caller of start()
            self._error = exc
            self._ready.set()

    @property
    def url(self) -> str:
        return f"ws://{self.server.config.host}:{self.server.port}"

    def start(self) -> BackgroundServer:
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise RuntimeError(f"server failed to start: {self._error}") from self._error
        return self

    def stop(self, timeout: float = 30.0) -> None:
        if self._loop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self.server.request_stop)
        self._thread.join(timeout)

    def __enter__(self) -> BackgroundServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
