# Loads deploy/grafana/dashboard.json (mounted at /var/lib/grafana/dashboards/att).
apiVersion: 1
providers:
  - name: att
    folder: Act Think Abstain
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards/att
