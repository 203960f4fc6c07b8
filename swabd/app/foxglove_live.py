"""Live Foxglove for ``swabd console`` (docs/console.md): foxglove-sdk's WebSocket server
(subprotocol ``foxglove.sdk.v1`` in SDK 0.30, the successor of ``foxglove.websocket.v1``: the
same advertise/subscribe operations and binary message frames) with one channel per live-feed
topic, named and typed as in the log (the feed's channel table: the log's topics and JSON
Schemas), so a layout made for a recorded MCAP log shows the live daemon too.

Its own :class:`foxglove.Context`: nothing else in the process logs to it. The SDK serves the
clients from its own (Rust) threads; :meth:`FoxgloveLive.publish` only hands it a message.
"""

from __future__ import annotations

from typing import Any

import foxglove

from swabd.log.schemas import schema_bytes


class FoxgloveLive:
    """A running Foxglove WebSocket server; :meth:`publish` per live-feed message."""

    def __init__(self, host: str, port: int, name: str = "swabd") -> None:
        self._context = foxglove.Context()
        self._server = foxglove.start_server(name=name, host=host, port=port, context=self._context)
        self.host = host
        self._channels: dict[str, foxglove.Channel] = {}

    @property
    def port(self) -> int:
        """The bound port (the configured one, or the one chosen for port 0)."""
        return int(self._server.port)

    def advertise(self, channels: dict[str, Any]) -> None:
        """One channel per topic of the feed's channel table (those already there are kept)."""
        for topic, entry in channels.items():
            if topic in self._channels:
                continue
            schema = foxglove.Schema(
                name=entry["schema_name"], encoding="jsonschema", data=schema_bytes(entry["schema"])
            )
            self._channels[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding="json", context=self._context
            )

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """One JSON-encoded message on ``topic`` (a topic not advertised is ignored)."""
        channel = self._channels.get(topic)
        if channel is not None:
            channel.log(data, log_time=log_time_ns)

    def stop(self) -> None:
        self._server.stop()
