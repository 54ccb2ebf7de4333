# Prometheus scrape configuration for the socnav exporter (`socnav export prometheus`).
#
# In the compose deployment the exporter runs as service `socnav-exporter` and serves /metrics on 9464
# (start it with `--listen 0.0.0.0:9464` inside a container; the default 127.0.0.1:9464 is for a laptop).
# The `localhost` target covers a laptop run of Prometheus next to `socnav export prometheus`.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
  scrape_timeout: 10s

scrape_configs:
  - job_name: socnav-exporter
    metrics_path: /metrics
    static_configs:
      - targets: ["socnav-exporter:9464"]
        labels:
          deployment: compose
      - targets: ["localhost:9464"]
        labels:
          deployment: local
