"""`socnav view`: the live Foxglove WebSocket view, on real Zenoh sessions (127.0.0.1) with simulated robots,
checked with a real WebSocket client speaking the Foxglove WebSocket protocol. foxglove-sdk 0.30 names its
subprotocol `foxglove.sdk.v1` (the protocol formerly negotiated as `foxglove.websocket.v1`); the client offers
both and the server picks its own."""

from __future__ import annotations

import json
import selectors
import struct
import threading
from collections.abc import Iterator
from typing import Any

import jsonschema
import pytest
from conftest import free_port, spawn_cli, stop_proc

from socnav_stream.testing import wait_until

pytest.importorskip("foxglove")
ws_client = pytest.importorskip("websockets.sync.client")

from socnav_stream.scene import foxglove as fx  # noqa: E402

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
TOPICS = {"/scene": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms", "/events": "foxglove.Log",
          "/scores": "socnav.ScoreUpdate", "/metrics": "socnav.SceneMetrics"}


class FoxgloveClient:
    """A minimal Foxglove WebSocket protocol client: advertised channels, subscriptions, message data."""

    def __init__(self, port: int) -> None:
        self._conn = ws_client.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=20,
                                       max_size=None)
        self.ws = self._conn.__enter__()  # websockets wants its context manager entered; left in close()
        assert self.ws.subprotocol in SUBPROTOCOLS
        self.channels: dict[str, dict[str, Any]] = {}
        self.server_info: dict[str, Any] | None = None
        self._subs: dict[int, str] = {}
        self.messages: list[tuple[str, int, dict[str, Any]]] = []

    def pump(self, timeout: float = 0.2) -> None:
        """Read whatever arrives within `timeout` seconds."""
        try:
            while True:
                m = self.ws.recv(timeout=timeout)
                if isinstance(m, str):
                    j = json.loads(m)
                    if j["op"] == "serverInfo":
                        self.server_info = j
                    elif j["op"] == "advertise":
                        for ch in j["channels"]:
                            self.channels[ch["topic"]] = ch
                elif m[0] == 0x01:  # message data: sub id (u32), log time (u64), payload
                    sub, log_ns = struct.unpack_from("<IQ", m, 1)
                    self.messages.append((self._subs[sub], log_ns, json.loads(m[13:])))
                timeout = 0.01
        except TimeoutError:
            return

    def subscribe(self, *topics: str) -> None:
        subs = []
        for topic in topics:
            sid = len(self._subs) + 1
            self._subs[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def of(self, topic: str) -> Iterator[dict[str, Any]]:
        return (m for t, _, m in self.messages if t == topic)

    def close(self) -> None:
        self._conn.__exit__(None, None, None)


def _wait(client: FoxgloveClient, predicate: Any, timeout: float, message: str) -> Any:
    def check() -> Any:
        client.pump()
        return predicate()
    return wait_until(check, timeout, message=message)


def _robot_ids(client: FoxgloveClient) -> set[str]:
    return {e["id"].rsplit("/", 1)[0] for m in client.of("/scene") for e in m["entities"] if e["id"].endswith("/robot")}


def _check_channels(client: FoxgloveClient) -> None:
    _wait(client, lambda: set(TOPICS) <= set(client.channels), 20, "all channels advertised")
    for topic, name in TOPICS.items():
        ch = client.channels[topic]
        assert (ch["schemaName"], ch["encoding"], ch["schemaEncoding"]) == (name, "json", "jsonschema")
        assert json.loads(ch["schema"]) == fx.json_schema(name)


@pytest.fixture
def sessions() -> Iterator[tuple[Any, Any]]:
    from socnav_stream.bus import open_session

    port = free_port()
    a = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    b = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    yield a, b
    b.close()
    a.close()


def test_view_streams_live_scene_scores_and_events(sessions: tuple[Any, Any]) -> None:
    from socnav_stream.cli._render import ViewService
    from socnav_stream.producer.simulate import make_fleet, run_fleet

    view_session, robots_session = sessions
    service = ViewService(view_session, key_expr="socnav/fleetV/**", port=0, rate=20.0).start()
    stop = threading.Event()
    sim: threading.Thread | None = None
    client = FoxgloveClient(service.port)
    try:
        _check_channels(client)
        assert client.server_info is not None and client.server_info["name"] == "socnav view"
        client.subscribe(*TOPICS)
        fleet = make_fleet(robots_session, 2, seed=3, fleet="fleetV")
        sim = threading.Thread(target=run_fleet, args=(fleet, 600.0), kwargs={"rate": 1.0, "stop": stop},
                               daemon=True)
        sim.start()
        want = {"fleetV/robot000", "fleetV/robot001"}
        _wait(client, lambda: want <= _robot_ids(client), 30, "scene entities of both simulated robots")
        _wait(client, lambda: any("start" in m["message"] for m in client.of("/events")), 30, "a start event")
        _wait(client, lambda: any(e["id"] == "fleetV/robot001/trail" for m in client.of("/scene")
                                  for e in m["entities"]), 30, "the trail of a moving robot")
        # a score and a provisional score of robot000 reach /scores
        robots_session.put("socnav/fleetV/robot000/episodes/e1/score",
                           json.dumps({"v": 1, "fleet": "fleetV", "robot": "robot000", "episode": "e1",
                                       "model_id": "sn26-demo", "flavour": "gru", "training_data": "x",
                                       "feature_mode": "reference", "score": 0.42}))
        robots_session.put("socnav/fleetV/robot000/episodes/e2/provisional",
                           json.dumps({"v": 1, "score": 0.55, "model_id": "sn26-demo", "provisional": True}))
        last = _wait(client, lambda: [m for m in client.of("/scores") if m["robot"] == "robot000"
                                      and m["score"] == 0.42 and m["provisional"] == 0.55], 30,
                     "score and provisional score on /scores")[-1]
        assert last["scored_episode"] == "e1" and last["provisional_episode"] == "e2"
        assert any("score 0.420 (sn26-demo)" in m["message"] for m in client.of("/events"))
    finally:
        stop.set()
        if sim is not None:
            sim.join(30)
        client.close()
        service.stop()
    checker = jsonschema.Draft202012Validator(fx.json_schema("foxglove.SceneUpdate"))
    scenes = list(client.of("/scene"))
    for m in scenes[-10:]:
        checker.validate(m)
    ent = next(e for m in reversed(scenes) for e in m["entities"] if e["id"] == "fleetV/robot000/robot")
    assert ent["frame_id"] == "world" and ent["cylinders"] and ent["arrows"]
    ids = {e["id"] for m in scenes for e in m["entities"]}
    assert {"fleetV/robot000/walls", "fleetV/robot000/goal", "fleetV/robot001/trail"} <= ids
    assert any(i.startswith("fleetV/robot001/person/") for i in ids)
    tf = {t["child_frame_id"] for m in client.of("/tf") for t in m["transforms"]}
    assert tf == {"fleetV/robot000", "fleetV/robot001"}


def _read_line(proc: Any, timeout: float) -> str:
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    line = b""

    def ready() -> bool:
        nonlocal line
        if sel.select(0.2):
            line += proc.stdout.readline()
        return line.endswith(b"\n") or proc.poll() is not None
    wait_until(ready, timeout, message="the first output line of socnav view")
    return line.decode()


def test_cli_view_while_socnav_simulate_runs() -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    view = spawn_cli("view", "--port", "0", "--listen", ep, "--keys", "socnav/simV/**")
    procs = [view]
    client = None
    try:
        info = json.loads(_read_line(view, 60))
        assert info["keys"] == "socnav/simV/**" and info["layout"].endswith("deploy/foxglove-layout.json")
        client = FoxgloveClient(int(info["view"].rsplit(":", 1)[1]))
        _check_channels(client)
        client.subscribe("/scene", "/events")
        procs.append(spawn_cli("simulate", "--robots", "2", "--duration", "300", "--rate", "1.0", "--fleet", "simV",
                               "--connect", ep, "--settle", "0.2"))
        _wait(client, lambda: {"simV/robot000", "simV/robot001"} <= _robot_ids(client), 60,
              "scene entities of both robots of socnav simulate")
        n = len(list(client.of("/scene")))
        _wait(client, lambda: len(list(client.of("/scene"))) > n + 5, 30, "scene messages keep streaming")
    finally:
        if client is not None:
            client.close()
        logs = [stop_proc(p) for p in reversed(procs)]
    assert "Traceback" not in logs[-1], logs[-1]
