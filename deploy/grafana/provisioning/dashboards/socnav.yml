# Grafana dashboard provisioning: loads deploy/grafana/socnav-dashboard.json.
# Mount deploy/grafana/provisioning at /etc/grafana/provisioning and the dashboard file (or deploy/grafana)
# so that socnav-dashboard.json is inside /var/lib/grafana/dashboards/socnav.
apiVersion: 1

providers:
  - name: socnav
    orgId: 1
    folder: socnav
    type: file
    disableDeletion: false
    allowUiUpdates: true
    updateIntervalSeconds: 60
    options:
      path: /var/lib/grafana/dashboards/socnav
      foldersFromFilesStructure: false
