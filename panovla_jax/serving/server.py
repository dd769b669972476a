"""A websocket policy server that speaks the openpi protocol.

Compatible with ``openpi_client.websocket_client_policy.WebsocketClientPolicy``:

1. On connect the server sends the policy's metadata (one binary msgpack-numpy message).
2. Each binary message from the client is an observation; the reply is a binary message
   ``{"actions": f32 [H, 17], "policy_timing": {...}, "server_timing": {"infer_ms",
   "decode_ms", "prev_total_ms" (from the second reply on)}}``.
3. A request that cannot be served gets a TEXT message instead, naming the problem
   (``undecodable message: ...``, ``invalid observation: ...``, ``inference failed: ...``).
   openpi's client raises it as a RuntimeError. Unlike openpi's server, the connection stays
   open: the client may send its next observation right away. Nothing of a failed request is
   kept (the policy holds no per-request state; a connection's ``prev_total_ms`` counts
   successful replies only). A message over ``max_message_bytes`` is the one exception: the
   websocket layer closes that connection (code 1009), the server goes on.
4. ``GET /healthz`` over plain HTTP on the same port answers ``200 OK`` (the server listens
   only once the policy is warm).

Nothing that grows with a message runs on the event loop: decoding, validation, inference and
the reply's encoding run on a pool of inference threads, so a huge message or a slow request
never stalls other connections, pings or health checks. Messages over ``max_message_bytes``
are refused by the websocket layer from the frame header, and the socket is dropped at once,
so the payload is never read; the cap is in the metadata (``max_message_bytes``). A client
that disconnects mid-request only loses its own reply. Prompts are never logged.

The metadata sent to clients carries no absolute paths of the server's machine: a string that
is an absolute path is sent as its last component (:func:`public_metadata`). Each reply's
``server_timing`` has ``clamped_values``: how many action values the policy's clamp into the
robot's limits changed (``panovla_jax.policy``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import http
import logging
import os
import threading
import time
import typing

import websockets
from websockets.asyncio.server import ServerConnection, serve

from panovla_jax.policy import ObservationError
from panovla_jax.serving import protocol

log = logging.getLogger(__name__)

HEALTH_PATH = "/healthz"
# Incoming messages larger than this close the connection (code 1009): three full-HD local views
# and a 4096 x 8192 panorama (~118 MB raw) fit; a 200 MB message does not.
DEFAULT_MAX_MESSAGE_BYTES = 128 * 2**20


def public_metadata(value):
    """A metadata tree with every absolute path string replaced by its last component."""
    if isinstance(value, dict):
        return {k: public_metadata(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [public_metadata(v) for v in value]
    if isinstance(value, str) and (os.path.isabs(value) or value.startswith("~")):
        return os.path.basename(value.rstrip("/")) or value
    return value


class ServedPolicy(typing.Protocol):
    """What the server needs of a policy (``panovla_jax.policy.Policy`` is one)."""

    def validate(self, obs) -> dict: ...

    def infer(self, obs) -> dict: ...


@dataclasses.dataclass
class ServerStats:
    """Counters of a running server (read them from any thread)."""

    connections: int = 0  # connections accepted so far
    open_connections: int = 0  # connections open now
    replies: int = 0  # successful replies sent
    errors: int = 0  # error replies sent (bad input or failed inference)
    dropped_replies: int = 0  # replies whose client had gone before they were ready


class PolicyServer:
    """Serves one policy over websockets (asyncio; see the module docstring for the protocol).

    Args:
      policy: the policy (``validate`` and ``infer``).
      host, port: where to listen; port 0 picks a free port (see :attr:`port` once running).
      metadata: sent to every client on connect (msgpack-encodable values only).
      workers: inference threads. One device runs one computation at a time, but a second
        thread overlaps one request's host-side transforms with another's device time.
      max_message_bytes: the largest observation message accepted.
    """

    def __init__(
        self,
        policy: ServedPolicy,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        metadata: dict | None = None,
        workers: int = 2,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.policy = policy
        self.host = host
        self.requested_port = int(port)
        self.port: int | None = None  # the bound port, once listening
        public = public_metadata(dict(metadata or {}))
        public["max_message_bytes"] = int(max_message_bytes)
        self._metadata = protocol.packb(public)  # fails early if not encodable
        self._workers = workers
        self._max_message_bytes = max_message_bytes
        self.stats = ServerStats()
        self._stats_lock = threading.Lock()

    @property
    def address(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _count(self, **deltas: int) -> None:
        with self._stats_lock:
            for name, delta in deltas.items():
                setattr(self.stats, name, getattr(self.stats, name) + delta)

    # -- HTTP ----------------------------------------------------------------------------
    @staticmethod
    def _process_request(connection: ServerConnection, request):
        if request.path == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None  # go on with the websocket handshake

    # -- one connection ------------------------------------------------------------------
    async def _handle(self, ws: ServerConnection) -> None:
        loop = asyncio.get_running_loop()
        self._count(connections=1, open_connections=1)
        peer = ws.remote_address
        log.info("client %s connected", peer)
        prev_total_ms = None
        try:
            await ws.send(self._metadata)
            while True:
                message = await ws.recv()
                start = time.perf_counter()
                reply, ok = await self._answer(loop, message, start, prev_total_ms)
                try:
                    await ws.send(reply)
                except websockets.ConnectionClosed:
                    self._count(dropped_replies=1)
                    raise
                if ok:
                    prev_total_ms = (time.perf_counter() - start) * 1000.0
                    self._count(replies=1)
                else:
                    self._count(errors=1)
        except websockets.ConnectionClosed as e:
            if e.sent is not None and e.sent.code == websockets.CloseCode.MESSAGE_TOO_BIG:
                # Drop the socket: websockets would otherwise read (and discard) the rest of
                # the oversized message on the event loop until the client stops sending.
                ws.transport.abort()
                log.warning("client %s sent a message over %d bytes; dropped", peer,
                            self._max_message_bytes)  # fmt: skip
        finally:
            self._count(open_connections=-1)
            log.info("client %s disconnected", peer)

    def _serve(self, message: bytes, start: float, prev_total_ms) -> tuple[bytes | str, bool]:
        """On an inference thread, one request from its bytes to its reply's: (packed reply,
        True), or (the error text, False). One hand-off from the event loop per request: a
        second one (decoding on its own thread) cost as much as the decoding itself."""
        try:
            obs = protocol.unpackb(message)
            self.policy.validate(obs)
        except protocol.DecodeError as e:
            return f"undecodable message: {e}", False
        except ObservationError as e:
            return f"invalid observation: {e}", False
        decoded = time.perf_counter()
        try:
            result = self.policy.infer(obs)
        except ObservationError as e:
            return f"invalid observation: {e}", False
        except Exception as e:  # the policy failed; the server and the connection go on
            log.exception("inference failed")
            return f"inference failed: {type(e).__name__}: {e}", False
        done = time.perf_counter()
        timing = {
            "infer_ms": (done - decoded) * 1000.0,
            "decode_ms": (decoded - start) * 1000.0,
        }
        if prev_total_ms is not None:
            timing["prev_total_ms"] = prev_total_ms
        reply = dict(result)
        timing["clamped_values"] = int(reply.pop("clamped_values", 0))
        reply["server_timing"] = timing
        try:
            return protocol.packb(reply), True
        except (TypeError, ValueError) as e:
            log.exception("cannot encode a reply")
            return f"inference failed: cannot encode the reply: {e}", False

    async def _answer(self, loop, message, start: float, prev_total_ms):
        """(reply, ok): packed bytes for a served request, else the error text."""
        if isinstance(message, str):
            return "undecodable message: expected a binary msgpack message, got text", False
        return await loop.run_in_executor(self._executor, self._serve, message, start,
                                          prev_total_ms)  # fmt: skip

    # -- running -------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event | None = None, ready=None) -> None:
        """Serve until ``stop`` is set (forever when None); ``ready(server)`` once listening."""
        self._executor = concurrent.futures.ThreadPoolExecutor(
            self._workers, thread_name_prefix="policy"
        )
        try:
            async with serve(
                self._handle,
                self.host,
                self.requested_port,
                process_request=self._process_request,
                compression=None,
                max_size=self._max_message_bytes,
            ) as server:
                self.port = server.sockets[0].getsockname()[1]
                log.info("serving on %s", self.address)
                if ready is not None:
                    ready(self)
                if stop is None:
                    await server.serve_forever()
                else:
                    await stop.wait()
        finally:
            self._executor.shutdown(wait=True, cancel_futures=True)

    def serve_forever(self, ready=None) -> None:
        """Blocking: serve until interrupted (Ctrl-C or SIGTERM)."""
        import signal

        async def main():
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            await self.run(stop, ready)

        asyncio.run(main())


class ServerThread:
    """A :class:`PolicyServer` on its own event loop in a background thread (tests, benchmarks,
    closed-loop runs in one process). ``with ServerThread(server) as s: s.address``."""

    def __init__(self, server: PolicyServer, *, start_timeout: float = 60.0):
        self.server = server
        self._start_timeout = start_timeout
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="policy-server", daemon=True)

    def _main(self) -> None:
        async def main():
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            await self.server.run(self._stop, ready=lambda _: self._ready.set())

        try:
            asyncio.run(main())
        except BaseException as e:  # reported to the starting thread
            self._error = e
            self._ready.set()

    def start(self) -> ServerThread:
        self._thread.start()
        if not self._ready.wait(self._start_timeout):
            raise TimeoutError(f"policy server did not start within {self._start_timeout} s")
        if self._error is not None:
            raise RuntimeError(f"policy server failed to start: {self._error}") from self._error
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join()

    @property
    def address(self) -> str:
        return self.server.address

    @property
    def port(self) -> int:
        return self.server.port

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
