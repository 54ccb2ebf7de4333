"""The streaming commands as separate processes through the in-process router (`socnav router`)."""

from __future__ import annotations

import json
import subprocess
import sys
import urllib.request

from conftest import CONTEXT_CSV, EXAMPLE, MUSEUM, free_port, listening, spawn_cli, stop_proc, wait_for

from socnav_stream.bus import open_session
from socnav_stream.testing import wait_until
from socnav_stream.wire import keys

FAMILIES = ("socnav_episodes_closed_total", "socnav_sn26_score_bucket", "socnav_sn26_score_last",
            "socnav_episode_min_distance_human_meters_bucket", "socnav_episode_path_efficiency_bucket",
            "socnav_episode_intrusion_ratio_b_bucket", "socnav_scoring_lag_seconds_bucket",
            "socnav_aggregator_queue_depth", "socnav_live_services")


def test_router_up_replay_simulate(tmp_path, small_model, shared_data):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    archive = tmp_path / "archive"
    router = spawn_cli("router", "--listen", ep)
    procs = [router]
    try:
        wait_until(lambda: listening(port), 30, message=f"the router listening on {ep}")
        watcher = open_session(mode="client", connect=[ep])
        scores = []
        watcher.declare_subscriber(keys.ALL_SCORES, lambda s: scores.append(json.loads(s.payload.to_bytes())))
        metrics_port = free_port()
        procs.append(spawn_cli("export", "prometheus", "--listen", f"127.0.0.1:{metrics_port}", "--connect", ep))
        up = spawn_cli("up", "--archive", str(archive), "--connect", ep, "--model", str(small_model[0]),
                    "--context-table", str(CONTEXT_CSV), "--idle-timeout", "3", "--id", "up1")
        procs.append(up)
        assert wait_for(lambda: [r for r in watcher.liveliness().get(keys.alive("worker", "**"), timeout=1.0)
                                 if r.ok is not None], 30)
        rep = subprocess.run([sys.executable, "-m", "socnav_stream.cli", "replay", str(EXAMPLE), "--fleet", "fa",
                              "--robot", "replayer", "--rate", "max", "--connect", ep, "--settle", "0.5",
                              "--context", MUSEUM],
                             capture_output=True, text=True, timeout=60)
        assert rep.returncode == 0, rep.stderr
        assert "replayed 1 file(s), 132 frames" in rep.stderr
        sim = subprocess.run([sys.executable, "-m", "socnav_stream.cli", "simulate", "--robots", "2", "--duration",
                              "40", "--rate", "max", "--fleet", "simfleet", "--connect", ep, "--settle", "0.5"],
                             capture_output=True, text=True, timeout=120)
        assert sim.returncode == 0, sim.stderr
        assert wait_for(lambda: any(s["robot"] == "replayer" for s in scores)
                        and sum(s["fleet"] == "simfleet" for s in scores) >= 2, 40)

        def scraped() -> str | None:  # after a status round from every service
            text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10).read().decode()
            return text if all(f in text for f in FAMILIES) else None

        text = wait_until(scraped, 30, message=f"every metric family of {FAMILIES} on the exporter")
        watcher.close()
    finally:
        logs = [stop_proc(p) for p in reversed(procs)]
    replayed = [s for s in scores if s["robot"] == "replayer"]
    assert len(replayed) == 1 and replayed[0].get("score") is not None, replayed
    assert replayed[0]["context"]["text"] == MUSEUM
    assert "Traceback" not in "".join(logs), logs
    # Prometheus text from this run: the fleet-level metrics, labelled by fleet and robot, no episode ids
    for family in FAMILIES:
        assert family in text, family
    assert 'fleet="fa",robot="replayer"' in text or 'robot="replayer"' in text
    assert "ep-2" not in text  # no episode id ever becomes a label
    files = sorted(p.name for p in archive.rglob("*.mcap"))
    assert len(files) >= 3
    assert (archive / "fa" / "replayer").is_dir() and (archive / "simfleet").is_dir()
