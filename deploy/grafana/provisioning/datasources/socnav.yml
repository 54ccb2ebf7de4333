# Grafana datasource provisioning: the Prometheus that scrapes the socnav exporter (deploy/prometheus.yml).
# Mount deploy/grafana/provisioning at /etc/grafana/provisioning. The uid is what the dashboard's
# `datasource` variable selects by default.
apiVersion: 1

datasources:
  - name: socnav Prometheus
    uid: socnav-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 15s  # the scrape interval, so $__rate_interval covers at least four scrapes
