"""deploy/router-prod.json5 enforced by a real router: TLS, mTLS, user/password, per-identity ACL.

The router is an in-process Python session in router mode, on 127.0.0.1. It loads the prod file with its
/etc/socnav/ paths pointed at a PKI and a password file that this module generates. Each client has the
certificate and password of one identity of the file's example roster (robotA, robotB, aggregator-1,
worker-1, exporter, dashboard).

"Not delivered" is observed on the router itself: a subscriber on the router's own session, which the
ACL does not filter. Negative checks wait for a sentinel, not for a fixed time. Each sender follows its
forbidden messages with a message it is allowed to send, on the same link. Zenoh delivers one link's
messages in order, so once the sentinel has arrived, anything sent before it has arrived too, or never
will. The one sender that may send nothing at all (a certificate and a password of two different
identities) is given a short grace time instead.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
from typing import Any

import pytest
from conftest import free_port, wait_for
from tlskit import Pki, client_config, make_pki, open_client, open_router, prod_config_file

zenoh = pytest.importorskip("zenoh")

_tokens = itertools.count()


def token() -> str:
    return f"t{next(_tokens)}x{time.monotonic_ns() % 10**9}"


class Seen:
    """What one subscriber received: (key, payload) pairs."""

    def __init__(self) -> None:
        self._items: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: Any) -> None:
        with self._lock:
            self._items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self, payload: bytes) -> set[str]:
        with self._lock:
            return {k for k, p in self._items if p == payload}

    def has(self, key: str, payload: bytes) -> bool:
        return key in self.keys(payload)


class Env:
    def __init__(self, pki: Pki, port: int, router: Any) -> None:
        self.pki, self.port, self.router = pki, port, router
        self.seen = Seen()  # the router side, before any egress rule
        self.dash_seen = Seen()  # a dashboard client, after the egress rules
        self._decls = [router.declare_subscriber(k, self.seen) for k in ("socnav/**", "socnav/@svc/**")]
        # the dashboard's sentinel: a query from the same link reaches this router-side queryable
        self.probes: set[str] = set()
        self._decls.append(router.declare_queryable("socnav/@svc/probe/*", self._probe))
        self.dashboard = self.client("dashboard")
        self._decls += [self.dashboard.declare_subscriber(k, self.dash_seen) for k in ("socnav/**", "socnav/@svc/**")]

    def _probe(self, query: Any) -> None:
        with query:
            self.probes.add(str(query.key_expr))
            query.reply(str(query.key_expr), b"ok")

    def client(self, ident: str | None, **kw: Any) -> Any:
        return open_client(self.pki, self.port, ident, **kw)

    def close(self) -> None:
        self.dashboard.close()
        for d in self._decls:
            d.undeclare()


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    pki = make_pki(tmp_path_factory.mktemp("etc-socnav"))
    port = free_port()
    router = open_router(prod_config_file(pki), f"tls/127.0.0.1:{port}")
    e = None
    try:
        e = Env(pki, port, router)
        ready = token().encode()  # the dashboard's subscriptions have reached the router
        assert put_until_seen(router, "socnav/@svc/ready", ready, e.dash_seen), "the dashboard never subscribed"
        yield e
    finally:
        if e is not None:
            e.close()
        router.close()


def put_until_seen(session: Any, key: str, payload: bytes, seen: Seen, timeout: float = 5) -> bool:
    """Put `key` until `seen` has it (the first puts may race the session's discovery of subscribers)."""
    return bool(wait_for(lambda: (session.put(key, payload), seen.has(key, payload))[1], timeout))


def refused(env: Env, **kw: Any) -> str:
    """Open a client with `kw`; it must fail. Return the error text."""
    with pytest.raises(zenoh.ZError) as info:
        s = env.client(None, timeout_ms=1000, **kw)
        s.close()
    return str(info.value)


# ---------------------------------------------------------------- (a) TLS works, plain TCP does not


def test_tls_client_with_certificate_and_password_is_routed(env):
    tok = token().encode()
    with env.client("robotA") as a:
        assert put_until_seen(a, "socnav/fleetA/robotA/robot", tok, env.seen)
        assert env.router.zid() in list(a.info.routers_zid())
    assert wait_for(lambda: env.dash_seen.has("socnav/fleetA/robotA/robot", tok), 5)


def test_plain_tcp_to_the_tls_port_is_refused(env):
    msg = refused(env, cert="robotA", user="robotA", proto="tcp")
    assert "Unable to connect" in msg or "Timeout" in msg


def test_prod_config_refuses_to_open_a_plain_tcp_listener(env, tmp_path):
    # transport.link.protocols is ["tls"]: a tcp endpoint slipped in by --listen is an error, not a backdoor
    cfg = zenoh.Config.from_file(str(env.pki.root / "router-prod.json5"))
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{free_port()}"]))
    with pytest.raises(zenoh.ZError, match=r"(?i)unsupported protocol"):
        zenoh.open(cfg).close()


# ---------------------------------------------------------------- (b) no valid credentials, no session


@pytest.mark.parametrize(
    "case",
    [
        dict(cert=None, user="robotA"),  # no client certificate (mTLS)
        dict(cert="robotA", user="robotA", password="wrong-password"),
        dict(cert="robotA", user=None),  # certificate but no user/password
        dict(cert="robotA", user="mallory", password="pw-mallory"),  # not in users.txt
    ],
    ids=["no-client-cert", "wrong-password", "no-password", "unknown-user"],
)
def test_client_without_valid_credentials_cannot_connect(env, case):
    refused(env, **case)


def test_certificates_of_another_ca_are_refused_both_ways(env, tmp_path):
    rogue = make_pki(tmp_path / "rogue", ("robotA",), ca_name="rogue-ca")
    # a client certificate with the right CN and password, signed by a CA the router does not trust
    cfg = client_config(rogue, env.port, cert="robotA", user="robotA", password=env.pki.password("robotA"),
                        ca=env.pki.ca, timeout_ms=1000)
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh.Config.from_json5(json.dumps(cfg))).close()
    # a client that trusts only the rogue CA does not accept the real router's certificate
    refused(env, cert="robotA", user="robotA", ca=rogue.ca)


# ---------------------------------------------------------------- (c) robotA cannot act as robotB


def test_robot_cannot_publish_as_another_robot(env):
    from socnav_stream.producer.producer import Producer

    tok = token().encode()
    with env.client("robotA") as a:
        own = Producer(a, "fleetA", "robotA")
        forged = Producer(a, "fleetA", "robotB")  # robotA's session claiming robotB's keys

        def send() -> bool:
            forged.publish_raw("robot", tok)
            forged.publish_raw("humans", tok)
            a.put("socnav/fleetA/robotB/episode", tok)
            own.publish_raw("robot", tok)  # the sentinel: after the forged ones, on the same link
            return env.seen.has("socnav/fleetA/robotA/robot", tok)

        assert wait_for(send, 5), "robotA's own samples must get through"
        assert wait_for(lambda: env.dash_seen.has("socnav/fleetA/robotA/robot", tok), 5)
        forged._latched["env"] = own._latched["env"] = tok  # both queryables now have something to answer
        assert {k for k in env.seen.keys(tok) if "/robotB/" in k} == set()
        assert {k for k in env.dash_seen.keys(tok) if "/robotB/" in k} == set()

        alive = {str(r.ok.key_expr) for r in env.router.liveliness().get("socnav/alive/robot/**", timeout=2)
                 if r.ok is not None}
        assert "socnav/alive/robot/fleetA/robotA" in alive
        assert "socnav/alive/robot/fleetA/robotB" not in alive, "a forged liveliness token was accepted"

        # the aggregator's late-join queries: every robot's env at start, one robot's when it comes alive
        with env.client("aggregator-1") as agg:
            answers = {str(r.ok.key_expr) for r in agg.get("socnav/*/*/env", timeout=2) if r.ok}
            assert answers == {"socnav/fleetA/robotA/env"}, "a forged env queryable answered"
            assert [r.ok.payload.to_bytes() for r in agg.get("socnav/fleetA/robotA/env", timeout=2) if r.ok] == [tok]
            assert not [r for r in agg.get("socnav/fleetA/robotB/env", timeout=2) if r.ok]
        forged.close()
        own.close()

    # the real robotB may publish robotB's keys: the key is not blocked for everyone
    with env.client("robotB") as b:
        assert put_until_seen(b, "socnav/fleetA/robotB/robot", tok, env.seen)


def test_certificate_and_password_of_different_identities_match_no_subject(env):
    # robotA's certificate with robotB's username and password: both are valid, so the session opens,
    # but a subject matches only when the CN *and* the username match, so it may do nothing at all
    tok = token().encode()
    with env.client(None, cert="robotA", user="robotB") as mixed, env.client("robotA") as a:
        for key in ("socnav/fleetA/robotA/robot", "socnav/fleetA/robotB/robot"):
            mixed.put(key, tok)
        # no sentinel can follow on the mixed link (it may send nothing), so close it: the router ends the
        # transport only after it has handled every message that came before the close on that link
        zid = str(mixed.zid())
        mixed.close()
        assert wait_for(lambda: zid not in {str(t.zid) for t in env.router.info.transports()}, 10)
        assert put_until_seen(a, "socnav/fleetA/robotA/humans", tok, env.seen)
    assert env.seen.keys(tok) == {"socnav/fleetA/robotA/humans"}


# ---------------------------------------------------------------- (d) who may announce, score and report


def _probe_keys(tok: str) -> dict[str, str]:
    ep = f"socnav/fleetA/robotA/episodes/{tok}"
    return {
        "closed": f"{ep}/closed",
        "score": f"{ep}/score",
        "trajectory": f"{ep}/trajectory",
        "errors": "socnav/fleetA/robotA/errors",
        "aggregator-status": "socnav/@svc/aggregator/aggregator-1/status",
        "worker-status": "socnav/@svc/worker/worker-1/status",
        "exporter-status": "socnav/@svc/exporter/exporter/status",
        "service-errors": "socnav/@svc/errors",
    }


ALLOWED = {
    "aggregator-1": {"closed", "errors", "aggregator-status", "service-errors"},
    "worker-1": {"score", "errors", "worker-status"},
    "robotA": set(),  # even under its own prefix: episodes/** and errors are services' keys
    "dashboard": set(),
    "exporter": {"exporter-status"},  # its own health, nothing else
}


@pytest.mark.parametrize("ident", sorted(ALLOWED))
def test_only_aggregators_announce_and_only_workers_score(env, ident):
    tok = token()
    payload = tok.encode()
    probes = _probe_keys(tok)
    with env.client(ident) as s:
        # a robot must not serve trajectories either
        qa = s.declare_queryable(probes["trajectory"], lambda q: (q.reply(probes["trajectory"], payload), q.drop()))

        def sentinel() -> bool:
            for key in probes.values():
                s.put(key, payload)
            if ident == "robotA":
                s.put("socnav/fleetA/robotA/robot", payload)
                return env.seen.has("socnav/fleetA/robotA/robot", payload)
            if ident in ("aggregator-1", "worker-1", "exporter"):
                return env.seen.has(probes[f"{ident.split('-')[0]}-status"], payload)
            # readers may not put anything: their sentinel is a query to a router-side queryable
            list(s.get(f"socnav/@svc/probe/{tok}", timeout=2))
            return f"socnav/@svc/probe/{tok}" in env.probes

        assert wait_for(sentinel, 5)
        delivered = {name for name, key in probes.items() if env.seen.has(key, payload)}
        assert delivered == ALLOWED[ident]
        assert wait_for(lambda: {n for n, k in probes.items() if env.dash_seen.has(k, payload)} >= ALLOWED[ident], 5)

        served = [r for r in env.dashboard.get(probes["trajectory"], timeout=1) if r.ok is not None]
        assert len(served) == (1 if ident == "aggregator-1" else 0)
        qa.undeclare()


def test_readers_subscribe_and_query_but_never_publish(env):
    tok = token()
    payload = tok.encode()
    with env.client("exporter") as ex, env.client("worker-1") as w:
        got = Seen()
        sub = ex.declare_subscriber("socnav/*/*/episodes/*/score", got)
        key = f"socnav/fleetA/robotA/episodes/{tok}/score"
        assert put_until_seen(w, key, payload, got), "the exporter gets scores"
        ex.put(f"socnav/fleetA/robotA/episodes/{tok}/closed", payload)
        ex.put("socnav/fleetA/robotA/robot", payload)
        list(ex.get(f"socnav/@svc/probe/{tok}", timeout=2))
        assert f"socnav/@svc/probe/{tok}" in env.probes
        assert env.seen.keys(payload) == {key}
        sub.undeclare()
