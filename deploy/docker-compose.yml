# socnav-stream on one host: a zenohd router, an aggregator, a scoring worker, the Prometheus exporter,
# Prometheus and Grafana.
#
#   cd deploy && docker compose up -d --build
#
# This file runs the development router (router-dev.json5: plain TCP, no authentication). Its ports are
# published on the host's loopback only. Robots on the same host connect to tcp/127.0.0.1:7447, e.g.
#   socnav simulate --robots 3 --connect tcp/127.0.0.1:7447
# For TLS, mTLS, user/password and the ACL, add docker-compose.prod.yml (deploy/README.md, "Production").
name: socnav

x-socnav: &socnav
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: socnav-stream:latest
  restart: unless-stopped
  depends_on: [router]
  init: true
  stop_grace_period: 30s

services:
  router:
    # zenohd with the REST and storage-manager plugins. Keep its version equal to the eclipse-zenoh
    # Python wheel's (1.10.x).
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    init: true
    # The config listens on 127.0.0.1 (for a bare-metal laptop). In the container, listen on every
    # interface of the compose network. The host sees only the loopback ports published below.
    command: ["-c", "/etc/zenoh/router.json5", "--listen", "tcp/0.0.0.0:7447", "--rest-http-port", "0.0.0.0:8000"]
    volumes:
      - ./router-dev.json5:/etc/zenoh/router.json5:ro
    environment:
      RUST_LOG: info
    ports:
      - "${SOCNAV_ROUTER_BIND:-127.0.0.1}:7447:7447"
      - "127.0.0.1:8000:8000"   # REST: no authentication, never publish it beyond loopback

  aggregator:
    <<: *socnav
    # Sharding: give each aggregator its own --keys (e.g. 'socnav/fleetA/**') and --id.
    command: ["aggregator", "--archive", "/var/lib/socnav/archive", "--connect", "tcp/router:7447",
              "--id", "aggregator-1"]
    volumes:
      - archive:/var/lib/socnav/archive

  worker:
    <<: *socnav
    # More workers: copy this service as worker-1, worker-2, ... with --shard K/N (K = 0..N-1) and its own
    # --id. `--scale` would start N copies of the same shard.
    command: ["worker", "--shard", "0/1", "--archive", "/var/lib/socnav/archive", "--connect", "tcp/router:7447",
              "--id", "worker-0"]
    volumes:
      - archive:/var/lib/socnav/archive   # read for catch-up, written to record scores

  socnav-exporter:
    <<: *socnav
    # deploy/prometheus.yml scrapes socnav-exporter:9464
    command: ["export", "prometheus", "--listen", "0.0.0.0:9464", "--connect", "tcp/router:7447",
              "--id", "exporter"]

  prometheus:
    image: prom/prometheus:v2.53.0
    restart: unless-stopped
    depends_on: [socnav-exporter]
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus:/prometheus
    ports:
      - "127.0.0.1:9090:9090"

  grafana:
    image: grafana/grafana:11.1.0
    restart: unless-stopped
    depends_on: [prometheus]
    environment:
      GF_SECURITY_ADMIN_PASSWORD: "${GRAFANA_ADMIN_PASSWORD:-admin}"
      GF_USERS_ALLOW_SIGN_UP: "false"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/socnav-dashboard.json:/var/lib/grafana/dashboards/socnav/socnav-dashboard.json:ro
      - grafana:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"

volumes:
  archive:
  prometheus:
  grafana:
