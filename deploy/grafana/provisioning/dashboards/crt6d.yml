# Grafana dashboard provisioning: every JSON file in /var/lib/grafana/dashboards (deploy/grafana/dashboards).
apiVersion: 1
providers:
  - name: crt6d
    folder: CRT-6D
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
