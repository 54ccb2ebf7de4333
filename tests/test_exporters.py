"""Exporters on real loopback Zenoh sessions: Prometheus text scraped over HTTP, fleet-log files on disk."""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import MUSEUM, free_port, wait_for
from prometheus_client.parser import text_string_to_metric_families

from exporters._base import ExporterError, KeySelection
from exporters.cli import register
from exporters.fleet_log import PYARROW_MISSING, FleetLogExporter, build_record, dumps
from exporters.prometheus import PrometheusExporter
from socnav_stream.bus import open_session
from socnav_stream.wire import ArchivePaths, EpisodeClosed, ErrorRecord, ScoreResult, ServiceStatus, encode, keys

T0 = 1767225600.0  # 2026-01-01T00:00:00Z: records scored just before and after fall into two daily files
METRICS = {"human_collision": 1.0, "human_collision_steps": 3.0, "intrusion_ratio_B": 0.25, "min_dist_human": 0.0,
           "path_efficiency": 0.9, "min_ttc": None}
CLI = ("import argparse, sys\n"
       "from exporters.cli import register\n"
       "p = argparse.ArgumentParser(prog='socnav')\n"
       "register(p.add_subparsers(dest='command', required=True))\n"
       "a = p.parse_args()\n"
       "rc = a.run(a)\n"
       "bad = [m for m in sys.modules if m.startswith(('socnav_stream.aggregator', 'socnav_stream.worker'))]\n"
       "if bad: print('FORBIDDEN IMPORTS', bad, file=sys.stderr)\n"
       "sys.exit(rc if not bad else 9)\n")


def closed(fleet: str, robot: str, episode: str, reason: str = "end") -> EpisodeClosed:
    return EpisodeClosed(fleet=fleet, robot=robot, episode=episode, reason=reason, t_start=0.0, t_end=12.5,
                         frames=125, samples={"robot": 125, "humans": 125}, task={"type": "go-to", "x": 3.0},
                         context=MUSEUM, context_values=[10.0] * 10, aggregator="agg1", closed_at=T0 - 13.0,
                         archive=ArchivePaths(mcap=f"/archive/{fleet}/{robot}/{episode}.mcap",
                                              trajectory=f"/archive/{fleet}/{robot}/{episode}.json"),
                         trajectory={"sequence": []})


def score(fleet: str, robot: str, episode: str, value: float | None = 0.7, model: str = "m1",
          scored_at: float = T0 - 10.0, error: str | None = None) -> ScoreResult:
    return ScoreResult(fleet=fleet, robot=robot, episode=episode, model_id=model, flavour="gru",
                       training_data="synthetic", feature_mode="reference", score=value, error=error, steps=84,
                       context={"text": MUSEUM, "values": [10.0] * 10, "source": "table"}, metrics=METRICS,
                       reason="end", closed_at=T0 - 13.0, scored_at=scored_at, worker="w1")


def ready(session, *keys_: str) -> None:
    """Wait until the exporter's subscribers are known to the publishing session (no message lost to a race)."""
    pubs = [session.declare_publisher(k) for k in keys_]
    try:
        assert wait_for(lambda: all(p.matching_status.matching for p in pubs), 10), keys_
    finally:
        for p in pubs:
            p.undeclare()


ALL_LEAVES = (keys.closed("fa", "r1", "e"), keys.score("fa", "r1", "e"), keys.errors("fa", "r1"), keys.SERVICE_ERRORS,
              keys.status("worker", "w"))
RESULTS = (keys.closed("fa", "r1", "e"), keys.score("fa", "r1", "e"))


def put(session, key: str, msg) -> None:
    session.put(key, msg if isinstance(msg, bytes) else encode(msg))


def put_closed(session, msg: EpisodeClosed) -> None:
    put(session, keys.closed(msg.fleet, msg.robot, msg.episode), msg)


def put_score(session, msg: ScoreResult) -> None:
    put(session, keys.score(msg.fleet, msg.robot, msg.episode), msg)


def scrape(url: str) -> tuple[dict[tuple[str, frozenset], float], str]:
    with urllib.request.urlopen(url, timeout=5) as resp:
        text = resp.read().decode()
    samples = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            samples[(s.name, frozenset(s.labels.items()))] = s.value
    return samples, text


def val(samples: dict, name: str, **labels: str) -> float | None:
    return samples.get((name, frozenset(labels.items())))


def lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


# ---------------------------------------------------------------------- Prometheus


def test_prometheus_metrics_over_http(bus_pair):
    sub_session, pub = bus_pair
    port = free_port()
    exp = PrometheusExporter(sub_session, host="127.0.0.1", port=port, ident="px1", max_robots_per_fleet=3,
                             live_window=5.0).start()
    try:
        assert exp.url == f"http://127.0.0.1:{port}/metrics"
        ready(pub, *ALL_LEAVES)
        for ep, reason in (("e1", "end"), ("e2", "idle timeout")):
            put_closed(pub, closed("fa", "r1", ep, reason))
        put_closed(pub, closed("fa", "r1", "e1"))  # re-sent: counted once
        put_closed(pub, closed("fa", "r2", "e3"))
        for robot in ("r3", "r4", "r5"):  # cap 3 robots per fleet: r4 and r5 become "_other"
            put_closed(pub, closed("fa", robot, f"x-{robot}"))
        put_score(pub, score("fa", "r1", "e1", 0.8))
        put_score(pub, score("fa", "r1", "e1", 0.6, model="m2"))  # same episode, second model
        put_score(pub, score("fa", "r1", "e2", 0.4))
        put_score(pub, score("fa", "r1", "e1", 0.8))  # re-sent
        put_score(pub, score("fa", "r2", "e3", None, error="too few steps"))
        put(pub, keys.errors("fa", "r1"), ErrorRecord(fleet="fa", robot="r1", key="socnav/fa/r1/robot",
                                                      kind="invalid", field="x", reason="not a number"))
        put(pub, keys.errors("fa", "r1"), ErrorRecord(key="socnav/fa/r1/robot", kind="invalid", reason="bad"))
        put(pub, keys.SERVICE_ERRORS, ErrorRecord(key="socnav/**", kind="queue-full", reason="queue full"))
        put(pub, keys.status("aggregator", "agg1"),
            ServiceStatus(role="aggregator", id="agg1", t=time.time(), queue_depth=7, queue_capacity=20000,
                          open_episodes={"fa/r1": "e9"}, counters={"samples": 120, "late": 2}))
        put(pub, keys.status("worker", "w1"),
            ServiceStatus(role="worker", id="w1", t=time.time(), queue_depth=1, lag_s=2.5, counters={"scored": 3}))
        put(pub, keys.score("fa", "r1", "bad"), b"not json")
        put(pub, keys.score("fa", "r1", "e2"), score("fa", "r2", "e2"))  # the body names another robot
        put(pub, keys.closed("fa", "r1", "e7"), b'{"v": 1}')
        put(pub, keys.errors("fa", "r1"), b"{}")
        put(pub, keys.status("worker", "w2"), b"[1, 2")

        expected = {("socnav_exporter_messages_total", "closed"): 7, ("socnav_exporter_malformed_total", "closed"): 1,
                    ("socnav_exporter_messages_total", "score"): 5, ("socnav_exporter_malformed_total", "score"): 2,
                    ("socnav_exporter_messages_total", "error"): 3, ("socnav_exporter_malformed_total", "error"): 1,
                    ("socnav_exporter_malformed_total", "status"): 1}

        def done():  # every subscriber has its own callback thread: wait for all of them, not the last put
            s, _ = scrape(exp.url)
            complete = all(val(s, name, message=m) == n for (name, m), n in expected.items())
            complete = complete and val(s, "socnav_worker_lag_seconds", worker="w1") is not None
            return s if complete and val(s, "socnav_live_services", role="exporter") == 1 else None  # own status

        s = wait_for(done, 10)
        assert s, scrape(exp.url)[1]
        _, text = scrape(exp.url)
    finally:
        exp.stop()

    closed_total = "socnav_episodes_closed_total"
    assert val(s, closed_total, fleet="fa", robot="r1", reason="end") == 1
    assert val(s, closed_total, fleet="fa", robot="r1", reason="idle timeout") == 1
    assert val(s, closed_total, fleet="fa", robot="r2", reason="end") == 1
    assert val(s, closed_total, fleet="fa", robot="r3", reason="end") == 1
    assert val(s, closed_total, fleet="fa", robot="_other", reason="end") == 2
    assert val(s, "socnav_exporter_label_overflow_total", label="robot") == 2

    m1 = {"fleet": "fa", "robot": "r1", "model_id": "m1"}
    assert val(s, "socnav_sn26_score_count", **m1) == 2
    assert val(s, "socnav_sn26_score_sum", **m1) == pytest.approx(1.2)
    assert val(s, "socnav_sn26_score_bucket", **m1, le="0.5") == 1
    assert val(s, "socnav_sn26_score_count", fleet="fa", robot="r1", model_id="m2") == 1
    assert val(s, "socnav_sn26_score_last", **m1) == pytest.approx(0.4)
    assert val(s, "socnav_sn26_score_last", fleet="fa", robot="r1", model_id="m2") == pytest.approx(0.6)
    assert val(s, "socnav_scoring_errors_total", fleet="fa", robot="r2", model_id="m1") == 1
    assert val(s, "socnav_sn26_score_count", fleet="fa", robot="r2", model_id="m1") is None

    r1 = {"fleet": "fa", "robot": "r1"}
    # analytic metrics once per episode (e1, e2), not once per model
    assert val(s, "socnav_episode_human_collision_steps_count", **r1) == 2
    assert val(s, "socnav_episode_human_collision_steps_sum", **r1) == 6
    assert val(s, "socnav_episode_human_collision_steps_bucket", **r1, le="2.0") == 0
    assert val(s, "socnav_episode_human_collision_steps_bucket", **r1, le="5.0") == 2
    assert val(s, "socnav_episodes_with_human_collision_total", **r1) == 2
    assert val(s, "socnav_episode_intrusion_ratio_b_sum", **r1) == pytest.approx(0.5)
    assert val(s, "socnav_episode_min_distance_human_meters_bucket", **r1, le="0.0") == 2
    assert val(s, "socnav_episode_path_efficiency_sum", **r1) == pytest.approx(1.8)
    assert val(s, "socnav_episode_path_efficiency_count", fleet="fa", robot="r2") == 1
    assert val(s, "socnav_scoring_lag_seconds_count", **r1) == 3
    assert val(s, "socnav_scoring_lag_seconds_sum", **r1) == pytest.approx(9.0)
    assert val(s, "socnav_scoring_lag_seconds_bucket", **r1, le="2.0") == 0
    assert val(s, "socnav_scoring_lag_seconds_bucket", **r1, le="5.0") == 3

    assert val(s, "socnav_error_records_total", fleet="fa", robot="r1", kind="invalid") == 2
    assert val(s, "socnav_error_records_total", fleet="_svc", robot="_svc", kind="queue-full") == 1

    assert val(s, "socnav_aggregator_queue_depth", aggregator="agg1") == 7
    assert val(s, "socnav_aggregator_queue_capacity", aggregator="agg1") == 20000
    assert val(s, "socnav_aggregator_open_episodes", aggregator="agg1") == 1
    assert val(s, "socnav_worker_queue_depth", worker="w1") == 1
    assert val(s, "socnav_worker_lag_seconds", worker="w1") == 2.5
    assert val(s, "socnav_live_services", role="aggregator") == 1
    assert val(s, "socnav_live_services", role="worker") == 1
    assert val(s, "socnav_live_services", role="exporter") == 1
    assert val(s, "socnav_service_up", role="aggregator", service="agg1") == 1
    assert val(s, "socnav_service_events_total", role="aggregator", service="agg1", counter="samples") == 120

    assert val(s, "socnav_exporter_malformed_total", message="score") == 2
    assert val(s, "socnav_exporter_malformed_total", message="closed") == 1
    assert val(s, "socnav_exporter_malformed_total", message="error") == 1
    assert val(s, "socnav_exporter_duplicates_total", message="score") == 1
    assert val(s, "socnav_exporter_duplicates_total", message="closed") == 1
    assert val(s, "socnav_exporter_dropped_total") == 0
    assert val(s, "socnav_exporter_queue_depth") is not None

    label_names = {k for _, labels in s for k, _ in labels}
    label_values = {v for _, labels in s for _, v in labels}
    assert "episode" not in label_names
    assert not label_values & {"e1", "e2", "e3", "e7", "bad", "x-r3", "x-r4", "x-r5"}
    assert "# TYPE socnav_sn26_score histogram" in text
    # every series the Grafana dashboard queries is one the exporter serves
    dashboard = (Path(__file__).resolve().parents[1] / "deploy" / "grafana" / "socnav-dashboard.json").read_text()
    exprs = [t["expr"] for p in json.loads(dashboard)["panels"] for t in p.get("targets", [])]
    used = set(re.findall(r"socnav_[a-z0-9_]+", " ".join(exprs)))
    assert used and used <= {name for name, _ in s}, used - {name for name, _ in s}


def test_prometheus_liveness_expires_and_exporter_survives_garbage(bus_pair):
    sub_session, pub = bus_pair
    exp = PrometheusExporter(sub_session, port=0, ident="px2", live_window=0.6, forget_after=30,
                             publish_status=False).start()
    try:
        ready(pub, *ALL_LEAVES)
        put(pub, keys.status("aggregator", "agg9"), ServiceStatus(role="aggregator", id="agg9", t=0.0, queue_depth=3))
        assert wait_for(lambda: val(scrape(exp.url)[0], "socnav_live_services", role="aggregator") == 1, 5)
        for junk in (b"", b"\xff\xfe", b"null", b"1e999", b'{"v": 2}', b"[" * 5000):
            put(pub, keys.score("fa", "r1", "j"), junk)
        assert wait_for(lambda: val(scrape(exp.url)[0], "socnav_exporter_malformed_total", message="score") == 6, 5)
        # the status is older than live_window (0.6 s): the aggregator is no longer counted as live
        assert wait_for(lambda: val(scrape(exp.url)[0], "socnav_live_services", role="aggregator") == 0, 5)
        s, _ = scrape(exp.url)
        assert val(s, "socnav_live_services", role="aggregator") == 0
        assert val(s, "socnav_service_up", role="aggregator", service="agg9") == 0
        assert val(s, "socnav_aggregator_queue_depth", aggregator="agg9") == 3  # kept until forget_after
        assert exp.counters["internal_errors"] == 0
    finally:
        exp.stop()


def test_prometheus_busy_port_is_a_clear_error(bus_pair):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ExporterError, match=f"cannot serve metrics on 127.0.0.1:{port}"):
            PrometheusExporter(bus_pair[0], port=port).start()


def test_key_selection_narrows_and_never_overlaps():
    sel = KeySelection(["socnav/fa/**", "socnav/**"])
    assert sel.subscriptions(["closed", "score", "status"]) == [
        ("closed", keys.ALL_CLOSED), ("score", keys.ALL_SCORES), ("status", keys.ALL_STATUS)]
    sel = KeySelection(["socnav/fa/**", "socnav/fb/r1/episodes/*/score"])
    assert sel.subscriptions(["closed", "score", "errors"]) == [
        ("closed", "socnav/fa/*/episodes/*/closed"), ("score", "socnav/fa/*/episodes/*/score"),
        ("score", "socnav/fb/r1/episodes/*/score"), ("errors", "socnav/fa/*/errors")]
    assert sel.accepts("socnav/fb/r1/episodes/e/score") and not sel.accepts("socnav/fb/r2/episodes/e/score")
    assert sel.accepts("socnav/@svc/worker/w1/status")
    with pytest.raises(ExporterError, match="selects no"):
        KeySelection(["socnav/*/*/robot"])
    with pytest.raises(ExporterError, match="invalid key expression"):
        KeySelection(["socnav//x"])


# ---------------------------------------------------------------------- fleet log


def test_fleet_log_joins_writes_daily_files_and_restarts_without_duplicates(bus_pair, tmp_path):
    sub_session, pub = bus_pair
    out = tmp_path / "log"

    def publish_all() -> None:
        put_closed(pub, closed("fa", "r1", "e1"))
        put_score(pub, score("fa", "r1", "e1", 0.8))
        put_closed(pub, closed("fa", "r1", "e2", "aborted"))
        put_score(pub, score("fa", "r1", "e2", 0.5))
        put_score(pub, score("fa", "r1", "e2", 0.55, model="m2"))
        put_score(pub, score("fa", "r2", "e3", None, scored_at=T0 + 10.0, error="too few steps"))  # unannounced
        put_score(pub, score("fb", "r1", "e1", 0.9))  # outside --keys
        put_score(pub, score("fa", "r1", "bad"))
        put(pub, keys.score("fa", "r1", "e9"), b'{"v": 1, "fleet": "fa"}')

    exp = FleetLogExporter(sub_session, out, key_exprs=["socnav/fa/**"], ident="fl1", join_wait=0.5).start()
    try:
        ready(pub, *RESULTS)
        publish_all()
        assert wait_for(lambda: exp.counters["written"] == 5 and exp.counters["malformed"] == 1, 10), exp.counters
    finally:
        exp.stop()
    day1, day2 = out / "fleet-log-2025-12-31.jsonl", out / "fleet-log-2026-01-01.jsonl"
    assert sorted(p.name for p in out.glob("fleet-log-*")) == [day1.name, day2.name]
    first = {(r["episode"], r["model_id"]): r for r in lines(day1)}
    assert sorted(first) == [("bad", "m1"), ("e1", "m1"), ("e2", "m1"), ("e2", "m2")]
    e1 = first["e1", "m1"]
    assert e1["announced"] and e1["score"] == 0.8 and e1["reason"] == "end" and e1["frames"] == 125
    assert e1["archive"] == {"mcap": "/archive/fa/r1/e1.mcap", "trajectory": "/archive/fa/r1/e1.json"}
    assert e1["task"] == {"type": "go-to", "x": 3.0} and e1["context"] == MUSEUM
    assert e1["context_values"] == [10.0] * 10 and e1["context_source"] == "table"
    assert e1["closed_at"] == T0 - 13.0 and e1["scored_at"] == T0 - 10.0
    assert e1["scored_at_utc"].startswith("2025-12-31T23:59:50")
    assert e1["metrics"]["path_efficiency"] == 0.9 and e1["metrics"]["min_ttc"] is None
    assert e1["model_id"] == "m1" and e1["flavour"] == "gru" and e1["training_data"] == "synthetic"
    assert "sequence" not in json.dumps(e1)  # the inline trajectory is not copied into the log
    e2 = first["e2", "m2"]
    assert e2["announced"] and e2["reason"] == "end" and e2["samples"] == {"robot": 125, "humans": 125}
    assert e2["late_samples"] == 0 and e2["lost_samples"] == 0 and e2["t_end"] == 12.5
    assert not first["bad", "m1"]["announced"]
    (e3,) = lines(day2)
    assert not e3["announced"] and e3["archive"] is None and e3["score"] is None and e3["error"] == "too few steps"

    # a restart reads what is there; the same messages re-sent add nothing, a new one is appended
    exp2 = FleetLogExporter(sub_session, out, key_exprs=["socnav/fa/**"], ident="fl2", join_wait=0.5).start()
    try:
        assert len(exp2.files.written) == 5
        ready(pub, *RESULTS)
        publish_all()
        put_score(pub, score("fa", "r1", "e4", 0.3))
        assert wait_for(lambda: exp2.counters["written"] == 1 and exp2.counters["duplicates"] == 5, 10), \
            exp2.counters
    finally:
        exp2.stop()
    records = lines(day1) + lines(day2)
    idents = [(r["fleet"], r["robot"], r["episode"], r["model_id"]) for r in records]
    assert len(idents) == len(set(idents)) == 6
    assert ("fa", "r1", "e4", "m1") in idents


def test_fleet_log_repairs_a_torn_last_line(bus_pair, tmp_path):
    sub_session, pub = bus_pair
    good = dumps(build_record(score("fa", "r1", "e1"), None))
    torn = dumps(build_record(score("fa", "r1", "e2"), None))[:57]
    day1 = tmp_path / "fleet-log-2025-12-31.jsonl"
    day1.write_bytes(good + torn)  # a crash in the middle of the second write
    day2 = tmp_path / "fleet-log-2026-01-01.jsonl"
    day2.write_bytes(dumps(build_record(score("fa", "r1", "e5", scored_at=T0 + 5), None)).rstrip(b"\n"))
    exp = FleetLogExporter(sub_session, tmp_path, ident="fl3", join_wait=0.5).start()
    try:
        assert day1.read_bytes() == good  # cut back to the last complete line
        assert (tmp_path / (day1.name + ".torn")).read_bytes() == torn + b"\n"
        assert day2.read_bytes().endswith(b"}\n") and len(lines(day2)) == 1  # complete record: newline added
        assert exp.files.written == {("fa", "r1", "e1", "m1"), ("fa", "r1", "e5", "m1")}
        ready(pub, *RESULTS)
        put_score(pub, score("fa", "r1", "e1"))
        put_score(pub, score("fa", "r1", "e2"))
        put_score(pub, score("fa", "r1", "e5", scored_at=T0 + 5))
        assert wait_for(lambda: exp.counters["written"] == 1 and exp.counters["duplicates"] == 2, 10), exp.counters
    finally:
        exp.stop()
    assert [r["episode"] for r in lines(day1)] == ["e1", "e2"]
    assert [r["episode"] for r in lines(day2)] == ["e5"]


def test_fleet_log_refuses_a_second_writer(bus_pair, tmp_path):
    sub_session, _ = bus_pair
    exp = FleetLogExporter(sub_session, tmp_path, ident="fl4").start()
    try:
        with pytest.raises(ExporterError, match="another fleet-log exporter"):
            FleetLogExporter(sub_session, tmp_path, ident="fl5").start()
    finally:
        exp.stop()


def test_fleet_log_parquet_needs_pyarrow(tmp_path):
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("pyarrow is installed")
    with pytest.raises(ExporterError, match=r"pip install pyarrow"):
        FleetLogExporter(None, tmp_path, fmt="parquet")
    # the standalone entry point follows the socnav CLI convention: one line, non-zero exit, no session opened
    proc = subprocess.run([sys.executable, "-m", "exporters", "fleet-log", "--out", str(tmp_path), "--format",
                           "parquet"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == ["socnav export: error: " + PYARROW_MISSING]
    assert "pip install pyarrow" in PYARROW_MISSING


def test_fleet_log_parquet_copy(bus_pair, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    sub_session, pub = bus_pair
    exp = FleetLogExporter(sub_session, tmp_path, fmt="parquet", ident="fl6").start()
    try:
        ready(pub, *RESULTS)
        put_closed(pub, closed("fa", "r1", "e1"))
        put_score(pub, score("fa", "r1", "e1"))
        put_score(pub, score("fa", "r1", "e2", scored_at=T0 + 1))
        assert wait_for(lambda: exp.counters["written"] == 2, 10)
    finally:
        exp.stop()
    table = pq.read_table(tmp_path / "fleet-log-2025-12-31.parquet").to_pylist()
    assert [r["episode"] for r in table] == ["e1"] and table[0]["metric_path_efficiency"] == 0.9
    assert pq.read_table(tmp_path / "fleet-log-2026-01-01.parquet").num_rows == 1


# ---------------------------------------------------------------------- CLI


def test_register_builds_the_export_command():
    parser = argparse.ArgumentParser(prog="socnav")
    register(parser.add_subparsers(dest="command", required=True))
    a = parser.parse_args(["export", "prometheus", "--listen", "127.0.0.1:9999", "--connect", "tcp/127.0.0.1:7447",
                           "--keys", "socnav/fa/**"])
    assert a.metrics_listen == "127.0.0.1:9999" and a.connect == ["tcp/127.0.0.1:7447"] and a.listen == []
    assert a.keys == ["socnav/fa/**"] and callable(a.run)
    a = parser.parse_args(["export", "fleet-log", "--out", "/tmp/x", "--listen", "tcp/127.0.0.1:7448"])
    assert a.format == "jsonl" and a.listen == ["tcp/127.0.0.1:7448"] and callable(a.run)


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def _finish(proc: subprocess.Popen, sig: int) -> tuple[int, str]:
    if proc.poll() is None:
        os.killpg(proc.pid, sig)
    try:
        _, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=10)
    return proc.returncode, err


def test_cli_processes_stop_cleanly_on_signals(tmp_path):
    zport, hport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    hub = open_session(listen=[ep])
    prom = _spawn("export", "prometheus", "--listen", f"127.0.0.1:{hport}", "--connect", ep, "--id", "pxcli")
    flog = _spawn("export", "fleet-log", "--out", str(tmp_path), "--connect", ep, "--id", "flcli")
    try:
        url = f"http://127.0.0.1:{hport}/metrics"

        def live_exporters():
            try:
                return val(scrape(url)[0], "socnav_live_services", role="exporter") == 2
            except OSError:
                return False

        assert wait_for(live_exporters, 20), (prom.poll(), flog.poll())
        ready(hub, *ALL_LEAVES)
        put(hub, keys.status("aggregator", "agg1"), ServiceStatus(role="aggregator", id="agg1", t=time.time(),
                                                                  queue_depth=4))
        put_score(hub, score("fa", "r1", "e1"))
        assert wait_for(lambda: val(scrape(url)[0], "socnav_aggregator_queue_depth", aggregator="agg1") == 4, 10)
        assert wait_for(lambda: (tmp_path / "fleet-log-2025-12-31.jsonl").exists(), 10)
    finally:
        rc_prom, err_prom = _finish(prom, signal.SIGTERM)
        rc_flog, err_flog = _finish(flog, signal.SIGINT)
        hub.close()
    assert rc_prom == 0 and "Traceback" not in err_prom, err_prom
    assert rc_flog == 0 and "Traceback" not in err_flog, err_flog
    assert "serving metrics on http://127.0.0.1:" in err_prom
    assert [r["episode"] for r in lines(tmp_path / "fleet-log-2025-12-31.jsonl")] == ["e1"]
