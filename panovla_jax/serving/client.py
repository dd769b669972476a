"""A blocking client of the policy server, on the same wire format as openpi-client.

Behaves like ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` (connect, read the
metadata, ``infer(obs) -> dict``) without its numpy < 2 pin, and raises :class:`ServerError`
carrying the server's message when a request is refused. A request may carry a deadline
(``timeout``): past it :class:`RequestTimeout` is raised and the connection is closed, because a
late reply would otherwise be taken for the answer to the next request. Also here:
:class:`ActionChunker`, the action-chunk broker of openpi's runtime (one policy query per
``steps_per_chunk`` control steps, the chunk's actions executed in order).
"""

from __future__ import annotations

import inspect
import time

import numpy as np
import websockets
from websockets.sync.client import connect

from panovla_jax.serving import protocol

# websockets >= 17.4 wants connect() as a context manager unless told this object is kept.
_LEGACY = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}


def open_connection(uri: str, **kwargs):
    """A websockets sync connection kept open until ``.close()`` (no context manager)."""
    return connect(uri, compression=None, max_size=None, **_LEGACY, **kwargs)


class ServerError(RuntimeError):
    """The server answered a request with an error message (the connection stays usable)."""


class RequestTimeout(TimeoutError):
    """No reply before the request's deadline; the connection is closed (open a new client)."""


class PolicyClient:
    """One connection to a policy server. ``uri``: ``ws://host:port``.

    Retries the connection until ``connect_timeout`` seconds have passed (a server may still
    be warming up), as openpi's client waits for its server. ``open_timeout`` bounds one attempt
    (the handshake and the metadata message): a hung server is not waited on forever.
    """

    def __init__(self, uri: str, *, connect_timeout: float = 30.0, open_timeout: float = 10.0):
        if not uri.startswith(("ws://", "wss://")):
            uri = f"ws://{uri}"
        self.uri = uri
        deadline = time.monotonic() + connect_timeout
        while True:
            ws = None
            try:
                ws = open_connection(uri, open_timeout=open_timeout)
                first = ws.recv(timeout=open_timeout)
                self._ws = ws
                break
            except (OSError, websockets.InvalidHandshake, websockets.ConnectionClosed):
                # OSError covers refused connections and TimeoutError (a hung server).
                if ws is not None:
                    ws.close()
                if time.monotonic() + 0.2 > deadline:
                    raise ConnectionError(f"no policy server at {uri}") from None
                time.sleep(0.2)
        self._packer = protocol.Packer()
        self.metadata = protocol.unpackb(first)

    def get_server_metadata(self) -> dict:
        return self.metadata

    def send_raw(self, message: bytes | str, *, timeout: float | None = None):
        """Send one message as is and return the decoded reply (raises ServerError on text).

        ``timeout``: seconds to wait for the reply (None: forever); past it the connection is
        closed and :class:`RequestTimeout` raised. A lost connection raises
        ``websockets.ConnectionClosed``.
        """
        self._ws.send(message)
        try:
            reply = self._ws.recv(timeout=timeout)
        except TimeoutError:
            self.abort()
            raise RequestTimeout(f"no reply from {self.uri} within {timeout:.3g} s") from None
        if isinstance(reply, str):
            raise ServerError(reply)
        return protocol.unpackb(reply)

    def infer(self, obs: dict, *, timeout: float | None = None) -> dict:
        """One observation → the server's reply (``actions`` [H, 17], timings).

        ``timeout``: the request's deadline in seconds (see :meth:`send_raw`).
        """
        return self.send_raw(self._packer.pack(obs), timeout=timeout)

    def reset(self) -> None:
        """Nothing to reset: the server keeps no per-episode state (openpi's interface)."""

    def close(self) -> None:
        self._ws.close()

    def abort(self) -> None:
        """Drop the connection without the closing handshake (a hung server would never
        answer it)."""
        self._ws.close_socket()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ActionChunker:
    """openpi's ActionChunkBroker semantics: query the policy when the current chunk is used up,
    then return its actions one per control step, ``steps_per_chunk`` of them.

    ``policy``: anything with ``infer(obs) -> {"actions": [H, d], ...}`` (our client or
    openpi's). :attr:`needs_observation` says whether the next :meth:`next_action` queries it,
    so callers can skip reading cameras on the other steps.
    """

    def __init__(self, policy, steps_per_chunk: int):
        if steps_per_chunk < 1:
            raise ValueError(f"steps_per_chunk must be >= 1, got {steps_per_chunk}")
        self.policy = policy
        self.steps_per_chunk = int(steps_per_chunk)
        self._chunk: np.ndarray | None = None  # [H, d]
        self._step = 0
        self.last_reply: dict | None = None  # the latest policy reply (timings)

    @property
    def needs_observation(self) -> bool:
        return self._chunk is None

    def next_action(self, obs: dict | None) -> np.ndarray:
        """The action [d] of this control step; ``obs`` is used only when a query is due."""
        if self._chunk is None:
            if obs is None:
                raise ValueError("a new chunk is due: next_action needs an observation")
            reply = self.policy.infer(obs)
            chunk = np.asarray(reply["actions"])
            if chunk.ndim != 2 or chunk.shape[0] < self.steps_per_chunk:
                raise ValueError(
                    f"policy returned actions of shape {chunk.shape}; need [H >= "
                    f"{self.steps_per_chunk}, d] for {self.steps_per_chunk} steps per chunk"
                )
            self._chunk, self._step, self.last_reply = chunk, 0, reply
        action = self._chunk[self._step]
        self._step += 1
        if self._step >= self.steps_per_chunk:
            self._chunk = None
        return action

    def reset(self) -> None:
        self._chunk, self._step = None, 0
        self.policy.reset()
