"""Serving policies over the openpi websocket protocol.

- ``protocol``: msgpack-numpy messages, byte-compatible with ``openpi_client.msgpack_numpy``.
- ``server``: :class:`~panovla_jax.serving.server.PolicyServer` (websockets, asyncio), metadata
  on connect, ``/healthz``, per-reply ``server_timing``, error replies that keep the connection.
- ``client``: :class:`~panovla_jax.serving.client.PolicyClient` (the same wire format, no numpy
  pin) and :class:`~panovla_jax.serving.client.ActionChunker` (openpi's action-chunk broker).
- ``robot_adapter``: the robot side of the control loop and the dry-run hardware adapter.

The observation schema and the policy itself are in ``panovla_jax.policy``.
"""
