"""deploy/: the router configs load and route in a real (Python, in-process or `socnav router`) router,
the real services work through the prod ACL, and the compose file, Dockerfile and systemd units
reference what exists.

No Docker engine or zenohd runs here. The compose file and the units are checked as text and YAML.
"""

from __future__ import annotations

import configparser
import json
import re
import shlex
import subprocess
import sys

import pytest
from conftest import CONTEXT_CSV, EXAMPLE, MUSEUM, free_port, wait_for
from tlskit import (
    DEPLOY,
    DEV,
    PROD,
    client_config_file,
    make_pki,
    open_client,
    open_router,
    prod_config_file,
    spawn_cli,
    stop,
)

from socnav_stream.testing import CollectingSink

zenoh = pytest.importorskip("zenoh")
yaml = pytest.importorskip("yaml")

ROOT = DEPLOY.parent


def _get(cfg, key: str):
    return json.loads(cfg.get_json(key))


def _plain_client(port: int):
    return zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"], "timeout_ms": 3000},
        "scouting": {"multicast": {"enabled": False}}})))


def _roundtrip(pub, sub, key: str) -> bool:
    got = []
    s = sub.declare_subscriber(key, lambda sample: got.append(sample.payload.to_bytes()))
    try:
        return bool(wait_for(lambda: (pub.put(key, b"hello"), got)[1], 5))
    finally:
        s.undeclare()


# ---------------------------------------------------------------- router configs


def test_dev_config_is_a_loopback_router_without_auth_or_multicast():
    cfg = zenoh.Config.from_file(str(DEV))
    assert _get(cfg, "mode") == "router"
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "access_control/enabled") is False
    assert _get(cfg, "transport/auth/usrpwd/dictionary_file") is None
    assert _get(cfg, "plugins/storage_manager/storages/scores/key_expr") == "socnav/*/*/episodes/*/score"


def test_dev_config_routes_in_process():
    port = free_port()
    router = open_router(DEV, f"tcp/127.0.0.1:{port}")
    try:
        with _plain_client(port) as a, _plain_client(port) as b:
            assert _roundtrip(a, b, "socnav/fleetA/robotA/robot")
    finally:
        router.close()


def test_prod_config_keys(tmp_path):
    cfg = zenoh.Config.from_file(str(prod_config_file(make_pki(tmp_path))))
    assert _get(cfg, "mode") == "router"
    assert _get(cfg, "listen/endpoints") == ["tls/0.0.0.0:7447"]
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "transport/link/protocols") == ["tls"]
    tls = _get(cfg, "transport/link/tls")
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert tls["root_ca_certificate"] == str(tmp_path / "tls" / "ca.pem")
    assert _get(cfg, "transport/auth/usrpwd/dictionary_file") == str(tmp_path / "auth" / "users.txt")
    acl = _get(cfg, "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert _get(cfg, "adminspace/permissions/write") is False
    storages = _get(cfg, "plugins/storage_manager/storages")
    assert storages["scores"]["key_expr"] == "socnav/*/*/episodes/*/score"
    assert _get(cfg, "plugins/rest/http_port") == "127.0.0.1:8000"
    # every placeholder path is under /etc/socnav/, so a deployment (or a test) moves them all at once
    assert not re.findall(r'"/(?!etc/socnav/)[a-z]+/[^"]*\.(?:pem|key|txt)"', PROD.read_text())


def test_prod_config_routes_tls_in_process(tmp_path):
    pki = make_pki(tmp_path)
    port = free_port()
    router = open_router(prod_config_file(pki), f"tls/127.0.0.1:{port}")
    try:
        with open_client(pki, port, "robotA") as robot, open_client(pki, port, "dashboard") as dash:
            assert _roundtrip(robot, dash, "socnav/fleetA/robotA/robot")
    finally:
        router.close()


def test_socnav_router_cli_loads_both_configs(tmp_path):
    pki = make_pki(tmp_path)
    dev_port, prod_port = free_port(), free_port()
    procs = [spawn_cli("router", "--config", str(DEV), "--listen", f"tcp/127.0.0.1:{dev_port}"),
             spawn_cli("router", "--config", str(prod_config_file(pki)), "--listen", f"tls/127.0.0.1:{prod_port}")]
    try:
        def up(open_one):
            try:
                open_one().close()
                return True
            except zenoh.ZError:
                return False

        assert wait_for(lambda: up(lambda: _plain_client(dev_port)), 60)
        assert wait_for(lambda: up(lambda: open_client(pki, prod_port, "robotA")), 60)
        with _plain_client(dev_port) as a, _plain_client(dev_port) as b:
            assert _roundtrip(a, b, "socnav/fleetA/robotA/humans")
        with open_client(pki, prod_port, "aggregator-1") as agg, open_client(pki, prod_port, "dashboard") as dash:
            assert _roundtrip(agg, dash, "socnav/fleetA/robotA/episodes/e1/closed")
        assert all(p.poll() is None for p in procs)
    finally:
        logs = [stop(p) for p in procs]
    assert "Traceback" not in "".join(logs), logs
    for log in logs:  # the Python router says that it does not start REST and the storage manager
        assert "ignoring plugins rest, storage_manager" in log, log


def test_the_pipeline_runs_through_the_prod_acl(tmp_path, small_model, shared_data):
    """Router (prod config) + aggregator + worker + replay as separate `socnav` processes, each with its own
    certificate and password. The score of robotA's episode reaches a dashboard, and a replay that uses
    robotA's credentials under robotB's name leaves no trace."""
    pki = make_pki(tmp_path / "etc")
    port = free_port()
    conf = {i: client_config_file(pki, port, i, tmp_path / f"{i}.json5") for i in ("aggregator-1", "worker-1",
                                                                                    "robotA")}
    archive = tmp_path / "archive"
    procs = [spawn_cli("router", "--config", str(prod_config_file(pki)), "--listen", f"tls/127.0.0.1:{port}")]
    dash = None
    try:
        def router_up():
            try:
                open_client(pki, port, "dashboard").close()
                return True
            except zenoh.ZError:
                return False

        assert wait_for(router_up, 20)
        dash = open_client(pki, port, "dashboard")
        scores: list[dict] = []
        dash.declare_subscriber("socnav/*/*/episodes/*/score",
                                lambda s: scores.append(json.loads(s.payload.to_bytes())))
        statuses = CollectingSink()
        dash.declare_subscriber("socnav/@svc/*/*/status", statuses.on_sample)
        procs.append(spawn_cli("aggregator", "--archive", str(archive), "--zenoh-config", str(conf["aggregator-1"]),
                               "--id", "aggregator-1", "--idle-timeout", "2"))
        procs.append(spawn_cli("worker", "--zenoh-config", str(conf["worker-1"]), "--id", "worker-1",
                               "--model", str(small_model[0]), "--context-table", str(CONTEXT_CSV)))

        def alive(role):
            return [r for r in dash.liveliness().get(f"socnav/alive/{role}/*", timeout=1.0) if r.ok is not None]

        assert wait_for(lambda: alive("worker") and alive("aggregator"), 30)
        replays = [subprocess.Popen([sys.executable, "-m", "socnav_stream.cli", "replay", str(EXAMPLE), "--fleet",
                                     "fleetA", "--robot", robot, "--rate", "max", "--settle", "0.5", "--context",
                                     MUSEUM, "--zenoh-config", str(conf["robotA"])],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                   for robot in ("robotA", "robotB")]
        for rep in replays:
            _, err = rep.communicate(timeout=60)
            assert rep.returncode == 0, err
        assert wait_for(lambda: any(s["robot"] == "robotA" for s in scores), 30), scores
        # quiet: aggregator and worker each report, after that score, nothing open and nothing queued
        mark = len(statuses)
        statuses.wait_for(lambda st: {a["id"] for a in st.json()[mark:] if not a.get("queue_depth")
                                      and not a.get("open_episodes")} >= {"aggregator-1", "worker-1"}, 20,
                          message="aggregator-1 and worker-1 idle")
    finally:
        if dash is not None:
            dash.close()
        logs = [stop(p) for p in reversed(procs)]
    assert "Traceback" not in "".join(logs), logs
    ours = [s for s in scores if s["robot"] == "robotA"]
    assert len(ours) == 1 and ours[0]["score"] is not None
    assert not [s for s in scores if s["robot"] == "robotB"]
    assert (archive / "fleetA" / "robotA").is_dir()
    assert not (archive / "fleetA" / "robotB").exists(), "the forged robotB stream reached the aggregator"


# ---------------------------------------------------------------- docker compose, Dockerfile, systemd


def _compose(name: str = "docker-compose.yml") -> dict:
    return yaml.safe_load((DEPLOY / name).read_text())


def _bind_sources(service: dict) -> list[str]:
    out = []
    for v in service.get("volumes", []):
        src = v.split(":", 1)[0] if isinstance(v, str) else v.get("source", "")
        if src.startswith("."):
            out.append(src)
    return out


def test_compose_services_images_and_commands():
    c = _compose()
    s = c["services"]
    assert set(s) == {"router", "aggregator", "worker", "socnav-exporter", "prometheus", "grafana"}
    assert s["router"]["image"].startswith("eclipse/zenoh:")
    assert s["router"]["command"][:2] == ["-c", "/etc/zenoh/router.json5"]
    assert "./router-dev.json5:/etc/zenoh/router.json5:ro" in s["router"]["volumes"]
    for name in ("aggregator", "worker", "socnav-exporter"):
        svc = s[name]
        assert svc["build"] == {"context": "..", "dockerfile": "deploy/Dockerfile"}, name
        assert "router" in svc["depends_on"]
        assert "--connect" in svc["command"] and "tcp/router:7447" in svc["command"], name
    assert s["aggregator"]["command"][0] == "aggregator"
    assert s["worker"]["command"][:3] == ["worker", "--shard", "0/1"]
    cmd = s["socnav-exporter"]["command"]
    assert cmd[:2] == ["export", "prometheus"] and cmd[cmd.index("--listen") + 1] == "0.0.0.0:9464"
    assert s["prometheus"]["image"].startswith("prom/prometheus")
    assert "./prometheus.yml:/etc/prometheus/prometheus.yml:ro" in s["prometheus"]["volumes"]
    assert s["grafana"]["image"].startswith("grafana/grafana")
    assert "./grafana/provisioning:/etc/grafana/provisioning:ro" in s["grafana"]["volumes"]
    # nothing unauthenticated is published beyond the host's loopback by default
    for name, svc in s.items():
        for port in svc.get("ports", []):
            assert port.startswith(("127.0.0.1:", "${SOCNAV_ROUTER_BIND:-127.0.0.1}:")), (name, port)


def test_compose_prod_override_uses_the_prod_router_and_client_credentials():
    base, prod = _compose()["services"], _compose("docker-compose.prod.yml")["services"]
    assert set(prod) <= set(base)
    assert "./router-prod.json5:/etc/zenoh/router.json5:ro" in prod["router"]["volumes"]
    assert "--listen" not in prod["router"]["command"]  # the TLS endpoint of the file, not a tcp override
    for name in ("aggregator", "worker", "socnav-exporter"):
        cmd = prod[name]["command"]
        assert "--connect" not in cmd and cmd[cmd.index("--zenoh-config") + 1] == "/etc/socnav/client.json5"


def test_compose_references_existing_files():
    for name in ("docker-compose.yml", "docker-compose.prod.yml"):
        for svc_name, svc in _compose(name)["services"].items():
            if "build" in svc:
                assert (DEPLOY / svc["build"]["context"] / svc["build"]["dockerfile"]).is_file()
            for src in _bind_sources(svc):
                if src.startswith("./secrets"):
                    continue  # the operator's, never in the repository
                assert (DEPLOY / src).exists(), f"{name}: {svc_name} mounts missing {src}"


def test_dockerfile():
    text = (DEPLOY / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    # the build stage compiles the optional reader (setup.py) into the wheel; the final stage installs it
    assert re.search(r"^FROM python:3\.11-slim AS build$", text, re.M) and "gcc" in text
    assert re.search(r"^COPY pyproject\.toml setup\.py ", text, re.M)
    assert re.search(r"^RUN pip wheel --no-deps --wheel-dir /wheels \.", text, re.M)
    assert re.search(r"^RUN pip install /wheels/\*\.whl", text, re.M)
    user = re.findall(r"^USER (\S+)", text, re.M)
    assert user and user[-1].split(":")[0] not in ("root", "0")
    assert re.search(r'^ENTRYPOINT \["socnav"\]', text, re.M)
    for src in re.findall(r"^COPY (?!--)(.+) \S+$", text, re.M):
        for path in src.split():
            assert (ROOT / path).exists(), path


def _unit(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(interpolation=None, strict=False)
    cp.optionxform = str
    cp.read_string((DEPLOY / "systemd" / name).read_text().replace("\\\n", " "))
    return cp


@pytest.mark.parametrize("name,command", [
    ("socnav-router.service", "zenohd"),
    ("socnav-aggregator.service", "aggregator"),
    ("socnav-worker@.service", "worker"),
    ("socnav-exporter.service", "export"),
])
def test_systemd_units(name, command):
    unit = _unit(name)
    assert {"Unit", "Service", "Install"} <= set(unit.sections())
    svc = unit["Service"]
    argv = shlex.split(svc["ExecStart"])
    assert argv[0].startswith("/")
    assert svc["User"] not in ("root", "0") and svc["Restart"] == "on-failure"
    if command == "zenohd":
        assert argv[0].endswith("/zenohd") and argv[1:3] == ["-c", "/etc/socnav/router.json5"]
        return
    assert argv[0].endswith("/socnav") and argv[1] == command
    assert argv[argv.index("--zenoh-config") + 1].startswith("/etc/socnav/")
    if command == "worker":
        assert argv[argv.index("--shard") + 1] == "%i/${SOCNAV_WORKER_SHARDS}"
    if command == "export":
        assert argv[2] == "prometheus" and "--listen" in argv


def test_readme_documents_zenohd_only_keys_and_the_scaling_path():
    text = (DEPLOY / "README.md").read_text()
    for needle in ("plugins", "storage_manager", "rest", "zenohd", "socnav demo", "socnav router", "socnav up",
                   "--shard", "socnav/fleetA/**", "latest per episode", "cert_common_names", "usernames"):
        assert needle in text, needle
