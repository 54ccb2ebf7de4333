"""The live Foxglove view of a fleet, bus-free: a Foxglove WebSocket server (the `foxglove-sdk` package's)
fed with samples, for `socnav view` (whose `ViewService` in `cli._view` is the `bus.BusService` around it).

`FoxgloveView.handle(key, payload, rx_ns)` takes every `socnav/...` sample into a `live.LiveScene`;
`publish()` (call it `rate` times a second) logs what changed to the server's JSON channels `/scene`
(foxglove.SceneUpdate, one entity namespace per robot), `/tf` (foxglove.FrameTransforms, world →
<fleet>/<robot>), `/metrics`, `/scores` (latest score and provisional score per robot) and `/events`
(foxglove.Log). Open it in Foxglove with "Open connection" → `ws://HOST:PORT` (the Foxglove WebSocket
protocol; foxglove-sdk 0.30 negotiates it as `foxglove.sdk.v1`), with the layout `deploy/foxglove-layout.json`.
"""

from __future__ import annotations

import time
from typing import Any

from socnav_stream.errors import SceneError
from socnav_stream.scene import foxglove as fx
from socnav_stream.scene.live import LiveScene

CHANNELS = ("/scene", "/tf", "/metrics", "/scores", "/events")


def _sdk() -> Any:
    try:
        import foxglove
    except ImportError:
        raise SceneError("socnav view needs the Foxglove SDK: pip install 'socnav-stream[view]'") from None
    return foxglove


class FoxgloveView:
    """A Foxglove WebSocket server showing a `LiveScene`. Not thread-safe: call it from one thread.

    host, port: where the server listens (port 0: any free port, see `port` after `start`)."""

    def __init__(self, *, host: str = "127.0.0.1", port: int = 8765, name: str = "socnav view") -> None:
        self.host, self.requested_port, self.name = host, port, name
        self.core = LiveScene()
        self._server: Any = None
        self._ctx: Any = None
        self._channels: dict[str, Any] = {}

    @property
    def port(self) -> int:
        """The port the server listens on (the requested one before `start`)."""
        return int(self._server.port) if self._server is not None else self.requested_port

    def start(self) -> FoxgloveView:
        """Create the channels and start the server; raises SceneError if the SDK is missing or the port busy."""
        foxglove = _sdk()
        self._ctx = foxglove.Context()  # keep it: channels of a collected context are not advertised
        for topic in CHANNELS:
            schema = foxglove.Schema(name=fx.TOPICS[topic], encoding="jsonschema",
                                     data=fx.schema_bytes(fx.TOPICS[topic]))
            self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json",
                                                     context=self._ctx)
        try:
            self._server = foxglove.start_server(name=self.name, host=self.host, port=self.requested_port,
                                                 context=self._ctx)
        except Exception as exc:  # the SDK raises its own error types (address in use, ...)
            self.stop()
            raise SceneError(f"cannot start the Foxglove server on {self.host}:{self.requested_port}: {exc}") \
                from None
        return self

    def handle(self, key: str, payload: bytes, rx_ns: int) -> bool:
        """Take one sample (key, payload bytes, receive wall time in ns); False if it was not usable."""
        return self.core.handle(key, payload, rx_ns)

    def publish(self, now_ns: int | None = None) -> int:
        """Log everything that changed since the last call; returns the number of messages."""
        msgs = self.core.flush(time.time_ns() if now_ns is None else now_ns)
        for topic, ns, msg in msgs:
            self._channels[topic].log(msg, log_time=ns)
        return len(msgs)

    def stop(self) -> None:
        """Stop the server and close the channels (idempotent)."""
        if self._server is not None:
            self._server.stop()
            self._server = None
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
        self._ctx = None
