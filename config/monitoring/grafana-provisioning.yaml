# Grafana dashboard provisioning (docs/fleet.md): copy to /etc/grafana/provisioning/dashboards/
# and grafana-dashboard.json to the path below; the dashboard asks for its Prometheus data
# source (the "Prometheus" variable), so no data source uid is baked in.
apiVersion: 1
providers:
  - name: pivotd
    folder: pivotd
    type: file
    disableDeletion: false
    allowUiUpdates: true
    options:
      path: /var/lib/grafana/dashboards/pivotd
      foldersFromFilesStructure: false
