# Loads deploy/grafana/stwam-dashboard.json, which compose mounts at /var/lib/grafana/dashboards.
apiVersion: 1
providers:
  - name: stwam-serve
    folder: stwam-serve
    type: file
    disableDeletion: true
    updateIntervalSeconds: 30
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
