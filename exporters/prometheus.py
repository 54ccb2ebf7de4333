"""Prometheus exporter: published results, errors and service status as metrics on `/metrics`.

    socnav export prometheus --listen 127.0.0.1:9464 [--keys socnav/fleetA/**] [Zenoh args]

Metric families (all in a dedicated `CollectorRegistry`, so nothing else in the process leaks in):

    socnav_episodes_closed_total{fleet,robot,reason}                  counter   EpisodeClosed
    socnav_sn26_score{fleet,robot,model_id}                           histogram ScoreResult.score
    socnav_sn26_score_last{fleet,robot,model_id}                      gauge     last score
    socnav_sn26_score_provisional{fleet,robot,model_id}               gauge     latest provisional score of
                                                                                the robot's open episode
                                                                                (removed when it closes)
    socnav_sn26_provisional_frames{fleet,robot,model_id}              gauge     raw frames it covers
    socnav_scoring_errors_total{fleet,robot,model_id}                 counter   ScoreResult without a score
    socnav_episode_human_collision_steps{fleet,robot}                 histogram metrics.human_collision_steps
    socnav_episodes_with_human_collision_total{fleet,robot}           counter   metrics.human_collision >= 1
    socnav_episode_intrusion_ratio_b{fleet,robot}                     histogram metrics.intrusion_ratio_B
    socnav_episode_min_distance_human_meters{fleet,robot}             histogram metrics.min_dist_human
    socnav_episode_path_efficiency{fleet,robot}                       histogram metrics.path_efficiency
    socnav_scoring_lag_seconds{fleet,robot}                           histogram scored_at - closed_at
    socnav_error_records_total{fleet,robot,kind}                      counter   ErrorRecord (fleet=robot="_svc"
                                                                                for socnav/@svc/errors)
    socnav_aggregator_queue_depth{aggregator}                         gauge     aggregator ServiceStatus
    socnav_aggregator_queue_capacity{aggregator}                      gauge
    socnav_aggregator_open_episodes{aggregator}                       gauge
    socnav_worker_queue_depth{worker}                                 gauge     worker ServiceStatus
    socnav_worker_lag_seconds{worker}                                 gauge     worker ServiceStatus.lag_s
    socnav_live_services{role}                                        gauge     status seen in the last 5 s
    socnav_service_up{role,service}                                   gauge     1 live / 0 silent
    socnav_service_events_total{role,service,counter}                 counter   ServiceStatus.counters
    socnav_exporter_messages_total{message}                           counter   handled messages
    socnav_exporter_malformed_total{message}                          counter   refused messages
    socnav_exporter_duplicates_total{message}                         counter   re-sent results ignored
    socnav_exporter_dropped_total                                     counter   inbox full
    socnav_exporter_label_overflow_total{label}                       counter   values folded into "_other"
    socnav_exporter_queue_depth                                       gauge     inbox depth

Cardinality is bounded by construction: no episode id is ever a label; at most `max_fleets` fleets,
`max_robots_per_fleet` robots per fleet, `max_values` close reasons and model ids, and `max_services`
services are admitted, later values become "_other" (and count in the overflow counter); ids that are not
valid socnav ids become "_invalid". Services silent for `forget_after` seconds disappear from the gauges.
A result re-sent (the same episode and model) is counted once; analytic metrics, which do not depend on
the model, are observed once per episode.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from exporters._base import CLOSED_MAX_BYTES, BaseExporter, ExporterError, Recent, check_same_ids, parsed_ids
from socnav_stream.wire import keys
from socnav_stream.wire.codec import Rejection, decode
from socnav_stream.wire.messages import EpisodeClosed, ErrorRecord, ScoreResult, ServiceStatus

log = logging.getLogger("socnav.exporters.prometheus")

OTHER = "_other"  # overflow; not a valid socnav id, so it cannot collide with a real one
INVALID = "_invalid"
SERVICE = "_svc"  # fleet/robot of records published on socnav/@svc/errors
MAX_LABEL_CHARS = 128

SCORE_BUCKETS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
RATIO_BUCKETS = (0.0, 0.01, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0)
DISTANCE_BUCKETS = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 10.0)
STEP_BUCKETS = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)
LAG_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0)

#: (ScoreResult.metrics key, metric name, help, buckets)
ANALYTIC: tuple[tuple[str, str, str, tuple[float, ...]], ...] = (
    ("human_collision_steps", "socnav_episode_human_collision_steps",
     "kept steps of an episode in collision with a human", STEP_BUCKETS),
    ("intrusion_ratio_B", "socnav_episode_intrusion_ratio_b",
     "share of kept steps with the nearest human closer than 0.6 m", RATIO_BUCKETS),
    ("min_dist_human", "socnav_episode_min_distance_human_meters",
     "minimum distance to a human over an episode (capped at 10 m)", DISTANCE_BUCKETS),
    ("path_efficiency", "socnav_episode_path_efficiency",
     "path efficiency at the end of an episode (straight distance / path length)", RATIO_BUCKETS),
)


class Bounded:
    """Admits the first `cap` distinct values of a label, later ones become "_other": a misbehaving or
    huge publisher population must not grow the series count without limit."""

    def __init__(self, cap: int, overflow: Counter, label: str) -> None:
        self.cap = cap
        self.seen: set[str] = set()
        self._overflow = overflow.labels(label)

    def __call__(self, value: str) -> str:
        value = value[:MAX_LABEL_CHARS]
        if value in self.seen:
            return value
        if len(self.seen) < self.cap:
            self.seen.add(value)
            return value
        self._overflow.inc()
        return OTHER


class RobotLabels:
    """fleet/robot label values: valid ids only, at most `max_fleets` fleets and `max_robots` robots each."""

    def __init__(self, max_fleets: int, max_robots: int, overflow: Counter) -> None:
        self._overflow = overflow
        self._fleets = Bounded(max_fleets, overflow, "fleet")
        self._robots: dict[str, Bounded] = {}
        self.max_robots = max_robots

    def __call__(self, fleet: str, robot: str) -> tuple[str, str]:
        f = self._fleets(fleet) if keys.is_id(fleet) else INVALID
        if f in (OTHER, INVALID):
            return f, f
        bounded = self._robots.get(f)
        if bounded is None:
            bounded = self._robots[f] = Bounded(self.max_robots, self._overflow, "robot")
        return f, bounded(robot) if keys.is_id(robot) else INVALID


@dataclass
class _Service:
    role: str
    ident: str
    seen: float  # local monotonic receive time: publishers' clocks are not trusted for liveness
    queue_depth: int = 0
    queue_capacity: int = 0
    open_episodes: int = 0
    lag_s: float | None = None
    counters: dict[str, int] = field(default_factory=dict)


class ServiceCollector(Collector):
    """Service-status metrics computed at scrape time from the last status of each service, so liveness is
    always current and forgotten services leave no stale series behind."""

    MAX_COUNTERS = 64

    def __init__(self, live_window: float, forget_after: float, max_services: int, overflow: Counter) -> None:
        self.live_window = live_window
        self.forget_after = forget_after
        self.max_services = max_services
        self._overflow = overflow.labels("service")
        self._lock = threading.Lock()
        self._services: dict[tuple[str, str], _Service] = {}

    def update(self, st: ServiceStatus, now: float) -> None:
        role = st.role if st.role in keys.ROLES else OTHER
        ident = st.id[:MAX_LABEL_CHARS] if keys.is_id(st.id) else INVALID
        counters = {k[:MAX_LABEL_CHARS]: v for k, v in list(st.counters.items())[: self.MAX_COUNTERS]}
        svc = _Service(role, ident, now, st.queue_depth, st.queue_capacity, len(st.open_episodes),
                       st.lag_s if st.lag_s is not None and math.isfinite(st.lag_s) else None, counters)
        with self._lock:
            if (role, ident) not in self._services and len(self._services) >= self.max_services:
                self._overflow.inc()
                return
            self._services[(role, ident)] = svc

    def forget(self, now: float) -> None:
        with self._lock:
            for k in [k for k, s in self._services.items() if now - s.seen > self.forget_after]:
                del self._services[k]

    def collect(self) -> Iterator[Metric]:
        now = time.monotonic()
        with self._lock:
            services = list(self._services.values())
        live = GaugeMetricFamily("socnav_live_services", "services whose status was seen in the live window",
                                 labels=["role"])
        up = GaugeMetricFamily("socnav_service_up", "1 if the service's status was seen in the live window",
                               labels=["role", "service"])
        agg_depth = GaugeMetricFamily("socnav_aggregator_queue_depth", "aggregator ingest queue depth",
                                      labels=["aggregator"])
        agg_cap = GaugeMetricFamily("socnav_aggregator_queue_capacity", "aggregator ingest queue capacity",
                                    labels=["aggregator"])
        agg_open = GaugeMetricFamily("socnav_aggregator_open_episodes", "episodes open in the aggregator",
                                     labels=["aggregator"])
        w_depth = GaugeMetricFamily("socnav_worker_queue_depth", "scoring worker queue depth", labels=["worker"])
        w_lag = GaugeMetricFamily("socnav_worker_lag_seconds", "worker's last scored_at - closed_at",
                                  labels=["worker"])
        events = CounterMetricFamily("socnav_service_events", "counters reported in service status messages",
                                     labels=["role", "service", "counter"])
        per_role: dict[str, int] = dict.fromkeys(keys.ROLES, 0)
        for s in services:
            alive = now - s.seen <= self.live_window
            per_role[s.role] = per_role.get(s.role, 0) + alive
            up.add_metric([s.role, s.ident], 1.0 if alive else 0.0)
            if s.role == "aggregator":
                agg_depth.add_metric([s.ident], s.queue_depth)
                agg_cap.add_metric([s.ident], s.queue_capacity)
                agg_open.add_metric([s.ident], s.open_episodes)
            elif s.role == "worker":
                w_depth.add_metric([s.ident], s.queue_depth)
                if s.lag_s is not None:
                    w_lag.add_metric([s.ident], s.lag_s)
            for name, value in s.counters.items():
                events.add_metric([s.role, s.ident, name], value)
        for role, n in per_role.items():
            live.add_metric([role], n)
        yield from (live, up, agg_depth, agg_cap, agg_open, w_depth, w_lag, events)


class PrometheusExporter(BaseExporter):
    """Subscribes to closed/score/errors/status keys and serves their metrics over HTTP on host:port.

    `port=0` picks a free port (see `.port` after `start()`); `server=False` skips the HTTP server (the
    registry can still be read with `prometheus_client.generate_latest(exporter.registry)`).
    """

    name = "prometheus"
    leaves = ("closed", "score", "provisional", "errors", "svc-errors", "status")

    def __init__(self, session: Any, *, host: str = "127.0.0.1", port: int = 9464,
                 key_exprs: Sequence[str] | None = None, ident: str | None = None, max_fleets: int = 100,
                 max_robots_per_fleet: int = 1000, max_values: int = 32, max_services: int = 256,
                 live_window: float = 5.0, forget_after: float = 300.0, dedupe: int = 100_000,
                 queue_size: int = 10000, server: bool = True, publish_status: bool = True) -> None:
        super().__init__(session, key_exprs=key_exprs, ident=ident, queue_size=queue_size,
                         publish_status=publish_status)
        self.host, self.port, self._serve = host, port, server
        self._httpd: Any = None
        self._http_thread: threading.Thread | None = None
        self.registry = r = CollectorRegistry()
        robot = ["fleet", "robot"]
        model = [*robot, "model_id"]
        self.m_closed = Counter("socnav_episodes_closed", "closed episodes by close reason", [*robot, "reason"],
                                registry=r)
        self.m_score = Histogram("socnav_sn26_score", "SN26 scores of scored episodes", model,
                                 buckets=SCORE_BUCKETS, registry=r)
        self.m_score_last = Gauge("socnav_sn26_score_last", "last SN26 score per robot and model", model,
                                  registry=r)
        self.m_prov = Gauge("socnav_sn26_score_provisional", "latest provisional SN26 score of the robot's open "
                            "episode (so far; removed at its close)", model, registry=r)
        self.m_prov_frames = Gauge("socnav_sn26_provisional_frames", "raw frames the provisional score covers",
                                   model, registry=r)
        self._prov_of: dict[tuple[str, str], tuple[str, set[str]]] = {}  # robot labels -> (episode, models)
        self.m_score_err = Counter("socnav_scoring_errors", "score results without a score (scoring failed)",
                                   model, registry=r)
        self.m_analytic = {key: Histogram(name, doc, robot, buckets=b, registry=r) for key, name, doc, b in ANALYTIC}
        self.m_collided = Counter("socnav_episodes_with_human_collision", "episodes with a human collision",
                                  robot, registry=r)
        self.m_lag = Histogram("socnav_scoring_lag_seconds", "scored_at - closed_at of score results", robot,
                               buckets=LAG_BUCKETS, registry=r)
        self.m_errors = Counter("socnav_error_records", "error records by kind", [*robot, "kind"], registry=r)
        self.m_messages = Counter("socnav_exporter_messages", "messages handled by the exporter", ["message"],
                                  registry=r)
        self.m_malformed = Counter("socnav_exporter_malformed", "malformed messages refused by the exporter",
                                   ["message"], registry=r)
        self.m_duplicates = Counter("socnav_exporter_duplicates", "re-sent results counted once", ["message"],
                                    registry=r)
        self.m_dropped = Counter("socnav_exporter_dropped", "samples dropped because the inbox was full",
                                 registry=r)
        self.m_overflow = Counter("socnav_exporter_label_overflow", 'label values folded into "_other"',
                                  ["label"], registry=r)
        depth = Gauge("socnav_exporter_queue_depth", "exporter inbox depth", registry=r)
        depth.set_function(self.queue_depth)
        for m in ("closed", "score", "provisional", "error", "status"):  # zero rates show before the first message
            self.m_messages.labels(m)
            self.m_malformed.labels(m)
        self.robots = RobotLabels(max_fleets, max_robots_per_fleet, self.m_overflow)
        self.reasons = Bounded(max_values, self.m_overflow, "reason")
        self.models = Bounded(max_values, self.m_overflow, "model_id")
        self.services = ServiceCollector(live_window, forget_after, max_services, self.m_overflow)
        r.register(self.services)
        self._seen_results = Recent(dedupe)
        self._seen_episodes = Recent(dedupe)
        self._seen_closed = Recent(dedupe)
        self._ended: OrderedDict[tuple[str, str, str], None] = OrderedDict()  # closed episodes (bounded)

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        if not self._serve:
            return
        from prometheus_client import start_http_server

        try:
            self._httpd, self._http_thread = start_http_server(self.port, addr=self.host, registry=self.registry)
        except OSError as exc:
            raise ExporterError(f"cannot serve metrics on {self.host}:{self.port}: {exc.strerror or exc}") from None
        self.port = self._httpd.server_address[1]

    def close(self) -> None:
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None
        if self._http_thread is not None:
            self._http_thread.join(timeout=5)
            self._http_thread = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/metrics"

    # ------------------------------------------------------------------ exporter thread

    def on_dropped(self, queue: str) -> None:
        super().on_dropped(queue)
        self.m_dropped.inc()

    def on_malformed(self, leaf: str) -> None:
        self.m_malformed.labels(_MESSAGE[leaf]).inc()

    def housekeeping(self) -> None:
        self.services.forget(time.monotonic())

    def process(self, leaf: str, key: str, payload: bytes) -> None:
        if leaf == "closed":
            self._closed(key, payload)
        elif leaf == "score":
            self._score(key, payload)
        elif leaf == "provisional":
            self._provisional(key, payload)
        elif leaf in ("errors", "svc-errors"):
            self._error(leaf, key, payload)
        elif leaf == "status":
            if not key.endswith("/status"):
                raise Rejection("key", f"unexpected status key {key!r}", "bad-key")
            self.services.update(decode(ServiceStatus, payload), time.monotonic())
        self.m_messages.labels(_MESSAGE[leaf]).inc()

    def _closed(self, key: str, payload: bytes) -> None:
        parsed = parsed_ids(key, "closed")
        msg = decode(EpisodeClosed, payload, CLOSED_MAX_BYTES)
        check_same_ids(parsed, msg)
        if self._seen_closed.seen((msg.fleet, msg.robot, msg.episode)):
            self.m_duplicates.labels("closed").inc()
            return
        fleet, robot = self.robots(msg.fleet, msg.robot)
        self.m_closed.labels(fleet, robot, self.reasons(msg.reason or "unknown")).inc()
        self._end_provisional(fleet, robot, msg.episode)

    def _provisional(self, key: str, payload: bytes) -> None:
        parsed = parsed_ids(key, "provisional")
        msg = decode(ScoreResult, payload)
        check_same_ids(parsed, msg)
        if not msg.provisional or msg.score is None or not math.isfinite(msg.score):
            return
        fleet, robot = self.robots(msg.fleet, msg.robot)
        model = self.models(msg.model_id or "unknown")
        episode, models = self._prov_of.get((fleet, robot), ("", set()))
        if episode != msg.episode:
            if (fleet, robot, msg.episode) in self._ended:
                return  # a late provisional of an episode that has closed
            self._end_provisional(fleet, robot, episode)
            models = set()
            self._prov_of[(fleet, robot)] = (msg.episode, models)
        models.add(model)
        self.m_prov.labels(fleet, robot, model).set(msg.score)
        self.m_prov_frames.labels(fleet, robot, model).set(msg.frames)

    def _end_provisional(self, fleet: str, robot: str, episode: str) -> None:
        """The robot's episode closed (or another one began): its provisional series go away."""
        self._ended[(fleet, robot, episode)] = None
        while len(self._ended) > 10_000:
            self._ended.popitem(last=False)
        current = self._prov_of.get((fleet, robot))
        if current is None or current[0] != episode:
            return
        for model in current[1]:
            for g in (self.m_prov, self.m_prov_frames):
                try:
                    g.remove(fleet, robot, model)
                except KeyError:
                    pass
        del self._prov_of[(fleet, robot)]

    def _score(self, key: str, payload: bytes) -> None:
        parsed = parsed_ids(key, "score")
        msg = decode(ScoreResult, payload)
        check_same_ids(parsed, msg)
        if self._seen_results.seen(msg.identity()):
            self.m_duplicates.labels("score").inc()
            return
        fleet, robot = self.robots(msg.fleet, msg.robot)
        model = self.models(msg.model_id or "unknown")
        self._end_provisional(fleet, robot, msg.episode)
        if msg.error is not None or msg.score is None or not math.isfinite(msg.score):
            self.m_score_err.labels(fleet, robot, model).inc()
        else:
            self.m_score.labels(fleet, robot, model).observe(msg.score)
            self.m_score_last.labels(fleet, robot, model).set(msg.score)
        if msg.closed_at > 0 and msg.scored_at >= msg.closed_at:
            self.m_lag.labels(fleet, robot).observe(msg.scored_at - msg.closed_at)
        if self._seen_episodes.seen((msg.fleet, msg.robot, msg.episode)):
            return  # analytic metrics do not depend on the model: once per episode
        for name, hist in self.m_analytic.items():
            value = msg.metrics.get(name)
            if value is not None and math.isfinite(value):
                hist.labels(fleet, robot).observe(value)
        collided = msg.metrics.get("human_collision")
        if collided is not None and collided >= 1:
            self.m_collided.labels(fleet, robot).inc()

    def _error(self, leaf: str, key: str, payload: bytes) -> None:
        parsed = keys.parse(key) if leaf == "errors" else None
        if leaf == "errors" and (parsed is None or parsed.kind != "errors"):
            raise Rejection("key", f"unexpected key {key!r} for an error record", "bad-key")
        rec = decode(ErrorRecord, payload)
        fleet, robot = self.robots(parsed.fleet, parsed.robot) if parsed is not None else (SERVICE, SERVICE)
        self.m_errors.labels(fleet, robot, rec.kind).inc()


_MESSAGE = {"closed": "closed", "score": "score", "provisional": "provisional", "errors": "error",
            "svc-errors": "error", "status": "status"}
