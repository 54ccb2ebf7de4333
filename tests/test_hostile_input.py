"""Hostile traffic on every key, over real Zenoh, next to a valid robot whose episodes must stay intact."""

from __future__ import annotations

import itertools
import json
import math

import pytest
from conftest import connected, free_port, subscribed, wait_for
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.bus import open_session
from socnav_stream.producer import Producer
from socnav_stream.testing import wait_until
from socnav_stream.wire import keys

STREAMS = list(keys.STREAMS)
json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True),
                      st.text(max_size=20))
json_value = st.recursive(json_leaf, lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=8), c,
                                                                                          max_size=5), max_leaves=30)
VALID = {
    "robot": {"t": 1.0, "x": 1.0, "y": 2.0, "angle": 0.1},
    "humans": {"t": 1.0, "people": [{"id": 1, "x": 1.0, "y": 2.0, "angle": 0.0}]},
    "objects": {"t": 1.0, "objects": [{"id": 1, "type": "chair", "x": 0, "y": 0, "angle": 0,
                                       "shape": {"type": "circle", "width": 0.4, "length": 0.4}}]},
    "task": {"t": 1.0, "x": 1.0, "y": 1.0},
    "env": {"t": 1.0, "walls": [[0, 0, 1, 1]]},
    "episode": {"t": 1.0, "action": "start"},
}


@st.composite
def mutated(draw):
    stream = draw(st.sampled_from(STREAMS))
    body = json.loads(json.dumps(VALID[stream]))
    field = draw(st.sampled_from(sorted(body)))
    body[field] = draw(json_value | st.sampled_from([math.nan, math.inf, "1.5", [0.0] * 100_000, "\ud800"]))
    try:
        payload = json.dumps(body).encode("utf-8", "surrogatepass")
    except (ValueError, TypeError):
        payload = b"{}"
    return stream, payload


payloads = st.one_of(
    mutated(),
    st.tuples(st.sampled_from(STREAMS), st.binary(max_size=200)),
    st.tuples(st.sampled_from(STREAMS), json_value.map(lambda v: json.dumps(v, allow_nan=True).encode())),
    st.tuples(st.sampled_from(STREAMS), st.just(b"{" * 5000)),
    st.tuples(st.sampled_from(STREAMS), st.just(b'{"t": 1, "people": ' + b"[" * 300 + b"]" * 300 + b"}")),
    st.tuples(st.sampled_from(STREAMS), st.just(b'"' + b"\xc3\x28" * 10 + b'"')),  # invalid UTF-8
    st.tuples(st.sampled_from(STREAMS), st.just(b" " * (1 << 20 + 1))),  # oversized
)


@settings(max_examples=300, deadline=None)
@given(st.lists(payloads, max_size=20))
def test_core_never_raises_and_rejects_with_reasons(tmp_path_factory, items):
    errors: list[bytes] = []
    agg = Aggregator(tmp_path_factory.mktemp("a"), lambda k, p: errors.append(p) if "errors" in k else None,
                     rules=Rules(rate_limit=1e9))
    for stream, payload in items:
        agg.handle_sample(keys.stream("fleetH", "hostile", stream), payload)
    agg.shutdown()
    for e in errors:
        rec = json.loads(e)
        assert rec["reason"] and rec["kind"] and rec["key"].startswith("socnav/")


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    port = free_port()
    archive = tmp_path_factory.mktemp("archive")
    agg_session = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    robot_session = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    wait_until(lambda: connected(agg_session, robot_session), 10, message="the two sessions linked")
    closed, errors = [], []
    agg_session.declare_subscriber(keys.ALL_CLOSED, lambda s: closed.append(json.loads(s.payload.to_bytes())))
    agg_session.declare_subscriber(keys.ALL_ERRORS, lambda s: errors.append(json.loads(s.payload.to_bytes())))
    agg_session.declare_subscriber(keys.SERVICE_ERRORS, lambda s: errors.append(json.loads(s.payload.to_bytes())))
    svc = AggregatorService(agg_session, archive, rules=Rules(idle_timeout=30, rate_limit=1e6)).start()
    wait_until(lambda: subscribed(robot_session, "socnav/fleetA/good/robot"), 10,
               message="the aggregator's subscription seen by the robot's session")
    hostile = robot_session.declare_publisher("socnav/fleetH/hostile/robot")  # noqa: F841 (keeps the route warm)
    yield {"agg": svc, "robot": robot_session, "closed": closed, "errors": errors, "archive": archive}
    svc.stop()
    robot_session.close()
    agg_session.close()


_count = itertools.count()


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(payloads, min_size=15, max_size=40))
def test_hostile_traffic_beside_a_valid_robot(live, items):
    n = next(_count)
    session = live["robot"]
    good = Producer(session, "fleetA", f"good{n}")
    before_errors = len(live["errors"])
    good.task(5.0, 0.0, task_id=f"g{n}", t=0.0)
    good.start(t=0.0)
    for k, (stream, payload) in enumerate(items):
        session.put(keys.stream("fleetH", f"hostile{n}", stream), payload)
        if k % 3 == 0:
            session.put(f"socnav/../hostile{n}/{stream}", payload)
        good.robot(0.1 * k, 0.0, 0.0, t=0.1 * k)
    good.end("done", t=0.1 * len(items))
    mine = lambda: [c for c in live["closed"] if c["robot"] == f"good{n}"]  # noqa: E731
    assert wait_for(mine, 15)
    (ep,) = mine()
    assert ep["frames"] == len(items) and ep["reason"] == "done"
    assert [f["timestamp"] for f in ep["trajectory"]["sequence"]] == [0.1 * k for k in range(len(items))]
    new_errors = live["errors"][before_errors:]
    assert new_errors, "hostile samples must produce error records"
    assert all(e["reason"] for e in new_errors)
    assert live["agg"]._thread.is_alive()
    good.close()
    for p in live["archive"].rglob("*"):
        assert ".." not in p.relative_to(live["archive"]).parts
