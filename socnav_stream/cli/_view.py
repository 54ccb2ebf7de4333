"""`ViewService`: the bus side of `socnav view` (kept apart so that building the parser skips `bus.service`)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from socnav_stream.bus.service import BusService, Inbound


class ViewService(BusService):
    """`socnav view` on one Zenoh session: the `scene.view.FoxgloveView` fed by a subscription.

    session: an open Zenoh session; key_expr: what to show (e.g. `socnav/fleetA/**`); host, port: where the
    WebSocket server listens (port 0: any free port, see `port`); rate: scene updates per second. Samples
    are best-effort (one bulk queue): a view must never slow the fleet down."""

    def __init__(self, session: Any, *, key_expr: str = "socnav/**", host: str = "127.0.0.1", port: int = 8765,
                 rate: float = 10.0, ident: str | None = None, **kw: Any) -> None:
        from socnav_stream.scene.view import FoxgloveView

        super().__init__(session, role="exporter", ident=ident or f"view-{os.getpid()}", **kw)
        self.key_expr = self.status_keys = key_expr
        self.view = FoxgloveView(host=host, port=port)
        self.rate = rate
        self._next = 0.0

    @property
    def port(self) -> int:
        return self.view.port

    def on_start(self) -> None:
        self.view.start()
        try:
            self.subscribe(self.key_expr, "sample")
        except BaseException:
            self.view.stop()
            raise

    def handle_batch(self, batch: Sequence[Inbound]) -> None:
        for item in batch:
            self.view.handle(item.key, item.payload, item.rx_ns)

    def tick(self, now: float) -> None:
        if now >= self._next:
            self._next = now + 1.0 / self.rate
            self.view.publish()
            self.counters.update(self.view.core.counters)

    def on_stop(self) -> None:
        self.view.stop()
